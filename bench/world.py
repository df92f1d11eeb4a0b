"""World render throughput: training images per second at 32², 64², 128² on this CPU.

Each batch draws random scenes from the caption grammar, paper cameras (coarse distribution) and
random shading and backgrounds, as prior training does. Baseline in the same run: rasterizing the
same batch alone (`rasterize`), the floor of any rasterized render.

    .venv/bin/python bench/world.py [--batch 16] [--repeats 5]
"""

import argparse
import random
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit, median_seconds  # noqa: E402

from m3d.render.cameras import COARSE_CAMERAS, sample_cameras  # noqa: E402
from m3d.render.raster import rasterize  # noqa: E402
from m3d.world.captions import all_descriptions  # noqa: E402
from m3d.world.objects import object_mesh  # noqa: E402
from m3d.world.render import SUPERSAMPLE, render  # noqa: E402


def measure(size: int, batch: int, repeats: int, scenes, generator) -> dict:
    cams = sample_cameras(batch, COARSE_CAMERAS, generator)
    turn = iter(range(10**9))
    mesh = object_mesh(scenes[0].object)
    v = torch.from_numpy(mesh.vertices)
    homogeneous = torch.cat([v, torch.ones(len(v), 1)], -1)

    def images():
        render(scenes[next(turn) % len(scenes)], cams, size, generator)

    def raster_only():
        clip = torch.einsum("bij,vj->bvi", cams.mvp(size, size), homogeneous)
        rasterize(clip, torch.from_numpy(mesh.faces), (size * SUPERSAMPLE,) * 2)

    seconds, floor = median_seconds(images, repeats), median_seconds(raster_only, repeats)
    return {
        "images_per_second": round(batch / seconds, 1),
        "seconds_per_batch": round(seconds, 4),
        "rasterize_seconds": round(floor, 4),
        "ratio_to_rasterize": round(seconds / floor, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    scenes = random.Random(0).sample(all_descriptions(), 8)
    generator = torch.Generator().manual_seed(0)
    for size in (32, 64, 128):
        result = measure(size, args.batch, args.repeats, scenes, generator)
        emit(
            bench="world_render", resolution=size, batch=args.batch, repeats=args.repeats, **result
        )


if __name__ == "__main__":
    main()
