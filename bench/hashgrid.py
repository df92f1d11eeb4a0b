"""Hash-encoding forward+backward throughput: m3d's kernel and fallback against the naive gather.

Baseline: the naive PyTorch implementation (`reference_encode`: per-level gathers
under autograd) at the same settings, same points, same run. Points: uniform in the cube (the
worst case for caches) and samples along the rays of coarse-stage cameras (what rendering
queries). Each timing: encode, backward of a random upstream gradient, gradient freed.

    .venv/bin/python bench/hashgrid.py [--points 131072] [--repeats 5] [--device cpu|cuda]

On CUDA there is no C kernel: `encode` runs the vectorized PyTorch implementation (the
`torch_fallback_s` column), timed with the device synchronized around each step.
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
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("hashgrid.py: --device cuda: no CUDA device is available to torch here")
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else lambda: None
    generator = torch.Generator().manual_seed(0)
    clouds = {
        "uniform": torch.rand(args.points, 3, generator=generator).to(device),
        "rays": ray_points(args.points, generator).to(device),
    }
    kernel = device.type == "cpu" and library() is not None
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    for setting, config in SETTINGS.items():
        encoding = HashEncoding(config).to(device)
        for cloud, points in clouds.items():
            upstream = torch.randn(len(points), config.output_dim, generator=generator)
            upstream = upstream.to(device)

            def timed(fn, encoding=encoding, points=points, upstream=upstream):
                def step():
                    encoding.table.grad = None
                    (fn(points, encoding.table, encoding.scales) * upstream).sum().backward()
                    sync()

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
                device=name,
            )


if __name__ == "__main__":
    main()
