"""The stages from Python give exactly what the commands give, and check their input the same."""

from dataclasses import replace

import pytest
import torch
from helpers import invoke

from m3d.errors import InputError
from m3d.formats.checkpoint import checkpoint_from_bytes
from m3d.priors.load import load_prior, prior_ref
from m3d.stages import coarse, export, refine
from m3d.stages.config import PRESETS, override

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


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Bit-for-bit equality needs one thread: refine's parallel CPU reductions add in an order
    that varies from run to run (about 1e-6 after two iterations)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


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
    prior, _ = load_prior(None, "pixel")
    cfg = override(CPU.coarse, SMALL)
    result = coarse.run("a red cube", cfg, prior, seed=3, prior_ref=prior_ref(None, "pixel"))
    _assert_same(result, _read(pipeline / "f.m3d"))
    # The guidance used is the prior's own, and recorded as such.
    assert result.manifest.lineage[-1].config["guidance_scale"] == prior.guidance_scale


def test_refine_and_export_from_python_are_the_commands(pipeline):
    prior, _ = load_prior(None, "latent")
    pixel, _ = load_prior("builtin:pixel", "pixel")  # the command's pixel prior beside it
    field = _read(pipeline / "f.m3d")
    cfg = override(CPU.refine, SMALL)
    mesh = refine.run(field, cfg, prior, extract=CPU.extract, prior_ref=prior_ref(None, "latent"),
                      pixel_prior=pixel, pixel_prior_name="builtin:pixel")  # fmt: skip
    _assert_same(mesh, _read(pipeline / "m.m3d"))
    files, _ = export.run(mesh, CPU.export, target="m.glb")
    assert list(files) == ["m.glb"] and files["m.glb"] == (pipeline / "m.glb").read_bytes()


def test_an_explicit_guidance_scale_wins_and_is_recorded(tmp_path):
    out = tmp_path / "g.m3d"
    done = invoke(["coarse", "a red cube", *FLAGS, "--iters", "1", "--guidance-scale", "7", "-o",
                   str(out), "-q"])  # fmt: skip
    assert done.returncode == 0, done.stderr.decode()
    assert _read(out).manifest.lineage[-1].config["guidance_scale"] == 7.0


def test_stages_check_their_input_as_the_commands_do(pipeline):
    pixel, _ = load_prior(None, "pixel")
    latent, _ = load_prior(None, "latent")
    cfg = override(CPU.coarse, SMALL)
    with pytest.raises(InputError, match="give a PROMPT"):
        coarse.run("   ", cfg, pixel)
    with pytest.raises(InputError, match="'batch' must be at least 1, got 0"):
        coarse.run("a red cube", replace(cfg, batch=0), pixel)
    with pytest.raises(InputError, match="not in the builtin priors. vocabulary"):
        coarse.run("a red frobnicator", cfg, pixel)
    mesh = _read(pipeline / "m.m3d")
    with pytest.raises(InputError, match="is already a dmtet checkpoint"):
        refine.run(mesh, override(CPU.refine, SMALL), latent, extract=CPU.extract, source="m")
    with pytest.raises(InputError, match="refine needs a latent prior"):
        refine.run(mesh, override(CPU.refine, SMALL), pixel)
    with pytest.raises(InputError, match="--no-texture and --vertex-colors: choose one"):
        export.run(mesh, replace(CPU.export, texture=False, vertex_colors=True), target="x.glb")


def test_a_resumed_run_keeps_its_settings(tmp_path):
    saved = tmp_path / "r.m3d"
    done = invoke(["coarse", "a red cube", *FLAGS, "--save-every", "1", "-o", str(saved), "-q"])
    assert done.returncode == 0, done.stderr.decode()
    again = invoke(["coarse", "--resume", str(saved), "--batch", "2", "-o", str(saved),
                    "--overwrite", "-q"])  # fmt: skip
    assert again.returncode == 2
    assert "the run was made with batch 1, not 2" in again.stderr.decode()
    longer = invoke(["coarse", "--resume", str(saved), "--iters", "3", "-o", str(saved),
                     "--overwrite", "-q"])  # fmt: skip
    assert longer.returncode == 0, longer.stderr.decode()
    assert _read(saved).manifest.lineage[-1].iterations == 3
