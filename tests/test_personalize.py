"""`m3d personalize`: DreamBooth on the builtin priors (both, one file) and LoRA on Stable
Diffusion, with the file reloaded, resumed and refused as a user would meet it."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from builders import tiny_latent_prior, tiny_pipelines, tiny_pixel_prior

from m3d.errors import InputError
from m3d.formats.checkpoint import read_checkpoint_file
from m3d.formats.images import write_image
from m3d.priors.load import load_prior
from m3d.priors.sample import sample

FEW = ["--pixel-iters", "3", "--latent-iters", "2", "--class-images", "2"]
FEWER = ["--pixel-iters", "1", "--latent-iters", "1", "--class-images", "0"]


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("M3D_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture
def cli(m3d):
    """m3d's command line in this process: (exit code, stdout, stderr)."""

    def call(*args):
        result = m3d(*args)
        return result.returncode, result.stdout, result.stderr

    return call


@pytest.fixture
def views(tmp_path):
    """Four RGBA renders of a teal cube (a colour the world has no word for)."""
    from m3d.render.cameras import COARSE_CAMERAS, sample_cameras
    from m3d.world.captions import Description
    from m3d.world.render import render

    generator = torch.Generator().manual_seed(0)
    shot = render(
        Description("cube", (("body", "#008080"),)),
        sample_cameras(4, COARSE_CAMERAS, generator),
        48,
        generator,
        "diffuse",
    )
    paths = []
    for i in range(4):
        rgba = torch.cat([shot.images[i], shot.masks[i][..., None]], -1).numpy()
        paths.append(tmp_path / f"view{i}.png")
        write_image(paths[-1], np.ascontiguousarray(rgba))
    return [str(p) for p in paths]


def test_both_builtin_priors_are_personalized_into_one_file(cli, views, tmp_path):
    out = tmp_path / "teal.prior"
    code, _, err = cli(
        "personalize", *views, "--token", "[V]", "--class-word", "cube", "-o", str(out), *FEW
    )
    assert code == 0, err
    assert b"personalize pixel" in err and b"personalize latent" in err  # progress of each
    checkpoint = read_checkpoint_file(out, ("prior",))
    record = checkpoint.manifest.lineage[-1]
    assert record.stage == "personalize" and record.config["token"] == "[v]"
    assert [i["sha256"] for i in record.config["images"]] == [
        hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in views
    ]
    assert checkpoint.manifest.optimizer is None  # a finished file
    for space in ("pixel", "latent"):
        personal, _ = load_prior(str(out), space)
        base, _ = load_prior(f"builtin:{space}", space)
        assert personal.space == space and personal.config.tokens == ("[v]",)
        rows = personal.text_encoder.tokens.weight
        # every word of the world keeps its embedding; the identifier's row is new
        assert torch.equal(rows[:-1], base.text_encoder.tokens.weight)
        embedded = personal.encode_prompts(["a [V] cube, front view"], [""]).cond
        assert torch.isfinite(embedded).all()
        # the class prompt still encodes as it did (the text encoder is unchanged for it)
        class_prompt = ["a cube, front view"]
        assert torch.allclose(
            personal.encode_prompts(class_prompt, [""]).cond,
            base.encode_prompts(class_prompt, [""]).cond,
        )
        changed = any(
            not torch.equal(a, b)
            for a, b in zip(personal.denoiser.parameters(), base.denoiser.parameters(), strict=True)
        )
        assert changed, f"the {space} denoiser was fine-tuned"
        with torch.no_grad():
            one = sample(personal, ["a [v] cube, side view"], torch.Generator().manual_seed(3), 4)
            two = sample(personal, ["a [v] cube, side view"], torch.Generator().manual_seed(3), 4)
        assert torch.equal(one, two), "sampling is deterministic per seed"
    with pytest.raises(Exception, match=r"'dragon'.*\[v\]"):  # other unknown words still fail
        personal.encode_prompts(["a [v] dragon"], [""])
    code, info, _ = cli("prior", "info", "--prior", str(out))
    described = json.loads(info)
    assert code == 0 and described["kind"] == "personalized"
    assert described["class_word"] == "cube" and described["prompt"] == "a [v] cube"
    assert set(described["parts"]) == {"pixel", "latent"}
    assert described["parts"]["latent"]["vocabulary"][-1] == "[v]"
    assert described["parts"]["pixel"]["iterations"] == 3


def test_the_stages_take_their_part_of_a_personalized_file(cli, views, tmp_path):
    from m3d.formats.checkpoint import checkpoint_from_bytes
    from m3d.priors.load import pixel_companion
    from m3d.stages.config import RefineConfig

    out = tmp_path / "teal.prior"
    cli("personalize", *views, "--token", "[V]", "--class-word", "cube", "-o", str(out), *FEWER)
    field, mesh = tmp_path / "f.m3d", tmp_path / "m.m3d"
    code, _, err = cli(
        "coarse", "a [V] cube", "--prior", str(out), "--iters", "2", "-o", str(field)
    )
    assert code == 0, err
    code, _, err = cli("refine", str(field), "--prior", str(out), "--iters", "1", "-o", str(mesh))
    assert code == 0, err
    # The file's pixel part scores refine's views too, beside its latent part.
    assert pixel_companion(str(out)) == str(out)
    record = checkpoint_from_bytes(mesh.read_bytes(), str(mesh)).manifest.lineage[-1]
    assert record.config["pixel_weight"] == RefineConfig().pixel_weight > 0
    code, _, err = cli(
        "edit",
        str(field),
        "--prompt",
        "a [V] cube",
        "--prior",
        str(out),
        "--iters",
        "1",
        "-o",
        str(tmp_path / "e.m3d"),
    )
    assert code == 0, err
    code, _, err = cli("coarse", "a [V] cube", "--iters", "1", "-o", str(tmp_path / "x.m3d"))
    assert code == 2 and b"'[v]' not in the builtin priors' vocabulary" in err
    code, _, err = cli("prior", "export-onnx", "--prior", str(out), "-o", str(tmp_path / "onnx"))
    assert code == 2 and b"cannot be exported to ONNX" in err
    code, _, err = cli(
        "personalize",
        *views,
        "--token",
        "[W]",
        "--class-word",
        "cube",
        "--prior",
        str(out),
        "-o",
        str(tmp_path / "again.prior"),
    )
    assert code == 2 and b"already personalized" in err


def _tiny_bases():
    from m3d.stages.personalize import Base

    def ref(prior):
        return {
            "id": "tiny",
            "sha256": str(sum(p.sum().item() for p in prior.denoiser.parameters())),
        }

    pixel, latent = tiny_pixel_prior(), tiny_latent_prior()
    return {"pixel": Base(pixel, ref(pixel)), "latent": Base(latent, ref(latent))}


def _images():
    from m3d.priors.subject import SubjectImage

    generator = torch.Generator().manual_seed(1)
    return [
        SubjectImage(
            f"{i}.png",
            str(i),
            torch.rand(3, 20, 24, generator=generator),
            torch.rand(1, 20, 24, generator=generator),
        )
        for i in range(3)
    ]


def test_an_interrupted_run_resumes_to_the_same_weights():
    from m3d.stages import personalize as stage
    from m3d.stages.config import PersonalizeConfig
    from m3d.stages.progress import ProgressEvent
    from m3d.stages.runner import Saving

    cfg = PersonalizeConfig(pixel_iters=4, latent_iters=3, class_images=2, batch=2)

    def request(images, **resumed):
        return stage.Request(images, cfg, _tiny_bases(), "[v]", "cube", 5, **resumed)

    whole = stage.run(request(_images()))
    saved = []

    def stop_in_latent(label):
        def progress(event: ProgressEvent) -> None:
            if label == "latent" and event.step == 2:
                raise KeyboardInterrupt

        return progress

    with pytest.raises(KeyboardInterrupt):
        stage.run(request(_images()), progress_for=stop_in_latent, saving=Saving(saved.append, 10))
    (partial,) = saved
    assert partial.manifest.optimizer is not None
    assert partial.manifest.lineage[-1].config["parts"]["latent"]["iterations"] == 2
    resumed = stage.run(request(_images(), resume=partial, source="p"))
    assert set(resumed.tensors) == set(whole.tensors)
    for name, value in whole.tensors.items():
        assert torch.equal(resumed.tensors[name], value), name
    with pytest.raises(Exception, match="other images"):
        stage.run(request(_images()[:2], resume=partial, source="p"))


def test_a_ctrl_c_keeps_a_resumable_file_and_resume_finishes_it(m3d_process, views, tmp_path):
    import signal
    import subprocess
    import time

    from helpers import M3D

    out = tmp_path / "r.prior"
    args = [
        str(M3D),
        "personalize",
        *views,
        "--token",
        "[V]",
        "--class-word",
        "cube",
        "-o",
        str(out),
        "--pixel-iters",
        "100000",
        "--latent-iters",
        "1",
        "--class-images",
        "0",
        "--save-every",
        "5",
    ]
    process = subprocess.Popen(args, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert b"--resume" in err
    saved = read_checkpoint_file(out, ("prior",))
    assert saved.manifest.optimizer is not None
    assert not list(tmp_path.glob("*.partial*")) and not list(tmp_path.glob(".*tmp*"))
    done = saved.manifest.lineage[-1].config["parts"]["pixel"]["iterations"]
    changed = subprocess.run(
        [*args[:-2], "--batch", "2", "--resume", str(out), "--overwrite"],
        capture_output=True,
        timeout=120,
    )
    assert changed.returncode == 2 and b"leave out --batch" in changed.stderr
    finished = subprocess.run(
        [
            *args[:-6],
            "--pixel-iters",
            str(done + 2),
            "--latent-iters",
            "1",
            "--resume",
            str(out),
            "--overwrite",
        ],
        capture_output=True,
        timeout=120,
    )
    assert finished.returncode == 0, finished.stderr
    record = read_checkpoint_file(out, ("prior",)).manifest.lineage[-1].config["parts"]
    assert record["pixel"]["iterations"] == done + 2 and record["latent"]["iterations"] == 1


def _interrupted(args: list[str], out) -> None:
    """Run `m3d personalize ARGS` as a process until it has saved `out`, then press Ctrl-C."""
    import signal
    import subprocess
    import time

    from helpers import M3D

    process = subprocess.Popen([str(M3D), "personalize", *args], stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err


def test_a_resumed_run_personalizes_the_priors_it_recorded_and_no_other(cli, views, tmp_path):
    out, kept = tmp_path / "pixel.prior", tmp_path / "kept.prior"
    request = [*views, "--token", "[V]", "--class-word", "cube", "--class-images", "0"]
    first = ["--prior", "builtin:pixel", "--pixel-iters", "100000", "--save-every", "5"]
    _interrupted([*request, *first, "-o", str(out)], out)
    shutil.copy(out, kept)
    done = read_checkpoint_file(out, ("prior",)).manifest.lineage[-1].config["parts"]
    assert set(done) == {"pixel"}
    iters = ["--pixel-iters", str(done["pixel"]["iterations"] + 1), "--latent-iters", "1"]
    again = [*views, "--token", "[V]", "--class-word", "cube", *iters, "--overwrite"]
    code, _, err = cli("personalize", *again, "--resume", str(out), "-o", str(out))
    assert code == 0, err
    parts = read_checkpoint_file(out, ("prior",)).manifest.lineage[-1].config["parts"]
    assert set(parts) == {"pixel"}, "no latent part added on resume"
    assert parts["pixel"]["iterations"] == done["pixel"]["iterations"] + 1
    other = ["--resume", str(kept), "-o", str(kept), "--prior", "builtin:latent"]
    code, _, err = cli("personalize", *again, *other)
    assert code == 2 and b"the run personalizes the pixel prior (--prior builtin:pixel)" in err


@pytest.mark.parametrize(
    ("make", "args", "message"),
    [
        (None, [], b"no images given"),
        ("text", [], b"not an image OpenImageIO can read"),
        ("pixel", [], b"1x1 pixels shows no subject"),
        ("good", ["--token", "cube"], b"--token 'cube': 'cube' is already in the vocabulary"),
        ("good", ["--class-word", "dragon"], b"--class-word 'dragon'"),
        ("good", ["--class-word", "red mug"], b"give one word"),
        ("good", ["--token", "a,b"], b"not one lower-case word"),
    ],
)
def test_bad_requests_are_refused_in_one_line_before_training(cli, tmp_path, make, args, message):
    images = []
    if make == "text":
        (tmp_path / "x.png").write_text("not a picture")
        images = [str(tmp_path / "x.png")]
    elif make in ("pixel", "good"):
        size = 1 if make == "pixel" else 16
        write_image(tmp_path / "x.png", np.full((size, size, 3), 0.5, np.float32))
        images = [str(tmp_path / "x.png")]
    request = {"--token": "[V]", "--class-word": "mug"}
    request.update(dict(zip(args[::2], args[1::2], strict=True)))
    flat = [part for pair in request.items() for part in pair]
    code, _, err = cli("personalize", *images, *flat, "-o", str(tmp_path / "o.prior"))
    assert code == 2, err
    assert message in err and err.count(b"\n") == 1
    assert b"personalize pixel" not in err  # nothing was trained
    assert not (tmp_path / "o.prior").exists()


@pytest.fixture(scope="module")
def pipelines(tmp_path_factory):
    return tiny_pipelines(tmp_path_factory.mktemp("pipelines"))


def test_stable_diffusion_gets_lora_adapters_in_a_small_file(cli, views, pipelines, tmp_path):
    folder = tmp_path / "sd"
    shutil.copytree(pipelines / "sd", folder)
    out = tmp_path / "sd.prior"
    code, _, err = cli(
        "personalize",
        *views,
        "--token",
        "[V]",
        "--class-word",
        "cube",
        "--prior",
        f"diffusers:{folder}",
        "-o",
        str(out),
        "--latent-iters",
        "4",
        "--class-images",
        "2",
        "--lora-lr",
        "1e-2",
    )
    assert code == 0, err
    checkpoint = read_checkpoint_file(out, ("prior",))
    names = set(checkpoint.tensors)
    assert "token.embedding" in names and any(n.startswith("lora.") for n in names)
    assert all(n.startswith(("lora.", "token.")) for n in names), "only the adapters are kept"
    weights = sum(f.stat().st_size for f in folder.rglob("*.safetensors"))
    assert out.stat().st_size < weights / 2
    part = checkpoint.manifest.lineage[-1].config["parts"]["latent"]
    assert part["kind"] == "lora" and part["base"]["path"] == str(folder.resolve())
    personal, _ = load_prior(str(out), "latent")
    base, _ = load_prior(f"diffusers:{folder}", "latent")
    assert "[v]" in personal.tokenizer.get_vocab()
    x = torch.randn(1, 4, 8, 8, generator=torch.Generator().manual_seed(0))
    t = torch.tensor([500])
    text = base.encode_prompts(["a cube"], [""]).cond
    with torch.no_grad():
        adapted = personal.predict_noise(x, t, text)
        plain = base.predict_noise(x, t, text)
        again = load_prior(str(out), "latent")[0].predict_noise(x, t, text)
    assert not torch.allclose(adapted, plain), "the adapters are applied"
    assert torch.allclose(adapted, again), "and reload the same"
    embedded = personal.encode_prompts(["a [v] cube"], [""]).cond
    assert not torch.allclose(embedded, base.encode_prompts(["a [v] cube"], [""]).cond)
    index = json.loads((folder / "model_index.json").read_text())
    (folder / "model_index.json").write_text(json.dumps({**index, "note": "changed"}))
    code, info, _ = cli("prior", "info", "--prior", str(out))
    described = json.loads(info)["parts"]["latent"]
    assert code == 0 and described["kind"] == "lora" and described["token"] == "[v]"
    with pytest.raises(InputError, match="not the one it was trained on"):
        load_prior(str(out), "latent")


def test_a_pipeline_that_is_not_stable_diffusion_is_refused(cli, views, pipelines, tmp_path):
    out = str(tmp_path / "o")
    code, _, err = cli(
        "personalize",
        *views,
        "--token",
        "[V]",
        "--class-word",
        "cube",
        "--prior",
        f"diffusers:{pipelines / 'if'}",
        "-o",
        out,
    )
    assert code == 2 and b"not a Stable Diffusion pipeline" in err
    code, _, err = cli(
        "personalize",
        *views,
        "--token",
        "a",
        "--class-word",
        "cube",
        "--prior",
        f"diffusers:{pipelines / 'sd'}",
        "-o",
        out,
    )
    assert code == 2 and b"already in the tokenizer's vocabulary" in err


@pytest.mark.parametrize(
    ("name", "view"),
    [
        ("mug-front.png", "front"),
        ("side_2.jpg", "side"),
        ("IMG_0001.png", None),
        ("front-back.png", None),
        ("overhead view.tif", "overhead"),
    ],
)
def test_a_file_name_may_name_the_view(name, view):
    from m3d.priors.subject import SubjectImage

    assert SubjectImage(name, "", torch.zeros(3, 8, 8), None).view == view


def test_exr_and_grey_pictures_are_read_as_srgb_colour(tmp_path):
    from m3d.formats.images import srgb_to_linear
    from m3d.priors.subject import fitted, read_subject

    colour = np.random.default_rng(0).uniform(0.1, 0.9, (12, 20, 3)).astype(np.float32)
    write_image(tmp_path / "a.exr", srgb_to_linear(colour).astype(np.float32))
    write_image(tmp_path / "g.png", colour[..., :1])
    exr, grey = read_subject([str(tmp_path / "a.exr"), str(tmp_path / "g.png")])
    assert exr.alpha is None and exr.rgb.shape == (3, 12, 20)
    assert np.allclose(exr.rgb.permute(1, 2, 0).numpy(), colour, atol=2e-3)  # half floats
    assert torch.equal(grey.rgb[0], grey.rgb[2])
    square, alpha = fitted(exr, 6)  # the centre 12 x 12, averaged down
    assert square.shape == (3, 6, 6) and alpha is None
    centre = exr.rgb[:, :, 4:16].mean((1, 2))
    assert torch.allclose(square.mean((1, 2)), centre, atol=0.02)


def _cut_out(size: tuple[int, int], box: tuple[int, int, int, int], name: str = "a.png"):
    """A cut-out of `size` (height, width) whose opaque part is `box` (x, y, width, height),
    coloured by position so that crops can be checked pixel for pixel."""
    from m3d.priors.subject import SubjectImage

    height, width = size
    rgb = torch.rand(3, height, width, generator=torch.Generator().manual_seed(0))
    alpha = torch.zeros(1, height, width)
    x, y, w, h = box
    alpha[:, y : y + h, x : x + w] = 1.0
    return SubjectImage(name, "", rgb, alpha)


def test_cut_outs_are_framed_to_the_span_by_one_factor_and_opaque_images_are_not():
    from m3d.priors.subject import SubjectImage, _subject_box, framed

    small = _cut_out((200, 200), (30, 110, 40, 60))  # spans 0.3, off-centre
    large = _cut_out((100, 160), (70, 20, 30, 40))  # spans 0.4 of its 100-pixel side
    opaque = SubjectImage("o.png", "", torch.rand(3, 50, 50), None)
    out = framed([small, large, opaque], 0.6)
    assert out[2] is opaque and framed([small], 0.0)[0] is small
    spans = []
    for before, after in zip((small, large), out[:2], strict=True):
        x, y, w, h = _subject_box(after)
        side = after.rgb.shape[-1]
        assert after.rgb.shape[1:] == after.alpha.shape[1:] == (side, side)
        assert abs((x + w / 2) - side / 2) <= 1 and abs((y + h / 2) - side / 2) <= 1  # centred
        assert (w, h) == _subject_box(before)[2:]  # cropped, not resampled
        bx, by = _subject_box(before)[:2]
        assert torch.equal(
            after.rgb[:, y : y + h, x : x + w], before.rgb[:, by : by + h, bx : bx + w]
        )
        spans.append(max(w, h) / side)
    # the median span (0.35) is taken to 0.6: each view grows by the same factor
    assert spans[0] / spans[1] == pytest.approx(0.3 / 0.4, rel=0.02)
    assert (spans[0] + spans[1]) / 2 == pytest.approx(0.6, rel=0.02)


def test_a_subject_at_the_edge_is_framed_over_transparency():
    from m3d.priors.subject import _subject_box, framed

    edge = _cut_out((100, 100), (0, 0, 80, 90))  # spans 0.9: the square grows past the picture
    (out,) = framed([edge], 0.6)
    side = out.rgb.shape[-1]
    assert side == 150 and _subject_box(out)[2:] == (80, 90)
    assert float(out.alpha.sum()) == float(edge.alpha.sum())  # nothing but transparency added
    assert float(out.alpha[:, :, :30].sum()) == 0.0 and float(out.rgb[:, :, :30].abs().sum()) == 0


def test_a_prior_file_made_before_framing_reads_as_unframed():
    from m3d.stages.config import PersonalizeConfig, config_from_dict, config_to_dict

    record = config_to_dict(PersonalizeConfig())
    del record["subject_span"]
    assert config_from_dict(PersonalizeConfig, record, "old.prior").subject_span == 0.0


def test_no_subject_is_cut_when_one_view_shows_it_much_larger():
    from m3d.priors.subject import _subject_box, framed

    views = [
        _cut_out((100, 100), (40, 40, 20, 20)),
        _cut_out((100, 100), (30, 30, 25, 25)),
        _cut_out((200, 200), (10, 10, 180, 180)),
    ]  # spans 0.2, 0.25 and 0.9
    out = framed(views, 0.6)
    for before, after in zip(views, out, strict=True):
        assert float(after.alpha.sum()) == float(before.alpha.sum())  # every subject whole
        assert max(_subject_box(after)[2:]) <= after.rgb.shape[-1]
    # one factor: the largest subject fills its square, the others grow as much
    assert max(_subject_box(out[2])[2:]) / out[2].rgb.shape[-1] == pytest.approx(1.0, abs=0.01)
    assert _subject_box(out[0])[2] / out[0].rgb.shape[-1] == pytest.approx(0.2 / 0.9, rel=0.05)


def test_an_alpha_that_cuts_nothing_is_opaque_and_one_that_keeps_nothing_is_refused(tmp_path):
    from PIL import Image

    from m3d.priors.subject import read_subject

    rgba = np.full((30, 40, 4), 255, np.uint8)
    Image.fromarray(rgba).save(tmp_path / "opaque.png")
    (opaque,) = read_subject([str(tmp_path / "opaque.png")])
    assert opaque.alpha is None
    rgba[..., 3] = 0
    Image.fromarray(rgba).save(tmp_path / "empty.png")
    with pytest.raises(InputError, match="empty.png: the alpha channel is transparent everywhere"):
        read_subject([str(tmp_path / "empty.png")])
