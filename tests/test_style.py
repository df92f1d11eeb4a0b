"""Reference images as guidance in the stages: --style and --reference on coarse, edit and
refine, from the command line and from Python alike; what the checkpoint records of them;
resuming with the images a run was made with; and bad input refused in one line."""

import hashlib
import json

import numpy as np
import pytest
import torch
from builders import (
    prior_file,
    sphere_field_checkpoint,
    tiny_latent_prior,
    tiny_pixel_prior,
    tiny_referenced_prior,
)
from helpers import invoke
from test_bad_input import error_line

from m3d.errors import InputError
from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.images import write_image
from m3d.stages import coarse, edit, refine
from m3d.stages.request import Given

pytestmark = pytest.mark.usefixtures("one_thread")  # bit for bit

SMALL = {"iters": 2, "batch": 1, "resolution": 16}
FLAGS = ["--preset", "cpu", "--iters", "2", "--batch", "1", "--resolution", "16", "-q"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Image-conditioned tiny priors as files, two style pictures, a field and a non-image."""
    folder = tmp_path_factory.mktemp("style")
    prior_file(folder / "pixel.prior", tiny_referenced_prior())
    prior_file(folder / "latent.prior", tiny_referenced_prior(latent=True))
    prior_file(folder / "plain-latent.prior", tiny_latent_prior())
    prior_file(folder / "plain-pixel.prior", tiny_pixel_prior())
    g = np.random.default_rng(0)
    write_image(folder / "red.png", np.clip(g.random((24, 24, 3)) * 0.3 + [0.7, 0, 0], 0, 1))
    write_image(folder / "blue.png", np.clip(g.random((24, 24, 3)) * 0.3 + [0, 0, 0.7], 0, 1))
    (folder / "notes.png").write_text("not a picture\n")
    (folder / "f.m3d").write_bytes(checkpoint_to_bytes(sphere_field_checkpoint()))
    return folder


def _read(path):
    return checkpoint_from_bytes(path.read_bytes(), str(path))


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _coarse(files, out, *extra):
    prior = ["--prior", str(files / "pixel.prior")]
    done = invoke(["coarse", "a cube", *prior, *FLAGS, *extra, "-o", str(out), "--overwrite"])
    assert done.returncode == 0, done.stderr.decode()
    return _read(out)


def test_a_style_image_guides_the_run_and_is_recorded_with_its_weights(files, tmp_path):
    styled = _coarse(files, tmp_path / "s.m3d", "--style", str(files / "red.png"))
    plain = _coarse(files, tmp_path / "p.m3d")
    other = _coarse(files, tmp_path / "o.m3d", "--style", str(files / "blue.png"))
    record = styled.manifest.lineage[-1].config
    assert record["style_image"] == _sha(files / "red.png") and record["reference_images"] == []
    assert (record["style_weights"], record["style_below"]) == ([50.0, 50.0], 0.5)
    assert plain.manifest.lineage[-1].config["style_image"] == ""
    name = "geometry.density_albedo.out.weight"
    assert not torch.equal(styled.tensors[name], plain.tensors[name])
    assert not torch.equal(styled.tensors[name], other.tensors[name])
    # Below a threshold of 0 the image never guides: the text's guidance at w_text + w_joint.
    never = _coarse(
        files, tmp_path / "n.m3d", "--style", str(files / "red.png"), "--style-below", "0"
    )
    assert torch.allclose(never.tensors[name], plain.tensors[name], atol=1e-5)
    # m3d info shows the images' hashes, the weights and the threshold.
    shown = invoke(["info", str(tmp_path / "s.m3d")])
    lineage = json.loads(shown.stdout)["manifest"]["lineage"][-1]["config"]
    assert lineage["style_image"] == record["style_image"] and lineage["style_below"] == 0.5


def test_the_python_api_is_the_command_line(files, tmp_path):
    out = tmp_path / "c.m3d"
    flags = ["--style", str(files / "red.png"), "--style-weights", "40,60", "--style-below", "0.7"]
    command = _coarse(files, out, *flags)
    options = SMALL | {"style_weights": (40.0, 60.0), "style_below": 0.7}
    given = Given(
        "a cube",
        preset="cpu",
        prior=str(files / "pixel.prior"),
        options=options,
        style=str(files / "red.png"),
    )
    library = coarse.run(coarse.resolve(given))
    assert library.tensors.keys() == command.tensors.keys()
    for name, tensor in library.tensors.items():
        assert torch.equal(tensor, command.tensors[name]), name
    assert library.manifest.lineage[-1].config == command.manifest.lineage[-1].config


def test_content_references_are_recorded_by_view(files, tmp_path):
    refs = [
        "--reference",
        f"back={files / 'blue.png'}",
        "--reference",
        f"front={files / 'red.png'}",
    ]
    made = _coarse(files, tmp_path / "r.m3d", *refs)
    assert made.manifest.lineage[-1].config["reference_images"] == [
        f"front={_sha(files / 'red.png')}",
        f"back={_sha(files / 'blue.png')}",
    ]
    plain = _coarse(files, tmp_path / "p.m3d")
    name = "geometry.density_albedo.out.weight"
    assert not torch.equal(made.tensors[name], plain.tensors[name])


def test_a_resumed_run_needs_the_images_it_was_made_with(files, tmp_path):
    saved = tmp_path / "r.m3d"
    style = ["--style", str(files / "red.png")]
    _coarse(files, saved, *style, "--save-every", "1")
    prior = ["--prior", str(files / "pixel.prior")]
    resume = ["coarse", "--resume", str(saved), *prior, "--iters", "3", "-o", str(saved)]
    resume += ["--overwrite", "-q"]
    line = error_line(invoke(resume))
    assert "the run was made with the style image sha256" in line and "not none" in line
    line = error_line(invoke([*resume, "--style", str(files / "blue.png")]))
    assert "give the images it was made with" in line
    line = error_line(invoke([*resume, *style, "--style-weights", "40,60"]))
    assert "the run was made with style_weights (50.0, 50.0), not (40.0, 60.0)" in line
    done = invoke([*resume, *style])
    assert done.returncode == 0, done.stderr.decode()
    assert _read(saved).manifest.lineage[-1].iterations == 3
    # A run made without images is resumed without them.
    plain = tmp_path / "p.m3d"
    _coarse(files, plain, "--save-every", "1")
    again = ["coarse", "--resume", str(plain), *prior, "-o", str(plain), "--overwrite", "-q"]
    line = error_line(invoke([*again, *style]))
    assert "made with no reference images" in line and "leave --style and --reference out" in line


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--style", "{f}/missing.png"], "--style: {f}/missing.png: no such image file"),
        (["--style", "{f}/notes.png"], "--style: {f}/notes.png: not an image OpenImageIO can read"),
        (["--reference", "left={f}/red.png"], "--reference left=...: not a view; use one of front"),
        (["--reference", "front"], "'front': give VIEW=IMAGE"),
        (["--style-weights", "50,-1", "--style", "{f}/red.png"], "numbers each at least 0"),
        (["--style-weights", "50", "--style", "{f}/red.png"], "give 2 numbers separated"),
        (["--style-below", "1.5", "--style", "{f}/red.png"], "1.5 is not in the range 0.0<=x<=1.0"),
        (["--style-below", "0.3"], "--style-below: weighs the image guidance; give --style"),
        (
            ["--style", "{f}/red.png", "--reference", "front={f}/red.png"],
            "--style and --reference: give a style image or content references",
        ),
    ],
)
def test_bad_guidance_is_one_line(files, tmp_path, flags, message):
    flags = [f.format(f=files) for f in flags]
    prior = ["--prior", str(files / "pixel.prior")]
    result = invoke(["coarse", "a cube", *prior, *FLAGS, *flags, "-o", str(tmp_path / "x.m3d")])
    assert message.format(f=files) in error_line(result)
    assert not (tmp_path / "x.m3d").exists()


def test_a_prior_that_reads_no_images_is_named_with_what_would(files, tmp_path):
    style = ["--style", str(files / "red.png"), "-o", str(tmp_path / "x.m3d")]
    plain = ["--prior", str(files / "plain-pixel.prior")]
    line = error_line(invoke(["coarse", "a red cube", *FLAGS, *plain, *style]))
    named = f"--style: --prior {files / 'plain-pixel.prior'} has no image conditioning"
    assert line.startswith(f"m3d coarse: error: {named}")
    assert "diffusers:PATH#ip-adapter=DIR" in line and "trained with reference images" in line
    refs = ["--reference", f"front={files / 'red.png'}", "-o", str(tmp_path / "y.m3d")]
    plain = ["--prior", str(files / "plain-latent.prior")]
    line = error_line(invoke(["refine", str(files / "f.m3d"), *FLAGS, *plain, *refs]))
    assert f"--reference: --prior {files / 'plain-latent.prior'} has no image conditioning" in line


def test_edit_and_refine_take_a_style_as_coarse_does(files):
    field = _read(files / "f.m3d")
    latent = str(files / "latent.prior")
    options = {**SMALL, "grid": 8}
    styled = Given(
        prior=latent,
        pixel_prior=str(files / "pixel.prior"),
        preset="cpu",
        options=options,
        input=field,
        style=str(files / "red.png"),
    )
    request = refine.resolve(styled)
    assert request.guide is not None and set(request.guide.images) == {"style"}
    mesh = refine.run(request)
    assert mesh.manifest.lineage[-1].config["style_image"] == _sha(files / "red.png")
    plain = refine.run(
        refine.resolve(Given(prior=latent, preset="cpu", options=options, input=field))
    )
    name = "material.albedo.out.weight"
    assert not torch.equal(mesh.tensors[name], plain.tensors[name])
    # An edit, with a pixel prior beside that reads no images: it scores the text.
    given = Given(
        prompt="a cube",
        prior=latent,
        pixel_prior=str(files / "plain-pixel.prior"),
        preset="cpu",
        options=SMALL,
        input=field,
        style=str(files / "red.png"),
    )
    record = edit.run(edit.resolve(given)).manifest.lineage[-1].config
    assert record["style_image"] == _sha(files / "red.png")
    assert record["pixel_prior"] == str(files / "plain-pixel.prior")
    assert record["pixel_weight"] > 0


def test_references_go_to_every_image_conditioned_prior_of_the_run(files):
    from m3d.priors.load import open_prior
    from m3d.stages.guidance import Guide

    pixel = open_prior(str(files / "pixel.prior"), "pixel")
    plain = open_prior(str(files / "plain-pixel.prior"), "pixel")
    guide = Guide({"style": torch.rand(1, 3, 8, 8)})
    latent = open_prior(str(files / "latent.prior"), "latent").model
    both = guide.encoded(latent, pixel.model)
    assert both.prior.tokens.shape[0] == 1 and both.pixel is not None
    assert guide.encoded(latent, plain.model).pixel is None
    with pytest.raises(InputError, match="no image conditioning"):
        guide.encoded(plain.model)


def _style_sweep(files, tmp_path):
    from m3d.batch.jobs import read_jobs

    jobs_file = tmp_path / "jobs.jsonl"
    entry = {
        "prompt": "a cube",
        "prior": str(files / "pixel.prior"),
        "style": str(files / "{colour}.png"),
        "vars": {"colour": ["red", "blue"]},
        "coarse": {**SMALL, "style_weights": [40, 60]},
        "refine": False,
        "preset": "cpu",
    }
    jobs_file.write_text(json.dumps(entry) + "\n")
    return read_jobs(jobs_file)


def test_a_batch_sweep_varies_the_style_image(files, tmp_path):
    jobs = _style_sweep(files, tmp_path)
    assert [j.style for j in jobs] == [str(files / "red.png"), str(files / "blue.png")]
    assert jobs[0].id != jobs[1].id and jobs[0].coarse["style_weights"] == [40, 60]


@pytest.mark.slow
def test_a_batch_job_runs_its_stages_with_its_style(files, tmp_path):
    from m3d.batch.pipeline import run_job

    jobs = _style_sweep(files, tmp_path)
    record = run_job(jobs[0], tmp_path / "out", None, "cpu")
    assert record["status"] == "done", record["error"]
    made = _read(tmp_path / "out" / "field.m3d").manifest.lineage[-1].config
    assert made["style_image"] == _sha(files / "red.png")
    assert made["style_weights"] == [40.0, 60.0]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"style": "missing.png"}, "style 'missing.png': no such image file"),
        ({"reference": {"left": "a.png"}}, "reference.left: not a view; use front, side"),
        ({"reference": "front.png"}, "reference: give a table of images by view"),
        ({"style": "{shade}.png"}, "use only the sweep's {variables}"),
        ({"coarse": {"style_image": "x"}}, "coarse.style_image: m3d coarse has no option"),
    ],
)
def test_a_batch_job_s_images_are_checked_before_any_work(files, tmp_path, change, message):
    from m3d.batch.jobs import read_jobs

    entry = {"prompt": "a {colour} cube", "vars": {"colour": ["red"]}, **change}
    jobs_file = tmp_path / "jobs.jsonl"
    jobs_file.write_text(json.dumps(entry) + "\n")
    with pytest.raises(InputError, match=message.replace("{", r"\{").replace("}", r"\}")):
        read_jobs(jobs_file)
