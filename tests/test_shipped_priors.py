"""The builtin priors shipped inside the package, and what `--prior` may name."""

import json

import pytest
import torch
import torch.nn.functional as F

from m3d.errors import InputError
from m3d.formats.container import parse_container
from m3d.priors.load import load_prior, parse_prior, shipped_weights


def test_prior_values_name_builtin_priors_files_and_backends():
    assert parse_prior(None, "pixel").describe() == "builtin:pixel"
    assert parse_prior("builtin", "latent").describe() == "builtin:latent"
    assert parse_prior("builtin:latent", "pixel").target == "latent"
    assert parse_prior("my.prior", "pixel").backend == "file"
    assert parse_prior("diffusers:/models/sd", "latent").backend == "diffusers"
    with pytest.raises(InputError, match="use builtin:pixel or builtin:latent"):
        parse_prior("builtin:huge", "pixel")


def test_shipped_weights_are_small_float16_priors_without_optimizer_state():
    sizes = 0
    for space in ("pixel", "latent"):
        path = shipped_weights(space)
        sizes += path.stat().st_size
        tensors = parse_container(path.read_bytes(), str(path)).tensors
        assert all(entry.dtype == "F16" for entry in tensors.values())
        assert not any(name.startswith("optim.") for name in tensors)
    assert sizes <= 30 * 2**20, "all builtin priors together at most 30 MB"


def test_shipped_priors_load_with_their_spaces_and_resolutions():
    pixel, _ = load_prior(None, "pixel")
    latent, checkpoint = load_prior(None, "latent")
    assert (pixel.space, pixel.image_size) == ("pixel", 32)
    assert (latent.space, latent.image_size, latent.latent_shape) == ("latent", 128, (8, 32, 32))
    stages = [r.stage for r in checkpoint.manifest.lineage]  # trained, then fine-tuned
    assert stages[:2] == ["train-vae", "train-latent"] and set(stages[2:]) <= {"train-latent"}


def _psnr(a, b):
    return float(10 * torch.log10(1 / F.mse_loss(a, b)))


def test_shipped_vae_reconstructs_held_out_world_renders():
    """Bound: the VAE must keep detail that its latent grid alone cannot hold: it beats shrinking
    the image to the latent's 32² and back (what 3 of its 8 channels could store without any
    learning) by at least 0.5 dB, and reaches 22 dB (measured: docs/builtin-priors.md)."""
    from m3d.render.cameras import COARSE_CAMERAS, sample_cameras
    from m3d.world.captions import all_descriptions
    from m3d.world.render import render
    from training.pools import split

    latent, _ = load_prior(None, "latent")
    generator = torch.Generator().manual_seed(0)
    held = [d for d in all_descriptions() if split(d) == "heldout"][::40][:8]
    images = torch.cat(
        [
            render(d, sample_cameras(2, COARSE_CAMERAS, generator), 128, generator).images
            for d in held
        ]
    ).permute(0, 3, 1, 2)
    with torch.no_grad():
        decoded = latent.decode_latents(latent.encode_images(images))
    shrunk = F.interpolate(
        F.interpolate(images, size=32, mode="area"), size=128, mode="bilinear", align_corners=False
    )
    vae, baseline = _psnr(decoded, images), _psnr(shrunk, images)
    assert vae >= 22.0 and vae >= baseline + 0.5, (vae, baseline)


def test_prior_commands_default_to_the_builtin_pixel_prior(m3d, tmp_path):
    info = m3d("prior", "info")
    assert info.returncode == 0, info.stderr
    report = json.loads(info.stdout)
    assert (report["prior"], report["space"], report["resolution"]) == (
        "builtin:pixel",
        "pixel",
        32,
    )
    latent = json.loads(m3d("prior", "info", "--prior", "builtin:latent").stdout)
    assert (latent["space"], latent["resolution"]) == ("latent", 128)
    args = ["prior", "sample", "a red cube, front view", "-n", "2", "--steps", "3"]
    assert m3d(*args, "-o", str(tmp_path / "a.png")).returncode == 0
    assert m3d(*args, "-o", str(tmp_path / "b.png")).returncode == 0
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


def test_missing_priors_are_refused_with_exit_code_2(m3d):
    for value in ("diffusers:/nowhere", "onnx:/nowhere"):
        result = m3d("prior", "info", "--prior", value)
        assert result.returncode == 2
        assert f"--prior {value}: no such folder" in result.stderr.decode()
    missing = m3d("prior", "info", "--prior", "nowhere.prior")
    assert missing.returncode == 2 and "nowhere.prior" in missing.stderr.decode()


def test_prior_sample_draws_with_each_priors_own_guidance(m3d, tmp_path):
    for space, own, other in (("pixel", 3, 5), ("latent", 5, 3)):
        args = ["prior", "sample", "a red cube with white stripes", "--prior", f"builtin:{space}"]
        args += ["-n", "1", "--steps", "3", "--overwrite", "-o"]
        drawn = {}
        for name, extra in (("default", []), ("own", ["--guidance-scale", str(own)])):
            path = tmp_path / f"{space}-{name}.png"
            assert m3d(*args, str(path), *extra).returncode == 0
            drawn[name] = path.read_bytes()
        path = tmp_path / f"{space}-other.png"
        assert m3d(*args, str(path), "--guidance-scale", str(other)).returncode == 0
        assert drawn["default"] == drawn["own"] != path.read_bytes(), space
