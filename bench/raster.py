"""Rasterizer speed and memory on this CPU, against Embree ray casting of the same images.

For each (resolution, faces, batch): visibility (`rasterize`: triangle ids, barycentrics and
depth), forward (rasterize + interpolate colours) and forward+backward
(rasterize, interpolate colours, antialias, backward to positions and colours), median of
`--repeats`, and the peak resident memory of a fresh process doing forward+backward. Baseline in
the same run: the visibility of the same pixels by Embree (trimesh.ray with embreex), building
its BVH every call, as a changing mesh requires.

    .venv/bin/python bench/raster.py [--repeats 5] [--quick]
"""

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit, median_seconds  # noqa: E402

from m3d.render.cameras import orbit_cameras  # noqa: E402
from m3d.render.raster import antialias, edge_topology, interpolate, rasterize  # noqa: E402

CASES = [(128, 20_000), (256, 50_000), (512, 100_000)]


def torus(faces: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A torus (major radius 0.6, minor 0.25) with exactly `faces` triangles."""
    rings = {20_000: (100, 100), 50_000: (250, 100), 100_000: (250, 200)}[faces]
    n, m = rings
    u, v = torch.meshgrid(
        torch.arange(n) * (2 * torch.pi / n), torch.arange(m) * (2 * torch.pi / m), indexing="ij"
    )
    xyz = torch.stack(
        [
            (0.6 + 0.25 * torch.cos(v)) * torch.cos(u),
            (0.6 + 0.25 * torch.cos(v)) * torch.sin(u),
            0.25 * torch.sin(v),
        ],
        -1,
    ).reshape(-1, 3)
    i, j = torch.meshgrid(torch.arange(n), torch.arange(m), indexing="ij")
    a, b = i * m + j, ((i + 1) % n) * m + j
    c, d = ((i + 1) % n) * m + (j + 1) % m, i * m + (j + 1) % m
    tris = torch.cat(
        [torch.stack([a, b, c], -1).reshape(-1, 3), torch.stack([a, c, d], -1).reshape(-1, 3)]
    )
    return xyz.float(), tris


def scene(size: int, faces: int, batch: int):
    vertices, tris = torus(faces)
    cams = orbit_cameras(batch, elevation=35.0, distance=1.8, focal=0.9)
    homogeneous = torch.cat([vertices, torch.ones(len(vertices), 1)], -1)
    clip = torch.einsum("bij,vj->bvi", cams.mvp(size, size), homogeneous).contiguous()
    return vertices, tris, cams, clip


def ours(size, faces, batch, repeats):
    vertices, tris, _, clip = scene(size, faces, batch)
    colours = torch.rand(1, len(vertices), 3)
    topology = edge_topology(tris)

    def forward():
        rast = rasterize(clip, tris, (size, size))
        return interpolate(colours, rast, tris)

    def forward_backward():
        pos, col = clip.clone().requires_grad_(), colours.clone().requires_grad_()
        rast = rasterize(pos, tris, (size, size))
        image = antialias(interpolate(col, rast, tris), rast, pos, tris, topology)
        image.sum().backward()

    def visibility():
        return rasterize(clip, tris, (size, size))

    coverage = visibility().mask.float().mean().item()
    times = (median_seconds(f, repeats) for f in (visibility, forward, forward_backward))
    return *times, coverage


def embree(size, faces, batch, repeats):
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    vertices, tris, cams, _ = scene(size, faces, batch)
    rays = cams.rays(size, size)
    origins = rays.origins.reshape(-1, 3).numpy().astype(np.float64)
    directions = rays.directions.reshape(-1, 3).numpy().astype(np.float64)
    mesh = trimesh.Trimesh(vertices.numpy(), tris.numpy(), process=False)

    def cast():
        RayMeshIntersector(mesh).intersects_first(origins, directions)

    return median_seconds(cast, repeats)


def peak_memory(size, faces, batch, run: bool = True) -> float:
    """Peak resident memory (MiB) of a fresh process that sets up the scene and, if `run`,
    does one forward+backward."""
    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "import raster as r\n"
        f"r.scene({size}, {faces}, {batch})\n"
        + (f"r.ours({size}, {faces}, {batch}, 1)\n" if run else "")
        # VmHWM: this process's own peak (ru_maxrss would include the parent's size at fork)
        + "hwm = [line for line in open('/proc/self/status') if line.startswith('VmHWM')]\n"
        + "print(int(hwm[0].split()[1]) / 1024)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quick", action="store_true", help="only 256^2 / 50k faces, batch 1")
    args = parser.parse_args()
    torch.set_num_threads(torch.get_num_threads())
    cases = [(256, 50_000, 1)] if args.quick else [(s, f, b) for s, f in CASES for b in (1, 4)]
    for size, faces, batch in cases:
        visible, fwd, fwd_bwd, coverage = ours(size, faces, batch, args.repeats)
        baseline = embree(size, faces, batch, args.repeats)
        emit(
            bench="raster",
            resolution=size,
            faces=faces,
            batch=batch,
            coverage=round(coverage, 3),
            rasterize_seconds=round(visible, 4),
            forward_seconds=round(fwd, 4),
            forward_backward_seconds=round(fwd_bwd, 4),
            embree_seconds=round(baseline, 4),
            rasterize_vs_embree=round(visible / baseline, 3),
            peak_rss_mib=round(peak_memory(size, faces, batch), 1),
            setup_rss_mib=round(peak_memory(size, faces, batch, run=False), 1),
            repeats=args.repeats,
            threads=torch.get_num_threads(),
        )


if __name__ == "__main__":
    main()
