"""Mesh files read through trimesh, into m3d's world frame.

glTF files (.glb, .gltf) are +Y up with the front facing +Z; m3d's world is +Z up with the front
facing +X, so their coordinates are permuted back: world (x, y, z) = glTF (z, x, y). Other
formats (.obj, .ply, .off, .stl) are read as they are, in m3d's world frame.

What is read is an `ExportMesh`, the type the exporters write: vertices (n, 3) float32, faces
(m, 3) int64, vertex colours (n, 3) float32 in [0, 1] or None, and UVs (n, 2) float32 with their
base colour texture (h, w, 3) float32 in [0, 1] (row 0 the top), or None; no normals.
"""

from pathlib import Path

import numpy as np

from m3d.errors import InputError
from m3d.formats.mesh_export import ExportMesh

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".off", ".stl")


def read_mesh(path: str | Path) -> ExportMesh:
    """A mesh file through trimesh (textures of glTF PBR and OBJ materials are kept)."""
    import trimesh

    file = Path(path)
    if file.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: not a mesh file m3d reads (use {', '.join(MESH_SUFFIXES)})")
    if not file.is_file():  # trimesh takes a missing path for the mesh's text
        raise InputError(f"{path}: {'is a directory' if file.is_dir() else 'no such file'}")
    try:
        mesh = trimesh.load(file, force="mesh", process=False)
    except Exception as error:  # trimesh raises many types for damaged files
        raise InputError(
            f"{path}: cannot read this mesh ({type(error).__name__}: {error})"
        ) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{path}: holds no triangles")
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    if file.suffix.lower() in (".glb", ".gltf"):
        vertices = vertices[:, [2, 0, 1]]
    uv, texture = _texture(mesh)
    return ExportMesh(
        np.ascontiguousarray(vertices),
        np.asarray(mesh.faces, dtype=np.int64),
        uv=uv,
        texture=texture,
        vertex_colors=_vertex_colors(mesh),
    )


def _texture(mesh) -> tuple[np.ndarray | None, np.ndarray | None]:
    visual = mesh.visual
    if visual is None or visual.kind != "texture" or getattr(visual, "uv", None) is None:
        return None, None
    material = visual.material
    image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
    if image is None:
        return None, None
    pixels = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    return np.asarray(visual.uv, dtype=np.float32)[:, :2], pixels


def _vertex_colors(mesh) -> np.ndarray | None:
    visual = mesh.visual
    if visual is None or visual.kind is None:
        return None
    if visual.kind == "texture":
        visual = visual.to_color()
    return np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
