"""The coarse stage: optimization, exact resume, and the `m3d coarse` command."""

import json
import subprocess
from dataclasses import replace

import pytest
import torch
from builders import tiny_pixel_prior
from helpers import M3D

from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.manifest import PriorRef
from m3d.stages.coarse import optimize, resume_run, start_run
from m3d.stages.config import PRESETS

CFG = replace(PRESETS["cpu"].coarse, iters=4, batch=1, resolution=16, samples_per_ray=64,
              occupancy_resolution=16, occupancy_update_every=2, albedo_warmup=0.25)  # fmt: skip


def test_coarse_iterations_change_the_field_and_record_their_run():
    prior = tiny_pixel_prior()
    run = start_run("a red cube", CFG, seed=1, prior_ref=PriorRef("test"))
    before = run.geometry.encoding.table.detach().clone()
    events = []
    optimize(run, prior, events.append)
    assert [e.step for e in events] == [1, 2, 3, 4] and all(e.total == 4 for e in events)
    assert not torch.equal(before, run.geometry.encoding.table)
    assert run.occupancy.density.max() < 20, "the occupancy grid was updated"
    checkpoint = checkpoint_from_bytes(checkpoint_to_bytes(run.checkpoint()), "x.m3d")
    assert checkpoint.manifest.kind == "field" and checkpoint.manifest.prompt == "a red cube"
    assert checkpoint.manifest.lineage[-1].iterations == 4


def test_a_resumed_run_equals_an_uninterrupted_one():
    prior = tiny_pixel_prior()
    straight = start_run("a red cube", CFG, seed=2, prior_ref=PriorRef("test"))
    optimize(straight, prior, lambda e: None)
    first = start_run("a red cube", CFG, seed=2, prior_ref=PriorRef("test"))
    optimize(first, prior, lambda e: None, stop=2)
    data = checkpoint_to_bytes(first.checkpoint(with_optimizer=True))
    resumed = resume_run(checkpoint_from_bytes(data, "x.m3d"), "x.m3d")
    assert resumed.iteration == 2
    optimize(resumed, prior, lambda e: None)
    for name, value in straight.checkpoint().tensors.items():
        assert torch.equal(value, resumed.checkpoint().tensors[name]), name


@pytest.fixture(scope="module")
def tiny_prior_file(tmp_path_factory):
    from training.recipes import PixelRecipe, TrainConfig
    from training.run import named_parameters, to_checkpoint

    recipe = PixelRecipe(tiny_pixel_prior(), TrainConfig(steps=1))
    optimizer = torch.optim.Adam(named_parameters(recipe).values())
    path = tmp_path_factory.mktemp("prior") / "tiny.prior"
    path.write_bytes(checkpoint_to_bytes(to_checkpoint(recipe, optimizer, 1, seconds=0.1)))
    return str(path)


FAST = ["--iters", "2", "--batch", "1", "--resolution", "16"]


def test_coarse_command_writes_a_field_that_info_and_eval_read(tmp_path, m3d, tiny_prior_file):
    out = tmp_path / "cube.field.m3d"
    preview = tmp_path / "previews"
    preview.mkdir()
    result = m3d("coarse", "a red cube", "--prior", tiny_prior_file, *FAST, "--preview",
                 str(preview), "-o", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr.decode()
    assert "coarse: iteration 2/2" in result.stderr.decode()
    info = json.loads(m3d("info", str(out)).stdout)
    assert info["manifest"]["kind"] == "field" and info["manifest"]["prompt"] == "a red cube"
    assert info["manifest"]["prior"]["id"] == tiny_prior_file
    from m3d.priors.builtin.model import BuiltinPixelPrior

    coarse = info["manifest"]["lineage"][-1]  # the builtin prior's own scale, not the preset's
    assert coarse["config"]["guidance_scale"] == BuiltinPixelPrior.guidance_scale != 100.0
    assert (preview / "coarse.png").stat().st_size > 1000
    scores = m3d("eval", str(out), "--prompt", "a red cube", "--resolution", "32")
    assert scores.returncode == 0, scores.stderr.decode()
    assert 0 <= json.loads(scores.stdout)["iou"] <= 1


def test_coarse_pipes_into_info(tmp_path, tiny_prior_file):
    coarse = subprocess.Popen([str(M3D), "coarse", "a blue torus", "--prior", tiny_prior_file,
                               *FAST, "-q"], stdout=subprocess.PIPE)  # fmt: skip
    info = subprocess.run([str(M3D), "info"], stdin=coarse.stdout, capture_output=True, timeout=120)
    coarse.stdout.close()
    assert coarse.wait(timeout=120) == 0 and info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["manifest"]["prompt"] == "a blue torus"


def test_coarse_saves_and_resumes_from_its_output(tmp_path, m3d, tiny_prior_file):
    out = tmp_path / "run.m3d"
    args = ["--prior", tiny_prior_file, "--batch", "1", "--resolution", "16", "-o", str(out)]
    first = m3d("coarse", "a red cube", "--iters", "2", "--save-every", "1", *args)
    assert first.returncode == 0, first.stderr.decode()
    again = m3d("coarse", "--resume", str(out), "--iters", "3", "--save-every", "1", *args,
                "--overwrite")  # fmt: skip
    assert again.returncode == 0, again.stderr.decode()
    assert "iteration 3/3" in again.stderr.decode() and "iteration 1/3" not in again.stderr.decode()
    other = m3d("coarse", "a blue cube", "--resume", str(out), *args, "--overwrite")
    assert other.returncode == 2 and "the run is for 'a red cube'" in other.stderr.decode()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["a red dragon"], "'dragon' not in the builtin priors' vocabulary"),
        (["a red cube", "--save-every", "5"], "--save-every writes the checkpoint to OUTPUT"),
        (["a red cube", "--preview", "/nonexistent/dir", "-o", "x.m3d"], "no such folder"),
        ([], "give a PROMPT, or --resume CKPT"),
        (["a red cube", "--preset", "fast", "-o", "x.m3d"], "unknown preset 'fast'"),
    ],
)
def test_coarse_refuses_bad_input_up_front(args, message, m3d, tmp_path, tiny_prior_file):
    result = m3d("coarse", *args, "--prior", tiny_prior_file, cwd=tmp_path)
    assert result.returncode == 2 and message in result.stderr.decode(), result.stderr.decode()
    assert len(result.stderr.decode().strip().splitlines()) == 1
    assert not (tmp_path / "x.m3d").exists()
