"""One SDS step of candidate builtin pixel priors, and of the latent prior, on this CPU.

Goal for the pixel prior: at most ~60 ms. The latent prior's step (refine, 128²)
also differentiates the VAE's encoder; its baseline is likewise the denoiser's forward pass.

An SDS step here is what the coarse stage pays per view: encode the prompt pair, run the
denoiser on the guided pair (batch 2), form the gradient. Baseline in the same run: the
denoiser's forward pass alone on the same batch. Random weights: the cost does not depend on them.

    .venv/bin/python bench/priors.py [--repeats 9]
"""

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit, median_seconds  # noqa: E402

from m3d.priors.builtin.model import (  # noqa: E402
    BuiltinConfig,
    BuiltinLatentPrior,
    BuiltinPixelPrior,
    LatentConfig,
)
from m3d.priors.schedule import TimestepRange
from m3d.priors.sds import SDSConfig, sds  # noqa: E402

CANDIDATES = [(32, (32, 64, 128)), (32, (64, 128, 256)), (64, (32, 64, 128)), (64, (48, 96, 192))]


def measure(prior, repeats: int) -> dict:
    for module in prior.modules().values():
        module.eval().requires_grad_(False)
    size = prior.image_size
    shape = prior.latent_shape if prior.space == "latent" else (3, size, size)
    view = torch.rand(1, 3, size, size, requires_grad=True)
    generator = torch.Generator().manual_seed(0)
    text = prior.encode_prompts(["a red cube"], [""]).cond.repeat(2, 1, 1)

    def step():
        sds(
            prior,
            view,
            ["a red cube, front view"],
            SDSConfig(100.0, TimestepRange(), "uniform"),
            generator,
        ).loss.backward()

    def forward():
        with torch.no_grad():
            prior.predict_noise(torch.randn(2, *shape), torch.tensor([500, 500]), text)

    seconds, baseline = median_seconds(step, repeats), median_seconds(forward, repeats)
    parameters = sum(p.numel() for m in prior.modules().values() for p in m.parameters())
    return {
        "parameters": parameters,
        "seconds": round(seconds, 4),
        "denoiser_forward_seconds": round(baseline, 4),
        "ratio": round(seconds / baseline, 2),
        "within_60ms": seconds <= 0.060,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=9)
    repeats = parser.parse_args().repeats
    for size, widths in CANDIDATES:
        result = measure(BuiltinPixelPrior(BuiltinConfig(image_size=size, widths=widths)), repeats)
        emit(bench="sds_step", image_size=size, widths=list(widths), repeats=repeats, **result)
    latent = LatentConfig()
    result = measure(BuiltinLatentPrior(latent), repeats)
    emit(
        bench="sds_step",
        space="latent",
        image_size=latent.image_size,
        widths=list(latent.widths),
        repeats=repeats,
        **result,
    )


if __name__ == "__main__":
    main()
