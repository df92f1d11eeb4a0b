"""The stages from Python give exactly what the commands give, and check their input the same."""

from dataclasses import replace

import pytest
import torch
from helpers import invoke

from m3d.errors import InputError
from m3d.formats.checkpoint import checkpoint_from_bytes
from m3d.priors.load import open_prior
from m3d.stages import coarse, export, refine
from m3d.stages.config import PRESETS, override
from m3d.stages.request import Given

pytestmark = pytest.mark.usefixtures("one_thread")  # bit for bit

CPU = PRESETS["cpu"]
SMALL = {"iters": 2, "batch": 1, "resolution": 16}
FLAGS = ["--preset", "cpu", "--iters", "2", "--batch", "1", "--resolution", "16"]


def _read(path):
    return checkpoint_from_bytes(path.read_bytes(), str(path))


def _assert_same(a, b):
    assert a.tensors.keys() == b.tensors.keys()
    for name in a.tensors:
        assert torch.equal(a.tensors[name], b.tensors[name]), name
    assert [(r.stage, r.config, r.iterations) for r in a.manifest.lineage] == [
        (r.stage, r.config, r.iterations) for r in b.manifest.lineage
    ]
    assert (a.manifest.prompt, a.manifest.seed, a.manifest.prior) == (
        b.manifest.prompt,
        b.manifest.seed,
        b.manifest.prior,
    )


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """coarse, refine and export of the same prompt through the command line."""
    folder = tmp_path_factory.mktemp("cli")
    field, mesh = folder / "f.m3d", folder / "m.m3d"
    done = invoke(["coarse", "a red cube", "--seed", "3", *FLAGS, "-o", str(field), "-q"])
    assert done.returncode == 0, done.stderr.decode()
    done = invoke(["refine", str(field), *FLAGS, "-o", str(mesh), "-q"])
    assert done.returncode == 0, done.stderr.decode()
    done = invoke(["export", str(mesh), "--preset", "cpu", "-o", str(folder / "m.glb"), "-q"])
    assert done.returncode == 0, done.stderr.decode()
    return folder


def test_coarse_from_python_is_the_command(pipeline):
    given = Given("a red cube", seed=3, preset="cpu", options=SMALL)
    result = coarse.run(coarse.resolve(given))
    _assert_same(result, _read(pipeline / "f.m3d"))
    # The guidance used is the prior's own for the coarse stage, and recorded as such.
    prior = open_prior(None, "pixel").model
    assert result.manifest.lineage[-1].config["guidance_scale"] == prior.coarse_guidance_scale


def test_refine_and_export_from_python_are_the_commands(pipeline):
    field = _read(pipeline / "f.m3d")
    mesh = refine.run(refine.resolve(Given(preset="cpu", options=SMALL, input=field)))
    _assert_same(mesh, _read(pipeline / "m.m3d"))
    # The same run from its parts: the config, the priors and the extraction spelled out.
    latent, pixel = open_prior(None, "latent"), open_prior("builtin:pixel", "pixel")
    cfg = override(CPU.refine, SMALL)
    spelled = Given(config=cfg, prior=latent, pixel_prior=pixel, input=field, preset="cpu")
    _assert_same(refine.run(refine.resolve(spelled)), mesh)
    files, _ = export.run(mesh, CPU.export, target="m.glb")
    assert list(files) == ["m.glb"] and files["m.glb"] == (pipeline / "m.glb").read_bytes()


def test_an_explicit_guidance_scale_wins_and_is_recorded(tmp_path):
    out = tmp_path / "g.m3d"
    done = invoke(
        [
            "coarse",
            "a red cube",
            *FLAGS,
            "--iters",
            "1",
            "--guidance-scale",
            "7",
            "-o",
            str(out),
            "-q",
        ]
    )
    assert done.returncode == 0, done.stderr.decode()
    assert _read(out).manifest.lineage[-1].config["guidance_scale"] == 7.0


def test_stages_check_their_input_as_the_commands_do(pipeline):
    pixel, latent = open_prior(None, "pixel"), open_prior(None, "latent")
    cfg = override(CPU.coarse, SMALL)
    with pytest.raises(InputError, match="give a PROMPT"):
        coarse.resolve(Given("   ", config=cfg, prior=pixel))
    with pytest.raises(InputError, match="'batch' must be at least 1, got 0"):
        coarse.resolve(Given("a red cube", config=replace(cfg, batch=0), prior=pixel))
    with pytest.raises(InputError, match="not in the builtin priors. vocabulary"):
        coarse.resolve(Given("a red frobnicator", config=cfg, prior=pixel))
    mesh = _read(pipeline / "m.m3d")
    small = override(CPU.refine, SMALL)
    with pytest.raises(InputError, match="is already a dmtet checkpoint"):
        refine.resolve(Given(config=small, options={"grid": 32}, input=mesh, source="m"))
    with pytest.raises(InputError, match="refine needs a latent prior"):
        refine.resolve(Given(config=small, prior=pixel, input=mesh))
    with pytest.raises(InputError, match="give INPUT or --resume CKPT, not both"):
        refine.resolve(Given(config=small, prior=latent, input=mesh, resume=mesh))
    with pytest.raises(InputError, match="--no-texture and --vertex-colors: choose one"):
        export.run(mesh, replace(CPU.export, texture=False, vertex_colors=True), target="x.glb")


def test_a_resumed_run_keeps_its_settings(tmp_path):
    saved = tmp_path / "r.m3d"
    done = invoke(["coarse", "a red cube", *FLAGS, "--save-every", "1", "-o", str(saved), "-q"])
    assert done.returncode == 0, done.stderr.decode()
    again = invoke(
        ["coarse", "--resume", str(saved), "--batch", "2", "-o", str(saved), "--overwrite", "-q"]
    )
    assert again.returncode == 2
    assert "the run was made with batch 1, not 2" in again.stderr.decode()
    longer = invoke(
        ["coarse", "--resume", str(saved), "--iters", "3", "-o", str(saved), "--overwrite", "-q"]
    )
    assert longer.returncode == 0, longer.stderr.decode()
    assert _read(saved).manifest.lineage[-1].iterations == 3
