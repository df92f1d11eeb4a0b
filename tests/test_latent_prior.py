"""The builtin latent prior: its VAE, the latent denoiser behind the protocol, their recipes."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import assert_resume_is_exact

from m3d.errors import CheckpointError
from m3d.priors.builtin.model import BuiltinLatentPrior, LatentConfig
from m3d.priors.builtin.vae import VAE, VAEConfig
from m3d.priors.protocol import Prior
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds
from training.recipes import (
    LatentRecipe,
    LatentTrainConfig,
    VAERecipe,
    VAETrainConfig,
    latent_prior_from_vae,
)
from training.run import start, train

TINY_VAE = VAEConfig(width=16, blocks=1, latent_channels=4)
TINY = LatentConfig(
    image_size=32,
    widths=(16, 32, 64),
    text_width=32,
    text_layers=1,
    heads=2,
    vae_width=TINY_VAE.width,
    vae_blocks=TINY_VAE.blocks,
    latent_channels=TINY_VAE.latent_channels,
    latent_mean=(0.1, -0.2, 0.0, 0.3),
    latent_std=(2.0, 0.5, 1.0, 1.5),
)


def test_vae_downsamples_by_four_and_decodes_back_to_image_size():
    vae = VAE(TINY_VAE)
    mean, log_variance = vae.encode(torch.rand(2, 3, 32, 32) * 2 - 1)
    assert mean.shape == log_variance.shape == (2, 4, 8, 8)
    assert vae.decode(mean).shape == (2, 3, 32, 32)


def test_latent_prior_follows_the_protocol_and_sds_reaches_the_image_through_the_encoder():
    prior = BuiltinLatentPrior(TINY)
    assert isinstance(prior, Prior) and prior.space == "latent"
    assert set(prior.modules()) == {"denoiser", "text_encoder", "vae"}
    assert prior.latent_shape == (4, 8, 8)
    for module in prior.modules().values():
        module.requires_grad_(False)
    theta = torch.zeros(2, 3, 32, 32, requires_grad=True)
    out = sds(
        prior,
        torch.sigmoid(theta),
        ["a red cube with white stripes, front view", "a red cube, side view"],
        SDSConfig(10.0, TimestepRange(), "sigma2"),
        torch.Generator().manual_seed(0),
    )
    out.loss.backward()
    assert out.finite and torch.isfinite(theta.grad).all() and theta.grad.abs().sum() > 0
    assert all(p.grad is None for m in prior.modules().values() for p in m.parameters())


def test_latent_samples_are_decoded_images_deterministic_for_a_seed():
    from m3d.priors.sample import sample

    prior = BuiltinLatentPrior(TINY)
    draw = [
        sample(prior, ["a blue torus, side view"] * 2, torch.Generator().manual_seed(3), steps=3)
        for _ in range(2)
    ]
    assert draw[0].shape == (2, 3, 32, 32) and torch.equal(draw[0], draw[1])
    assert draw[0].min() >= 0 and draw[0].max() <= 1


def _vae_recipe():
    torch.manual_seed(0)
    cfg = VAETrainConfig(steps=4, batch=4, crop=16, scenes=2, views=2, size=32)
    return start(VAERecipe(VAE(TINY_VAE), cfg))


def test_vae_training_resumes_exactly_and_records_the_latent_scale():
    assert_resume_is_exact(_vae_recipe)
    recipe = _vae_recipe().recipe
    scale = recipe.config()["vae"].latent_scale
    images = recipe.pool.batch(torch.arange(len(recipe.pool.prompts)))
    means = recipe.vae.encode(images * 2 - 1)[0]
    assert abs((means * scale).std().item() - 1) < 1e-4, "scaled latents have unit variance"


def _latent_recipe():
    vae = _vae_recipe().recipe.vae
    torch.manual_seed(1)
    prior = latent_prior_from_vae(vae)
    small = BuiltinLatentPrior(dataclasses.replace(prior.config, **_small_fields()))
    small.vae.load_state_dict(vae.state_dict())
    small.vae.requires_grad_(False)
    cfg = LatentTrainConfig(steps=4, batch=4, scenes=2, views=2)
    return start(LatentRecipe(small, cfg))


def _small_fields():
    return {
        f: getattr(TINY, f) for f in ("image_size", "widths", "text_width", "text_layers", "heads")
    }


def test_latent_training_resumes_exactly_and_keeps_the_vae_frozen():
    assert_resume_is_exact(_latent_recipe)
    run = _latent_recipe()
    recipe = run.recipe
    before = {k: v.clone() for k, v in recipe.prior.vae.state_dict().items()}
    train(run, stop=2)
    assert all(torch.equal(v, recipe.prior.vae.state_dict()[k]) for k, v in before.items())
    assert recipe.latents.shape == (4, 4, 8, 8)


def test_a_cached_pool_is_read_back_as_rendered_and_a_damaged_one_is_rendered_again(
    tmp_path, caplog
):
    from training.pools import rendered_pool

    calls = []
    first = rendered_pool(2, 2, 16, 0, ("diffuse",), lambda d, n: calls.append(d), cache=tmp_path)
    (file,) = tmp_path.glob("pool-*.safetensors")
    assert calls == [1, 2]  # rendered scene by scene
    calls.clear()
    again = rendered_pool(2, 2, 16, 0, ("diffuse",), lambda d, n: calls.append(d), cache=tmp_path)
    assert calls == [2]  # read at once
    assert torch.equal(again.images, first.images) and again.prompts == first.prompts
    assert again.images.dtype == torch.uint8
    other = rendered_pool(2, 2, 16, 1, ("diffuse",), cache=tmp_path)  # another seed, another file
    assert len(list(tmp_path.glob("pool-*.safetensors"))) == 2
    assert not torch.equal(other.images, first.images)
    file.write_bytes(file.read_bytes()[:100])
    with caplog.at_level("WARNING"):
        repaired = rendered_pool(2, 2, 16, 0, ("diffuse",), cache=tmp_path)
    assert "damaged pool cache" in caplog.text
    assert torch.equal(repaired.images, first.images)
    assert torch.equal(
        rendered_pool(2, 2, 16, 0, ("diffuse",), cache=tmp_path).images, first.images
    )
    assert not list(tmp_path.glob("*.partial"))


def test_a_pool_is_keyed_on_every_module_its_renders_load_and_on_no_other():
    """The modules a fresh interpreter loads to render a pool scene are all in the pool key's
    sources (their imports are read, not run, so a lazy import counts too); the optimizing
    stages, the commands and the priors are not, so editing them keeps a rendered pool."""
    from training.pools import render_sources

    script = (
        "import sys; from training.pools import rendered_pool; "
        "rendered_pool(1, 2, 16, 0, ('diffuse', 'soft'), references=True); "
        "print('\\n'.join(m.__file__ for n, m in sys.modules.items() "
        "if n.startswith('m3d.') and getattr(m, '__file__', None)))"
    )
    root = Path(__file__).parents[1]
    loaded = subprocess.run(
        [sys.executable, "-c", script], cwd=root, capture_output=True, text=True, check=True
    ).stdout.split()
    modules = {str(Path(f).resolve().relative_to(root)) for f in loaded}
    modules = {m for m in modules if not m.endswith("__init__.py")}
    sources = set(render_sources())
    assert {"m3d/world/render.py", "m3d/world/captions.py", "m3d/render/raster.py"} <= sources
    assert modules <= sources, modules - sources
    assert not {s for s in sources if s.startswith(("m3d/stages/", "m3d/cli/", "m3d/priors/"))}


def test_the_latent_recipe_sees_the_refine_close_ups_and_older_files_resume_as_they_were(
    caplog,
):
    from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
    from m3d.render.camera_distribution import CLOSEUP_CAMERAS, COARSE_CAMERAS
    from training.pools import rendered_pool
    from training.recipes import FOCAL_BEFORE_CLOSEUPS
    from training.run import from_checkpoint

    low, high = LatentTrainConfig().focal_range
    assert low <= COARSE_CAMERAS.focal_range[0] and high >= CLOSEUP_CAMERAS.focal_range[1]
    near = dataclasses.replace(COARSE_CAMERAS, focal_range=(1.7, 1.8))
    far = dataclasses.replace(COARSE_CAMERAS, focal_range=(0.7, 0.8))
    pools = [rendered_pool(2, 2, 16, 0, ("diffuse",), cameras=c) for c in (near, near, far)]
    assert torch.equal(pools[0].images, pools[1].images)
    assert not torch.equal(pools[0].images, pools[2].images)

    run = _latent_recipe()
    saved = run.checkpoint()
    record = saved.manifest.lineage[-1]
    old_train = {k: v for k, v in record.config["train"].items() if k != "focal_range"}
    old_record = dataclasses.replace(record, config={**record.config, "train": old_train})
    manifest = dataclasses.replace(saved.manifest, lineage=(old_record,))
    old = checkpoint_from_bytes(
        checkpoint_to_bytes(dataclasses.replace(saved, manifest=manifest)), "old.prior"
    )
    with caplog.at_level("INFO"):
        assert from_checkpoint(old, "old.prior").recipe.cfg.focal_range == FOCAL_BEFORE_CLOSEUPS
    assert "old.prior: a latent training file from before the close-ups" in caplog.text
    tuned = from_checkpoint(old, "old.prior", focal_range=(1.2, 1.8)).recipe
    assert tuned.cfg.focal_range == (1.2, 1.8)
    assert not torch.equal(tuned.latents, run.recipe.latents)  # its pool was rendered anew


def test_an_old_latent_config_is_converted_explicitly_and_a_current_one_is_not_touched():
    from m3d.stages.config import config_from_dict, config_to_dict
    from training.recipes import FOCAL_BEFORE_CLOSEUPS, LatentTrainConfig
    from training.run import from_before_closeups

    current = config_to_dict(LatentTrainConfig())
    old = {k: v for k, v in current.items() if k != "focal_range"}
    converted = from_before_closeups(old, "old.prior")
    assert "focal_range" not in old, "the recorded config itself is left as it was"
    cfg = config_from_dict(LatentTrainConfig, converted, "old.prior")
    assert cfg == dataclasses.replace(LatentTrainConfig(), focal_range=FOCAL_BEFORE_CLOSEUPS)
    with pytest.raises(CheckpointError, match="no key 'focal_range'"):  # never filled silently
        config_from_dict(LatentTrainConfig, old, "old.prior")


def test_a_damaged_autoencoder_file_is_refused_before_anything_is_built():
    from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
    from m3d.stages.config import config_to_dict
    from training.run import from_checkpoint

    saved = _vae_recipe().checkpoint()
    record = saved.manifest.lineage[-1]

    def damaged(**config):
        lineage = (dataclasses.replace(record, config={**record.config, **config}),)
        manifest = dataclasses.replace(saved.manifest, lineage=lineage)
        data = checkpoint_to_bytes(dataclasses.replace(saved, manifest=manifest))
        return checkpoint_from_bytes(data, "x.vae")

    with pytest.raises(CheckpointError, match="x.vae: damaged: its train-vae record has no 'vae'"):
        from_checkpoint(damaged(vae="none"), "x.vae")
    odd = config_to_dict(dataclasses.replace(TINY_VAE, width=12))
    with pytest.raises(CheckpointError, match="x.vae: vae_width 12 is not a multiple of 8"):
        from_checkpoint(damaged(vae=odd), "x.vae")


def test_a_latent_fine_tune_starts_from_the_file_with_its_autoencoder_frozen(tmp_path):
    from helpers import invoke

    from m3d.formats.checkpoint import checkpoint_to_bytes
    from training.begin import initial_prior
    from training.cli import main

    run = _latent_recipe()
    train(run, stop=2)
    path = tmp_path / "latent.prior"
    path.write_bytes(checkpoint_to_bytes(run.checkpoint()))
    prior, lineage = initial_prior(str(path), "latent")
    assert lineage == run.checkpoint().manifest.lineage
    assert not any(p.requires_grad for p in prior.vae.parameters()) and not prior.vae.training
    assert all(p.requires_grad for p in prior.denoiser.parameters())
    for key, p in prior.denoiser.named_parameters():  # the file's moving average
        assert torch.allclose(p, run.ema[f"denoiser.{key}"]), key
    tuned = start(LatentRecipe(prior, LatentTrainConfig(steps=1, batch=4, scenes=2, views=2)))
    vae = {k: v.clone() for k, v in prior.vae.state_dict().items()}
    train(tuned)
    assert all(torch.equal(v, prior.vae.state_dict()[k]) for k, v in vae.items())

    wrong = invoke(["pixel", "--init", str(path), "-o", str(tmp_path / "p.prior")], group=main)
    assert wrong.returncode == 2
    assert "a latent prior; give a pixel prior file" in wrong.stderr.decode()
    vae_init = invoke(["vae", "--init", str(path), "-o", str(tmp_path / "v.prior")], group=main)
    assert (
        vae_init.returncode == 2 and "--init: only the pixel and latent" in vae_init.stderr.decode()
    )
    both = invoke(
        ["latent", "--init", str(path), "--vae", str(path), "-o", str(tmp_path / "l")], group=main
    )
    assert both.returncode == 2 and "a fine-tune keeps the autoencoder" in both.stderr.decode()
