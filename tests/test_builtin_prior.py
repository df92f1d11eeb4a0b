"""The builtin priors' building blocks: world-vocabulary tokenizer, text encoder, U-Net."""

import pytest
import torch

from m3d.errors import InputError
from m3d.priors.builtin.model import BuiltinConfig, BuiltinPixelPrior
from m3d.priors.builtin.text import MAX_TOKENS, TextEncoder, tokenize, vocabulary
from m3d.priors.builtin.unet import UNet, UNetConfig
from m3d.priors.protocol import Prior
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
        SDSConfig(guidance_scale=20.0),
        torch.Generator().manual_seed(0),
    )
    out.loss.backward()
    assert out.finite and torch.isfinite(theta.grad).all() and theta.grad.abs().sum() > 0
    assert all(p.grad is None for p in prior.denoiser.parameters())
