"""Sample grids of the shipped builtin priors for the model card (docs/builtin-priors.md).

One row per prompt (listed in the card, in this order), `--samples` samples per row, DDIM 50
steps, each prior's own sampling guidance (pixel 3, latent 5), seed 0.

    .venv/bin/python bench/prior_card.py docs/
"""

import sys
from pathlib import Path

import torch

from m3d.formats.atomic import atomic_write
from m3d.formats.images import encode_image
from m3d.priors.load import load_prior
from m3d.priors.sample import sample

PROMPTS = {
    "pixel": [
        "a red cube, front view",
        "a blue sphere, side view",
        "a green cylinder, side view",
        "a yellow cone, front view",
        "a purple torus, overhead view",
        "a mushroom with a blue cap, side view",
        "a mug with a blue body, side view",
        "a snowman, front view",
    ],
    "latent": [
        "a red cube with white stripes, front view",
        "a blue sphere with yellow dots, side view",
        "a green torus with white checks, front view",
        "a white cylinder with black stripes, side view",
        "a yellow cone, front view",
        "a mushroom with a blue cap, side view",
    ],
}


def main(folder: str, samples: int = 6) -> None:
    for space, prompts in PROMPTS.items():
        prior, _ = load_prior(f"builtin:{space}", space)
        generator = torch.Generator().manual_seed(0)
        rows = []
        for prompt in prompts:
            images = sample(prior, [prompt] * samples, generator, steps=50)
            rows.append(torch.cat(list(images.permute(0, 2, 3, 1)), 1))
        png = encode_image(torch.cat(rows, 0).numpy())
        atomic_write(Path(folder) / f"builtin-priors-{space}.png", png, overwrite=True)
        print(f"wrote {folder}/builtin-priors-{space}.png", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs")
