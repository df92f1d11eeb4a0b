"""A grid of world renders for docs/world.md: one row per scene, the four preview views.

python -m m3d.world.gallery docs/world-renders.png
"""

import sys

import torch

from m3d.formats.images import write_image
from m3d.render.cameras import orbit_cameras
from m3d.world.captions import parse
from m3d.world.render import render

SCENES = (
    "a red cube with white stripes",
    "a blue sphere with yellow dots",
    "a green torus with black checks",
    "a purple cone",
    "an orange cylinder with blue stripes",
    "a mushroom",
    "a snowman",
    "a table",
    "a mug with a red handle",
    "a house",
    "a tree",
)


def gallery(path: str, size: int = 96) -> None:
    cameras = orbit_cameras(4, elevation=20.0, distance=2.0, focal=1.0)
    generator = torch.Generator().manual_seed(0)
    rows = [
        torch.cat(list(render(parse(s), cameras, size, generator, "diffuse").images), 1)
        for s in SCENES
    ]
    write_image(path, torch.cat(rows, 0).numpy())


if __name__ == "__main__":
    gallery(sys.argv[1] if len(sys.argv) > 1 else "docs/world-renders.png")
