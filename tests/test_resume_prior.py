"""`--resume` loads the prior named on the command line, or a recorded builtin prior with the
recorded weights: never a file or folder that a checkpoint names."""

import shutil
from dataclasses import replace

import pytest
from helpers import invoke

from m3d.errors import InputError
from m3d.formats.checkpoint import checkpoint_to_bytes, read_checkpoint_file
from m3d.formats.manifest import PriorRef
from m3d.priors.load import prior_ref, resume_prior, shipped_weights

TINY = ("--iters", "1", "--batch", "1", "--resolution", "16")


@pytest.fixture(scope="module")
def coarse_run(tmp_path_factory):
    """A one-iteration coarse run with the builtin pixel prior, saved with its optimizer."""
    path = tmp_path_factory.mktemp("run") / "cube.field.m3d"
    out = invoke(["coarse", "a red cube", *TINY, "--save-every", "1", "-o", str(path)])
    assert out.returncode == 0, out.stderr.decode()
    return path


@pytest.fixture
def loaded(monkeypatch):
    """The --prior values m3d loads a prior for, in order."""
    import m3d.priors.load

    calls, real = [], m3d.priors.load.load_prior
    monkeypatch.setattr(
        m3d.priors.load,
        "load_prior",
        lambda value, *a, **k: calls.append(value) or real(value, *a, **k),
    )
    return calls


def _recording(coarse_run, tmp_path, prior: PriorRef):
    """A copy of the coarse run whose manifest records `prior`."""
    checkpoint = read_checkpoint_file(coarse_run)
    rewritten = replace(checkpoint, manifest=replace(checkpoint.manifest, prior=prior))
    path = tmp_path / "rewritten.field.m3d"
    path.write_bytes(checkpoint_to_bytes(rewritten))
    return path


def _resume(path, *extra):
    return invoke(
        ["coarse", "--resume", str(path), "--iters", "2", *extra, "-o", str(path) + ".out"]
    )


def test_the_run_records_the_builtin_prior_and_resumes_with_it(coarse_run, tmp_path, loaded):
    recorded = read_checkpoint_file(coarse_run).manifest.prior
    assert recorded == prior_ref("builtin:pixel", "pixel") and recorded.sha256
    path = tmp_path / "copy.field.m3d"
    shutil.copy(coarse_run, path)
    out = _resume(path)
    assert out.returncode == 0, out.stderr.decode()
    assert loaded == ["builtin:pixel"]
    resumed = read_checkpoint_file(str(path) + ".out").manifest
    assert resumed.prior == recorded and resumed.lineage[-1].iterations == 2


@pytest.mark.parametrize("kind", ["file", "diffusers", "onnx"])
def test_a_recorded_file_or_folder_is_never_followed(coarse_run, tmp_path, loaded, kind):
    weights = tmp_path / "pixel.prior"  # a real prior file, with its real hash: still not opened
    shutil.copy(shipped_weights("pixel"), weights)
    folder = tmp_path / "somewhere"
    folder.mkdir()
    prior = {
        "file": prior_ref(str(weights), "pixel"),
        "diffusers": PriorRef(f"diffusers:{folder}"),
        "onnx": PriorRef(f"onnx:{folder}"),
    }[kind]
    out = _resume(_recording(coarse_run, tmp_path, prior))
    stderr = out.stderr.decode()
    assert out.returncode == 2, stderr
    assert f"the run was made with the prior {prior.id!r}" in stderr
    assert "pass --prior explicitly" in stderr and stderr.count("\n") == 1
    assert loaded == [] and not (tmp_path / "rewritten.field.m3d.out").exists()


def test_with_prior_given_the_run_resumes(coarse_run, tmp_path, loaded):
    path = _recording(coarse_run, tmp_path, PriorRef("diffusers:/somewhere"))  # no hash recorded
    out = _resume(path, "--prior", "builtin")
    assert out.returncode == 0, out.stderr.decode()
    assert loaded == ["builtin"]
    assert read_checkpoint_file(str(path) + ".out").manifest.lineage[-1].iterations == 2


def test_a_builtin_prior_with_other_weights_is_refused(coarse_run, tmp_path, loaded):
    path = _recording(coarse_run, tmp_path, PriorRef("builtin:pixel", "0" * 64))
    for extra in ((), ("--prior", "builtin"), ("--prior", "builtin:pixel")):
        out = _resume(path, *extra)
        stderr = out.stderr.decode()
        assert out.returncode == 2, stderr
        assert "made with builtin:pixel (weights sha256 000000000000…)" in stderr
        assert stderr.count("\n") == 1
    assert loaded == []


def test_a_coarse_run_made_with_the_latent_prior_resumes_with_it(coarse_run, tmp_path, loaded):
    path = _recording(coarse_run, tmp_path, prior_ref("builtin:latent", "latent"))
    out = _resume(path)
    assert out.returncode == 0, out.stderr.decode()
    assert loaded == ["builtin:latent"]


def test_resume_prior_decides_without_loading(tmp_path):
    latent = prior_ref("builtin:latent", "latent")
    assert resume_prior(None, None, "latent") is None
    assert resume_prior(latent, None, "latent") == "builtin:latent"
    assert resume_prior(PriorRef("builtin"), None, "latent") == "builtin"  # no hash: allowed
    assert resume_prior(latent, "builtin", "latent") == "builtin"
    assert resume_prior(PriorRef("x.prior"), "other.prior", "latent") == "other.prior"
    assert resume_prior(latent, "missing.prior", "latent") == "missing.prior"  # its load says why
    other = tmp_path / "other.prior"
    other.write_bytes(b"other weights")
    with pytest.raises(InputError, match=f"but --prior {other} has weights"):
        resume_prior(latent, str(other), "latent")
    with pytest.raises(InputError, match="has no weights file to compare"):
        resume_prior(latent, f"diffusers:{tmp_path}", "latent")
    for recorded in ("x.prior", "diffusers:x", "onnx:x", "builtin:other"):
        with pytest.raises(InputError, match="pass --prior explicitly"):
            resume_prior(PriorRef(recorded), None, "latent")
    with pytest.raises(InputError, match="refine needs a latent prior"):
        resume_prior(prior_ref("builtin:pixel", "pixel"), None, "latent")


def test_refine_resume_refuses_a_recorded_path(m3d, tmp_path, loaded):
    from builders import sphere_dmtet_checkpoint

    from m3d.stages.config import PRESETS
    from m3d.stages.refine import start_run

    cfg = replace(PRESETS["cpu"].refine, iters=1)
    crafted = PriorRef(str(tmp_path / "crafted.prior"))
    run = start_run(sphere_dmtet_checkpoint(), "m.m3d", cfg, 0, crafted, prompt="a red cube")
    path = tmp_path / "mesh.m3d"
    path.write_bytes(checkpoint_to_bytes(run.checkpoint(with_optimizer=True)))
    out = m3d("refine", "--resume", str(path), "-o", str(tmp_path / "out.m3d"))
    stderr = out.stderr.decode()
    assert out.returncode == 2 and "pass --prior explicitly" in stderr, stderr
    assert stderr.count("\n") == 1 and loaded == []
