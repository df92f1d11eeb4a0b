"""The `m3d extract` and `m3d refine` commands: pipes, previews, interruption and resume, errors."""

import json
import signal
import subprocess
import time
from dataclasses import replace

import pytest
import torch
from builders import (
    sphere_dmtet_checkpoint,
    sphere_field_checkpoint,
    tiny_latent_prior,
    tiny_pixel_prior,
)
from helpers import M3D, run, scored

from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes


@pytest.fixture(scope="module")
def prior_files(tmp_path_factory):
    """(pixel, latent) tiny random prior files written by the training recipes' code."""
    from training.recipes import LatentRecipe, LatentTrainConfig, PixelRecipe, TrainConfig
    from training.run import named_parameters, to_checkpoint

    folder = tmp_path_factory.mktemp("priors")
    pixel = PixelRecipe(tiny_pixel_prior(), TrainConfig(steps=1))
    latent = LatentRecipe(tiny_latent_prior(), LatentTrainConfig(steps=1, scenes=1, views=1))
    paths = []
    for name, recipe in (("pixel", pixel), ("latent", latent)):
        optimizer = torch.optim.Adam(named_parameters(recipe).values())
        path = folder / f"{name}.prior"
        path.write_bytes(checkpoint_to_bytes(to_checkpoint(recipe, optimizer, 1, seconds=0.1)))
        paths.append(str(path))
    return paths


COARSE = ["--iters", "2", "--batch", "1", "--resolution", "16"]
FAST = ["--iters", "2", "--batch", "1", "--resolution", "32"]


@pytest.mark.slow
def test_coarse_pipes_into_refine_and_the_result_is_scored(tmp_path, m3d, prior_files):
    pixel, latent = prior_files
    coarse = subprocess.Popen(
        [str(M3D), "-q", "coarse", "a red cube", "--prior", pixel, *COARSE], stdout=subprocess.PIPE
    )
    out = tmp_path / "cube.mesh.m3d"
    refine = subprocess.run(
        [str(M3D), "refine", "--prior", latent, *FAST, "--grid", "16", "-o", str(out)],
        stdin=coarse.stdout,
        capture_output=True,
        timeout=120,
    )
    coarse.stdout.close()
    assert coarse.wait(timeout=120) == 0 and refine.returncode == 0, refine.stderr.decode()
    assert "refine: iteration 2/2" in refine.stderr.decode()
    info = json.loads(m3d("info", str(out)).stdout)["manifest"]
    assert info["kind"] == "dmtet" and info["prompt"] == "a red cube"
    assert [r["stage"] for r in info["lineage"]] == ["coarse", "extract", "refine"]
    assert info["prior"]["id"] == latent
    coarse_cfg, refine_cfg = info["lineage"][0]["config"], info["lineage"][-1]["config"]
    from m3d.priors.builtin.model import BuiltinLatentPrior, BuiltinPixelPrior

    assert coarse_cfg["guidance_scale"] == BuiltinPixelPrior.guidance_scale  # the priors' own
    assert refine_cfg["guidance_scale"] == BuiltinLatentPrior.guidance_scale != 100.0
    scores = m3d("eval", str(out), "--prompt", "a red cube", "--resolution", "32")
    assert scores.returncode == 0, scores.stderr.decode()
    assert json.loads(scores.stdout) == scored(out, "a red cube", resolution=32)


def test_extract_then_refine_with_a_new_prompt_and_a_preview(tmp_path, m3d, prior_files):
    field, dmtet = tmp_path / "f.m3d", tmp_path / "d.m3d"
    field.write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    made = m3d("extract", str(field), "--grid", "16", "--threshold", "2", "-o", str(dmtet))
    assert made.returncode == 0, made.stderr.decode()
    preview = tmp_path / "previews"
    preview.mkdir()
    out = tmp_path / "r.m3d"
    result = m3d(
        "refine",
        str(dmtet),
        "--prompt",
        "a red sphere with white dots",
        "--prior",
        prior_files[1],
        *FAST,
        "--score",
        "ism",
        "--preview",
        str(preview),
        "-o",
        str(out),
    )
    assert result.returncode == 0, result.stderr.decode()
    manifest = json.loads(m3d("info", str(out)).stdout)["manifest"]
    assert manifest["prompt"].endswith("white dots")
    assert manifest["lineage"][-1]["config"]["score"] == "ism"
    assert (preview / "refine.png").stat().st_size > 1000


def test_an_interrupted_refine_keeps_its_work_and_resumes(tmp_path, prior_files):
    field = tmp_path / "f.m3d"
    field.write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    out = tmp_path / "run.m3d"
    args = ["--prior", prior_files[1], "--batch", "1", "--resolution", "32", "-o", str(out)]
    process = subprocess.Popen(
        [
            str(M3D),
            "refine",
            str(field),
            "--grid",
            "12",
            "--iters",
            "10000",
            "--save-every",
            "1",
            *args,
        ],
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 100
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=60) == 130
    saved = checkpoint_from_bytes(out.read_bytes(), str(out))
    done = saved.manifest.lineage[-1].iterations
    assert saved.manifest.optimizer is not None and 1 <= done < 10000
    last = process.stderr.read().decode().strip().splitlines()[-1]
    assert last == (
        f"m3d refine: interrupted; saved {out} at iteration {done}; continue it with --resume {out}"
    )
    again = run(
        [str(M3D), "refine", "--resume", str(out), "--iters", str(done + 1), *args, "--overwrite"]
    )
    assert again.returncode == 0, again.stderr.decode()
    assert f"iteration {done + 1}/{done + 1}" in again.stderr.decode()
    resumed = checkpoint_from_bytes(out.read_bytes(), str(out))
    assert resumed.manifest.lineage[-1].iterations == done + 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["FIELD", "--prompt", "a red dragon"], "'dragon' not in the builtin priors' vocabulary"),
        (["FIELD", "--prior", "PIXEL"], "refine needs a latent prior"),
        (["FIELD", "--threshold", "high"], "'--threshold': 'high': give 'auto' or a number"),
        (["FIELD", "--threshold", "1000"], "that level gives an empty or all-full mesh"),
        (["DMTET", "--grid", "8"], "--grid and --threshold apply to a field checkpoint"),
        (["FIELD", "--save-every", "5"], "--save-every writes the checkpoint to OUTPUT"),
        (["PIXEL"], "is a prior checkpoint"),
        (["FIELD", "--as", "field", "--score", "ism"], "--score: a mesh refine's setting"),
        (["FIELD", "--as", "field", "--texture-lr", "1"], "--texture-lr: a mesh refine's"),
        (
            ["FIELD", "--as", "field", "--random-background", "0.5"],
            "--random-background: a mesh refine's",
        ),
        (["FIELD", "--pixel-weight", "5"], "--pixel-weight 5: no pixel prior comes with --prior"),
        (["FIELD", "--pixel-prior", "LATENT"], "--pixel-prior LATENT: a latent prior"),
        (["FIELD", "--pixel-prior", "nowhere.prior"], "nowhere.prior"),
    ],
)
def test_refine_refuses_bad_input_in_one_line(args, message, m3d, tmp_path, prior_files):
    field, dmtet = tmp_path / "f.m3d", tmp_path / "d.m3d"
    field.write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    dmtet.write_bytes(checkpoint_to_bytes(sphere_dmtet_checkpoint()))
    names = {"FIELD": str(field), "DMTET": str(dmtet), "PIXEL": prior_files[0]}
    names["LATENT"] = prior_files[1]
    message = message.replace("LATENT", prior_files[1])
    args = [names.get(a, a) for a in args]
    if "--prior" not in args:
        args += ["--prior", prior_files[1]]
    output = [] if "--save-every" in args else ["-o", str(tmp_path / "x.m3d")]
    result = m3d("refine", *args, *FAST, *output, cwd=tmp_path)
    assert result.returncode == 2 and message in result.stderr.decode(), result.stderr.decode()
    assert len(result.stderr.decode().strip().splitlines()) == 1
    assert not (tmp_path / "x.m3d").exists()


def test_a_given_pixel_prior_scores_the_views_and_is_recorded(m3d, tmp_path, prior_files):
    from m3d.priors.load import pixel_companion

    pixel, latent = prior_files
    field, out = tmp_path / "f.m3d", tmp_path / "m.m3d"
    field.write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    done = m3d(
        "refine",
        str(field),
        "--prior",
        latent,
        "--pixel-prior",
        pixel,
        "--pixel-weight",
        "7",
        *FAST,
        "--grid",
        "16",
        "-o",
        str(out),
    )
    assert done.returncode == 0, done.stderr.decode()
    record = checkpoint_from_bytes(out.read_bytes(), str(out)).manifest.lineage[-1]
    assert record.config["pixel_weight"] == 7.0
    alone = tmp_path / "a.m3d"  # a recipe's latent prior file comes with no pixel prior
    done = m3d("refine", str(field), "--prior", latent, *FAST, "--grid", "16", "-o", str(alone))
    assert done.returncode == 0, done.stderr.decode()
    assert (
        checkpoint_from_bytes(alone.read_bytes(), "a").manifest.lineage[-1].config["pixel_weight"]
        == 0.0
    )
    assert pixel_companion(None) == pixel_companion("builtin") == "builtin:pixel"
    assert pixel_companion("builtin:latent") == "builtin:pixel"
    assert pixel_companion("builtin:pixel") is None and pixel_companion(latent) is None
    assert pixel_companion("diffusers:/some/sd") is None


def test_a_resume_reloads_the_builtin_pixel_prior_it_recorded_and_no_file(m3d, tmp_path):
    field, out = tmp_path / "f.m3d", tmp_path / "m.m3d"
    field.write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    first = m3d(
        "refine",
        str(field),
        "--iters",
        "1",
        "--batch",
        "1",
        "--resolution",
        "32",
        "--grid",
        "16",
        "--save-every",
        "1",
        "-o",
        str(out),
    )
    assert first.returncode == 0, first.stderr.decode()
    config = checkpoint_from_bytes(out.read_bytes(), str(out)).manifest.lineage[-1].config
    assert (config["pixel_prior"], config["pixel_weight"]) == ("builtin:pixel", 40.0)
    saved = checkpoint_from_bytes(out.read_bytes(), str(out))
    again = m3d("refine", "--resume", str(out), "--iters", "2", "-o", str(out), "--overwrite")
    assert again.returncode == 0, again.stderr.decode()
    resumed = checkpoint_from_bytes(out.read_bytes(), str(out)).manifest.lineage[-1]
    assert resumed.iterations == 2 and resumed.config["pixel_prior"] == "builtin:pixel"
    # A run recorded beside a prior file is not continued with what its checkpoint names.
    record = saved.manifest.lineage[-1]
    named = replace(record, config={**record.config, "pixel_prior": "/elsewhere/x.prior"})
    lineage = (*saved.manifest.lineage[:-1], named)
    other = tmp_path / "o.m3d"
    manifest = replace(saved.manifest, lineage=lineage)
    other.write_bytes(checkpoint_to_bytes(replace(saved, manifest=manifest)))
    refused = m3d("refine", "--resume", str(other), "--iters", "3", "-o", str(other), "--overwrite")
    assert refused.returncode == 2, refused.stderr.decode()
    assert "the prior '/elsewhere/x.prior'; m3d does not open" in refused.stderr.decode()
    assert "pass --pixel-prior explicitly" in refused.stderr.decode()
