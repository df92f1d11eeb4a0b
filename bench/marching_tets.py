"""Marching tetrahedra forward+backward: m3d's implementation against threestudio's, side by side.

The baseline is threestudio's pure-PyTorch `MarchingTetrahedraHelper._forward`, read at
run time from a local git clone (nothing of it is copied into m3d) and fed the same grid
(m3d's Kuhn grid, written to the .npz file its constructor loads), the same vertex positions and
the same SDF (negated: threestudio counts a positive SDF as inside). m3d runs as
`DMTet.surface` does: cells that the surface cannot cross are culled by pooling the vertex
signs first (`crossing_tets`). Each timing: extract the
surface, then backpropagate a random upstream gradient on the vertex positions to the SDF and
the deformed grid. SDFs: an analytic sphere and a noisy blob (many more crossings).

    git clone https://github.com/threestudio-project/threestudio CLONE
    .venv/bin/python bench/marching_tets.py --threestudio CLONE [--grids 48 128] [--repeats 5]

CLONE may also come from the environment variable THREESTUDIO_CLONE. Without either, only m3d
is timed and a `skipped` line (and a message on stderr) says that the baseline is missing.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import types
import typing
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit, median_seconds  # noqa: E402

from m3d.geometry.marching_tets import marching_tets  # noqa: E402
from m3d.geometry.tetgrid import crossing_tets, tet_grid  # noqa: E402

NO_CLONE = (
    "no threestudio clone: pass --threestudio CLONE or set THREESTUDIO_CLONE "
    "(git clone https://github.com/threestudio-project/threestudio CLONE); timing m3d alone"
)


def threestudio_helper(clone: str, grid, folder: Path):
    """threestudio's MarchingTetrahedraHelper over `grid`, its module run from the clone."""
    git_dir = Path(clone) / ".git" if (Path(clone) / ".git").exists() else Path(clone)
    source = subprocess.run(
        ["git", "--git-dir", str(git_dir), "show", "HEAD:threestudio/models/isosurface.py"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    import jaxtyping

    typing_module = types.ModuleType("threestudio.utils.typing")
    for name in ("Float", "Integer", "Int", "Bool", "Shaped"):
        setattr(typing_module, name, getattr(jaxtyping, name))
    typing_module.__dict__.update({k: getattr(typing, k) for k in typing.__all__})
    typing_module.Tensor = torch.Tensor
    typing_module.__all__ = [k for k in typing_module.__dict__ if not k.startswith("_")]
    mesh_module = types.ModuleType("threestudio.models.mesh")
    mesh_module.Mesh = dict
    root = types.ModuleType("threestudio")
    root.warn = print
    sys.modules |= {
        "threestudio": root,
        "threestudio.models": types.ModuleType("threestudio.models"),
        "threestudio.models.mesh": mesh_module,
        "threestudio.utils": types.ModuleType("threestudio.utils"),
        "threestudio.utils.typing": typing_module,
    }
    namespace: dict = {"__name__": "threestudio_isosurface"}
    exec(compile(source, "threestudio/models/isosurface.py", "exec"), namespace)
    path = folder / f"tets_{grid.resolution}.npz"
    np.savez(path, vertices=grid.vertices.numpy(), indices=grid.tets.numpy())
    return namespace["MarchingTetrahedraHelper"](grid.resolution, str(path))


def sdfs(grid, generator):
    radius = grid.vertices.norm(dim=-1)
    yield "sphere", radius - 0.5
    noise = torch.randn(len(radius), generator=generator) * 0.05
    yield "noisy_blob", radius - 0.5 + noise


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument(
        "--threestudio",
        metavar="CLONE",
        default=os.environ.get("THREESTUDIO_CLONE"),
        help="a git clone of threestudio (default: $THREESTUDIO_CLONE)",
    )
    parser.add_argument("--grids", type=int, nargs="+", default=[48, 128])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if args.threestudio is None:
        print(f"marching_tets.py: {NO_CLONE}", file=sys.stderr)
    elif not Path(args.threestudio).exists():
        parser.error(f"--threestudio {args.threestudio}: no such folder")
    have_clone = args.threestudio is not None
    generator = torch.Generator().manual_seed(0)
    with tempfile.TemporaryDirectory() as folder:
        for resolution in args.grids:
            grid = tet_grid(resolution)
            theirs = (
                threestudio_helper(args.threestudio, grid, Path(folder)) if have_clone else None
            )
            if not have_clone:
                emit(bench="marching_tets", skipped="no threestudio clone (--threestudio CLONE)")
            for name, sdf in sdfs(grid, generator):
                offsets = torch.randn(grid.vertices.shape, generator=generator) * 0.1
                results = {}
                for impl in ("m3d", "threestudio") if have_clone else ("m3d",):
                    values = sdf.clone().requires_grad_()
                    deformation = offsets.clone().requires_grad_()

                    def step(
                        impl=impl,
                        values=values,
                        deformation=deformation,
                        grid=grid,
                        resolution=resolution,
                        theirs=theirs,
                    ):
                        positions = grid.vertices + deformation / resolution
                        if impl == "m3d":  # as DMTet.surface: only the cells it crosses
                            cut = grid.tets[crossing_tets(resolution, values.detach() < 0)]
                            surface = marching_tets(positions, values, cut)
                            vertices, faces = surface.vertices, surface.faces
                        else:
                            vertices, faces = theirs._forward(positions, -values, grid.tets)
                        vertices.backward(torch.ones_like(vertices))
                        values.grad = deformation.grad = None
                        return len(faces)

                    faces = step()
                    seconds = median_seconds(step, args.repeats)
                    results[impl] = seconds
                    emit(
                        bench="marching_tets",
                        impl=impl,
                        grid=resolution,
                        sdf=name,
                        tets=len(grid.tets),
                        faces=faces,
                        seconds=seconds,
                    )
                if have_clone:
                    emit(
                        bench="marching_tets_ratio",
                        grid=resolution,
                        sdf=name,
                        threestudio_over_m3d=results["threestudio"] / results["m3d"],
                    )


if __name__ == "__main__":
    main()
