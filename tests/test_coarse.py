"""The coarse stage: optimization, exact resume, and the `m3d coarse` command."""

import json
import subprocess
from dataclasses import replace

import pytest
import torch
from builders import loaded, small_coarse_config, tiny_pixel_prior
from helpers import M3D, scored

from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.manifest import PriorRef
from m3d.stages import coarse, collapse, runner
from m3d.stages.coarse import optimize, start_run
from m3d.stages.request import Given
from m3d.stages.runner import Saving

CFG = small_coarse_config(albedo_warmup=0.25)


def _run(prompt, cfg, prior, seed=0, saving=None):
    """The coarse stage's run of `prompt` with a tiny prior, as the command makes it."""
    request = coarse.resolve(Given(prompt, seed=seed, config=cfg, prior=loaded(prior)))
    return coarse.run(request, saving=saving)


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
    resumed = runner.restored(coarse.STAGE, None, checkpoint_from_bytes(data, "x.m3d"), "x.m3d")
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
    result = m3d(
        "coarse",
        "a red cube",
        "--prior",
        tiny_prior_file,
        *FAST,
        "--preview",
        str(preview),
        "-o",
        str(out),
    )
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
    assert json.loads(scores.stdout) == scored(out, "a red cube", resolution=32)


def test_coarse_pipes_into_info(tmp_path, tiny_prior_file):
    coarse = subprocess.Popen(
        [str(M3D), "coarse", "a blue torus", "--prior", tiny_prior_file, *FAST, "-q"],
        stdout=subprocess.PIPE,
    )
    info = subprocess.run([str(M3D), "info"], stdin=coarse.stdout, capture_output=True, timeout=120)
    coarse.stdout.close()
    assert coarse.wait(timeout=120) == 0 and info.returncode == 0, info.stderr
    assert json.loads(info.stdout)["manifest"]["prompt"] == "a blue torus"


def test_coarse_saves_and_resumes_from_its_output(tmp_path, m3d, tiny_prior_file):
    out = tmp_path / "run.m3d"
    args = ["--prior", tiny_prior_file, "--batch", "1", "--resolution", "16", "-o", str(out)]
    first = m3d("coarse", "a red cube", "--iters", "2", "--save-every", "1", *args)
    assert first.returncode == 0, first.stderr.decode()
    again = m3d(
        "coarse", "--resume", str(out), "--iters", "3", "--save-every", "1", *args, "--overwrite"
    )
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


def test_a_collapsed_field_starts_again_with_a_derived_seed_recorded_in_its_lineage(caplog):
    prior = tiny_pixel_prior()
    every_check_fails = replace(CFG, collapse_volume=(1e5, 1e6), restarts=2, keep_collapsed=True)
    result = _run("a red cube", every_check_fails, prior, seed=5)
    lineage = result.manifest.lineage
    assert [r.stage for r in lineage] == [coarse.COLLAPSED, coarse.COLLAPSED, "coarse", "collapsed"]
    assert [r.config["seed"] for r in lineage[:2]] == [5, 5 + coarse.RESTART_SEED_STEP]
    assert all(r.config["collapse"] == "emptied" and r.iterations == 1 for r in lineage[:2])
    assert result.manifest.seed == 5 + 2 * coarse.RESTART_SEED_STEP
    assert lineage[2].iterations == CFG.iters
    assert "starting again with seed 1000005 (restart 1 of 2)" in caplog.text
    assert "the field emptied (occupied volume" in caplog.text  # kept: it goes on to the end
    # The run that finished is exactly a fresh run of the derived seed.
    direct = start_run(
        "a red cube", every_check_fails, seed=5 + 2 * coarse.RESTART_SEED_STEP, prior_ref=None
    )
    optimize(direct, prior)
    for name, value in direct.checkpoint(with_optimizer=False).tensors.items():
        assert torch.equal(value, result.tensors[name]), name


def test_a_restart_seed_stays_a_64_bit_seed():
    cfg = replace(CFG, iters=2, collapse_volume=(1e5, 1e6), restarts=1, keep_collapsed=True)
    result = _run("a red cube", cfg, tiny_pixel_prior(), seed=2**63 - 1)
    assert result.manifest.seed == -(2**63) + coarse.RESTART_SEED_STEP - 1
    checkpoint_from_bytes(checkpoint_to_bytes(result), "x.m3d")  # a seed the format takes


def test_a_field_that_fills_its_bound_is_a_collapse_and_a_healthy_one_is_not():
    run = start_run("a red cube", CFG, seed=0, prior_ref=None)
    volume = collapse.occupied_volume(run.geometry, CFG)
    assert 0.05 < volume < 1.0  # the initial density blob, radius under 0.5
    assert collapse.collapse(run.geometry, CFG) is None
    full = collapse.collapse(run.geometry, replace(CFG, collapse_volume=(0.0, volume / 2)))
    assert (full.what, full.volume) == ("fills its bound", volume)
    empty = collapse.collapse(run.geometry, replace(CFG, collapse_volume=(volume * 2, 10.0)))
    assert (empty.what, empty.volume) == ("emptied", volume)


class _Box(torch.nn.Module):
    """Density 100 inside an axis-aligned box of the given half-sides, 0 outside."""

    def __init__(self, half):
        super().__init__()
        self.half, self.unused = torch.tensor(half), torch.nn.Parameter(torch.zeros(1))

    def density(self, points):
        return 100.0 * (points.abs() <= self.half).all(-1).float()


def test_occupied_volume_measures_the_volume_of_a_known_shape():
    for half, volume in [((0.5, 0.5, 0.5), 1.0), ((0.8, 0.4, 0.2), 0.512)]:
        measured = collapse.occupied_volume(_Box(half), CFG, resolution=96)
        assert measured == pytest.approx(volume, 0.15)


def test_a_run_resumed_after_a_restart_ends_as_the_uninterrupted_one():
    prior = tiny_pixel_prior()
    cfg = replace(CFG, collapse_volume=(1e5, 1e6), restarts=1, keep_collapsed=True)
    straight = _run("a red cube", cfg, prior, seed=3)
    saved = []  # as files hold them: the tensors at the time of the save
    keep = Saving(lambda c: saved.append(checkpoint_from_bytes(checkpoint_to_bytes(c), "x")), 1)
    _run("a red cube", cfg, prior, seed=3, saving=keep)
    after = next(c for c in saved if len(c.manifest.lineage) == 2)  # saved after the restart
    assert after.manifest.lineage[-1].iterations == 1
    resumed = coarse.run(coarse.resolve(Given(prior=loaded(prior), resume=after)))
    stages = [r.stage for r in resumed.manifest.lineage]
    assert stages == [coarse.COLLAPSED, "coarse", "collapsed"]
    for name, value in straight.tensors.items():
        assert torch.equal(value, resumed.tensors[name]), name
