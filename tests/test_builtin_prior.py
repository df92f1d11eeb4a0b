"""The builtin priors' building blocks: world-vocabulary tokenizer, text encoder, U-Net."""

import pytest
import torch

from m3d.errors import InputError
from m3d.priors.builtin.model import BuiltinConfig, BuiltinPixelPrior
from m3d.priors.builtin.text import MAX_TOKENS, TextEncoder, tokenize, vocabulary
from m3d.priors.builtin.unet import UNet, UNetConfig
from m3d.priors.protocol import Prior
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds
from m3d.world.captions import VIEWS, all_descriptions, caption, with_view


def test_every_world_prompt_tokenizes():
    prompts = [with_view(caption(d), v) for d in all_descriptions() for v in VIEWS]
    ids = tokenize(prompts)
    assert ids.shape == (len(prompts), MAX_TOKENS) and ids.max() < len(vocabulary())
    assert (tokenize([""]) == 0).all(), "the empty prompt is all padding"
    assert not torch.equal(tokenize(["a red cube"]), tokenize(["a blue cube"]))


def test_unknown_words_are_an_input_error_naming_the_vocabulary():
    with pytest.raises(InputError) as caught:
        tokenize(["a red dragon, front view"])
    message = str(caught.value)
    assert "'dragon' not in the builtin priors' vocabulary" in message and "torus" in message
    assert "--prior diffusers:PATH" in message and caught.value.exit_code == 2


def test_text_encoder_and_unet_shapes():
    encoder = TextEncoder(width=32, layers=1, heads=2)
    text = encoder(tokenize(["a red cube, front view", ""]))
    assert text.shape == (2, MAX_TOKENS, 32) and torch.isfinite(text).all()
    net = UNet(UNetConfig(channels=4, widths=(16, 32, 64), text_width=32, heads=2))
    out = net(torch.randn(2, 4, 16, 16), torch.tensor([3, 900]), text)
    assert out.shape == (2, 4, 16, 16)
    assert torch.equal(out, torch.zeros_like(out)), "the output layer starts at zero"


def test_builtin_pixel_prior_follows_the_protocol_and_drives_sds():
    config = BuiltinConfig(
        image_size=16, widths=(16, 32, 64), text_width=32, text_layers=1, heads=2
    )
    prior = BuiltinPixelPrior(config)
    assert isinstance(prior, Prior) and set(prior.modules()) == {"denoiser", "text_encoder"}
    theta = torch.zeros(2, 3, 32, 32, requires_grad=True)
    out = sds(
        prior,
        torch.sigmoid(theta),
        ["a red cube, front view", "a red cube, back view"],
        SDSConfig(20.0, TimestepRange(), "uniform"),
        torch.Generator().manual_seed(0),
    )
    out.loss.backward()
    assert out.finite and torch.isfinite(theta.grad).all() and theta.grad.abs().sum() > 0
    assert all(p.grad is None for p in prior.denoiser.parameters())


def _prior_file(path, latent: bool, changes: dict):
    """A tiny builtin prior written as a prior file whose recorded config has `changes`."""
    from builders import prior_file, tiny_latent_prior, tiny_pixel_prior

    return prior_file(path, tiny_latent_prior() if latent else tiny_pixel_prior(), changes)


@pytest.mark.parametrize(
    ("latent", "changes", "message"),
    [
        (False, {}, None),
        (True, {}, None),
        (False, {"heads": 3}, "heads 3 does not divide text_width 32"),
        (False, {"text_width": 33}, "heads 2 does not divide text_width 33"),
        (False, {"widths": [16, 30, 64]}, "widths[1] 30 is not a multiple of 8"),
        (False, {"heads": 16, "widths": [16, 40, 64]}, "heads 16 does not divide widths[1] 40"),
        (False, {"image_size": 18}, "image_size 18 is not a multiple of 4"),
        (True, {"image_size": 40}, "image_size 40 is not a multiple of 16"),
        (True, {"vae_width": 12}, "vae_width 12 is not a multiple of 8"),
        (True, {"latent_mean": [0.0, 1.0]}, "latent_mean has 2 values for latent_channels 4"),
    ],
)
def test_prior_configs_whose_sizes_do_not_fit_are_refused(m3d, tmp_path, latent, changes, message):
    path = _prior_file(tmp_path / "x.prior", latent, changes)
    out = m3d("prior", "info", "--prior", str(path))
    lines = out.stderr.decode().splitlines()
    if message is None:
        assert out.returncode == 0, lines
        return
    assert out.returncode == 2 and len(lines) == 1, lines
    assert f"{path}: " in lines[0] and message in lines[0] and "internal error" not in lines[0]
