"""Mesh files read through trimesh, into m3d's world frame.

glTF files (.glb, .gltf) are +Y up with the front facing +Z; m3d's world is +Z up with the front
facing +X, so their coordinates are permuted back: world (x, y, z) = glTF (z, x, y). Other
formats (.obj, .ply, .off, .stl) are read as they are, in m3d's world frame.
"""

from pathlib import Path

import numpy as np

from m3d.errors import InputError

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".off", ".stl")


def load_mesh(path: str | Path):  # -> m3d.world.evaluate.SurfaceMesh
    """Vertices, faces and per-vertex colours (when the file has any) of a mesh file."""
    import torch
    import trimesh

    from m3d.world.evaluate import SurfaceMesh

    file = Path(path)
    if file.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: not a mesh file m3d reads (use {', '.join(MESH_SUFFIXES)})")
    try:
        mesh = trimesh.load(file, force="mesh", process=False)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except Exception as error:  # trimesh raises many types for damaged files
        raise InputError(
            f"{path}: cannot read this mesh ({type(error).__name__}: {error})"
        ) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{path}: holds no triangles")
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    if file.suffix.lower() in (".glb", ".gltf"):
        vertices = vertices[:, [2, 0, 1]]
    colors = _vertex_colors(mesh)
    return SurfaceMesh(
        torch.from_numpy(np.ascontiguousarray(vertices)),
        torch.from_numpy(np.asarray(mesh.faces, dtype=np.int64)),
        None if colors is None else torch.from_numpy(colors),
    )


def _vertex_colors(mesh) -> np.ndarray | None:
    visual = mesh.visual
    if visual is None or visual.kind is None:
        return None
    if visual.kind == "texture":
        visual = visual.to_color()
    return np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
