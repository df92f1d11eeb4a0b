"""A builtin prior: the world-vocabulary text encoder and a small U-Net, behind the Prior protocol.

Pixel priors denoise images mapped to [-1, 1]; the latent prior (with a VAE) is still to come.
Weights are trained by the recipes of issue 5; a freshly built prior has random weights.
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor, nn

from m3d.priors.builtin.text import TextEncoder, tokenize
from m3d.priors.builtin.unet import UNet, UNetConfig
from m3d.priors.protocol import PromptEmbedding
from m3d.priors.schedule import NoiseSchedule


@dataclass(frozen=True)
class BuiltinConfig:
    """Everything needed to rebuild a builtin prior before loading its weights (flat, so that
    it travels in a checkpoint's lineage like any stage config)."""

    image_size: int = 32
    """Image size the prior denoises (pixels)."""
    widths: tuple[int, int, int] = (32, 64, 128)
    """Channels of the U-Net's three levels."""
    text_width: int = 64
    """Width of the text encoder and of the cross-attention keys."""
    text_layers: int = 2
    """Transformer layers of the text encoder."""
    heads: int = 4
    """Attention heads."""
    steps: int = 1000
    """Diffusion timesteps of the (linear) noise schedule."""

    def unet(self) -> UNetConfig:
        return UNetConfig(
            channels=3, widths=self.widths, text_width=self.text_width, heads=self.heads
        )


class BuiltinPixelPrior:
    """A pixel-space prior over the builtin world's captions."""

    space = "pixel"

    def __init__(self, config: BuiltinConfig = BuiltinConfig()) -> None:
        self.config = config
        self.image_size = config.image_size
        self.schedule = NoiseSchedule.linear(config.steps)
        self.text_encoder = TextEncoder(config.text_width, config.text_layers, config.heads)
        self.denoiser = UNet(config.unet())

    def encode_prompts(self, prompts: Sequence[str], negative: Sequence[str]) -> PromptEmbedding:
        ids = tokenize(list(prompts) + list(negative))
        embedded = self.text_encoder(ids)
        return PromptEmbedding(cond=embedded[: len(prompts)], uncond=embedded[len(prompts) :])

    def encode_images(self, images: Float[Tensor, "B 3 H W"]) -> Float[Tensor, "B 3 H W"]:
        return images * 2 - 1

    def predict_noise(
        self, noisy: Float[Tensor, "B C h w"], t: Int[Tensor, " B"], embedding: Tensor
    ) -> Float[Tensor, "B C h w"]:
        return self.denoiser(noisy, t, embedding)

    def modules(self) -> Mapping[str, nn.Module]:
        return {"denoiser": self.denoiser, "text_encoder": self.text_encoder}

    def to(self, device: torch.device | str) -> "BuiltinPixelPrior":
        for module in self.modules().values():
            module.to(device)
        return self


def load_builtin_prior(checkpoint, source: str) -> "BuiltinPixelPrior":
    """The prior stored in a `prior` checkpoint written by the training recipe."""
    from m3d.errors import CheckpointError
    from m3d.stages.config import config_from_dict

    record = checkpoint.manifest.lineage[-1] if checkpoint.manifest.lineage else None
    if record is None or "prior" not in record.config:
        raise CheckpointError(
            f"{source}: a prior checkpoint without a builtin prior config in its lineage"
        )
    prior = BuiltinPixelPrior(config_from_dict(BuiltinConfig, record.config["prior"], source))
    for name, module in prior.modules().items():
        state = {
            k[len(name) + 1 :]: v for k, v in checkpoint.tensors.items() if k.startswith(f"{name}.")
        }
        missing, unexpected = module.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise CheckpointError(
                f"{source}: {name} weights do not match its config ({(missing or unexpected)[0]})"
            )
        module.eval()
    return prior
