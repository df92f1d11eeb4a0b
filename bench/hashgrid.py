"""Hash-encoding forward+backward throughput: m3d's kernel and fallback against the naive gather.

Baseline (issue 6): the naive PyTorch implementation (`reference_encode`: per-level gathers
under autograd) at the same settings, same points, same run. Points: uniform in the cube (the
worst case for caches) and samples along the rays of coarse-stage cameras (what rendering
queries). Each timing: encode, backward of a random upstream gradient, gradient freed.

    .venv/bin/python bench/hashgrid.py [--points 131072] [--repeats 5]
"""

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit, median_seconds  # noqa: E402

from m3d.fields.hashgrid import (  # noqa: E402
    HashEncoding,
    HashGridConfig,
    _TorchEncode,
    encode,
    reference_encode,
)
from m3d.fields.kernel import library  # noqa: E402
from m3d.render.cameras import COARSE_CAMERAS, sample_cameras  # noqa: E402
from m3d.render.volume import sphere_interval  # noqa: E402

SETTINGS = {
    "paper": HashGridConfig(16, 19, 4, 16, 4096),
    "cpu": HashGridConfig(8, 14, 2, 16, 256),
}


def ray_points(count: int, generator: torch.Generator) -> torch.Tensor:
    """Samples along camera rays through the bounding sphere (radius 2), in [0, 1]^3."""
    cameras = sample_cameras(8, COARSE_CAMERAS, generator)
    rays = cameras.rays(64, 64)
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    near, far = sphere_interval(origins, directions, 2.0)
    per_ray = -(-count // len(origins))
    t = near[:, None] + (far - near).clamp_min(0)[:, None] * torch.linspace(0, 1, per_ray)
    points = origins[:, None] + t[..., None] * directions[:, None]
    return ((points.reshape(-1, 3)[:count] / 2.0) + 1) / 2


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--points", type=int, default=2**17)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    generator = torch.Generator().manual_seed(0)
    clouds = {
        "uniform": torch.rand(args.points, 3, generator=generator),
        "rays": ray_points(args.points, generator),
    }
    kernel = library() is not None
    for setting, config in SETTINGS.items():
        encoding = HashEncoding(config)
        for cloud, points in clouds.items():
            upstream = torch.randn(len(points), config.output_dim, generator=generator)

            def timed(fn, encoding=encoding, points=points, upstream=upstream):
                def step():
                    encoding.table.grad = None
                    (fn(points, encoding.table, encoding.scales) * upstream).sum().backward()

                return median_seconds(step, repeats=args.repeats)

            naive = timed(reference_encode)
            fallback = timed(_TorchEncode.apply)
            fused = timed(encode) if kernel else None
            emit(
                bench="hashgrid_forward_backward",
                setting=setting,
                points=cloud,
                n=len(points),
                naive_s=naive,
                torch_fallback_s=fallback,
                kernel_s=fused,
                fallback_speedup=naive / fallback,
                kernel_speedup=naive / fused if fused else None,
                threads=torch.get_num_threads(),
            )


if __name__ == "__main__":
    main()
