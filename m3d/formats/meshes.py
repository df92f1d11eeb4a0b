"""Mesh files read through trimesh, into m3d's world frame.

Each format is read in the axes m3d writes it in (m3d.formats.mesh_frames: glTF and OBJ +Y up
with the front facing +Z; PLY, STL and OFF +Z up with the front facing -Y) and turned back to
m3d's world (+Z up, front +X). A file that m3d exported records where the world's origin lies in
it, and is moved back there too; any other file keeps its own origin.

What is read is an `ExportMesh`, the type the exporters write: vertices (n, 3) float32, faces
(m, 3) int64, vertex colours (n, 3) float32 in [0, 1] or None, and UVs (n, 2) float32 with their
base colour texture (h, w, 3) float32 in [0, 1] (row 0 the top), or None; no normals.
"""

from pathlib import Path

import numpy as np

from m3d.errors import InputError
from m3d.formats.mesh_export import ExportMesh
from m3d.formats.mesh_frames import Placement, placement_from, read_placement, to_world

MESH_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".off", ".stl")
_FLOAT32_MAX = float(np.finfo(np.float32).max)


def read_mesh(path: str | Path) -> ExportMesh:
    """A mesh file through trimesh (textures of glTF PBR and OBJ materials are kept)."""
    import trimesh

    file = Path(path)
    if file.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"{path}: not a mesh file m3d reads (use {', '.join(MESH_SUFFIXES)})")
    if not file.is_file():  # trimesh takes a missing path for the mesh's text
        raise InputError(f"{path}: {'is a directory' if file.is_dir() else 'no such file'}")
    try:
        loaded = trimesh.load(file, process=False, resolver=_resolver(file.parent))
        colors = _color_attribute(loaded)
        mesh = loaded.to_mesh() if isinstance(loaded, trimesh.Scene) else loaded
    except Exception as error:  # trimesh raises many types for damaged files
        raise InputError(
            f"{path}: cannot read this mesh ({type(error).__name__}: {error})"
        ) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"{path}: holds no triangles")
    faces = np.asarray(mesh.faces, dtype=np.int64)
    points = np.asarray(mesh.vertices, np.float64)
    check_mesh(path, points, faces)
    suffix = file.suffix.lower()
    gltf = suffix in (".glb", ".gltf")
    vertices = to_world(points.astype(np.float32), suffix, _placement(file, gltf))
    uv, texture = _texture(mesh)
    if uv is not None and not np.isfinite(uv).all():
        raise InputError(f"{path}: its texture coordinates hold NaN or infinite values")
    return ExportMesh(
        vertices,
        faces,
        uv=uv,
        texture=texture,
        vertex_colors=_vertex_colors(mesh, colors, gltf, textured=texture is not None),
    )


def check_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Refuse (InputError) a mesh whose faces name vertices it does not have, or whose vertices
    are not finite numbers (or would not be once in float32): no later step could draw or
    measure it."""
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"{path}: its faces are not triangles (shape {list(faces.shape)})")
    low, high = int(faces.min()), int(faces.max())
    if low < 0 or high >= len(vertices):
        bad = low if low < 0 else high
        raise InputError(
            f"{path}: a face names vertex {bad}, but the mesh has {len(vertices)} vertices "
            "(numbered from 0); the file is damaged"
        )
    bad = np.count_nonzero(
        ~np.isfinite(vertices).all(axis=1) | (np.abs(vertices) > _FLOAT32_MAX).any(axis=1)
    )
    if bad:
        raise InputError(
            f"{path}: {bad} of its {len(vertices)} vertices {'has' if bad == 1 else 'have'} NaN "
            "or infinite coordinates; "
            "m3d reads only meshes with finite vertices"
        )


def _resolver(folder: Path):
    """trimesh's resolver of a .gltf's side files, with their URIs percent-decoded, as glTF
    writes them (`my%20cube.bin`)."""
    from urllib.parse import unquote

    from trimesh.resolvers import FilePathResolver

    class Decoded(FilePathResolver):
        def get(self, name: str) -> bytes:
            return super().get(unquote(name))

    return Decoded(str(folder))


def _placement(file: Path, gltf: bool) -> Placement | None:
    """What an m3d export recorded of its placement (glTF: in `asset.extras`), or None."""
    if not gltf:
        return read_placement(file)
    from m3d.formats.gltf import read_tree

    try:
        extras = read_tree(file.read_bytes()).get("asset", {}).get("extras")
    except ValueError:  # trimesh has read the file; a placement is all that is missing
        return None
    return placement_from(extras) if isinstance(extras, dict) else None


def _color_attribute(loaded) -> np.ndarray | None:
    """A one-mesh glTF's COLOR_0 beside a material: trimesh keeps it as a vertex attribute of
    the scene's geometry, which joining the scene into one mesh drops."""
    geometries = list(getattr(loaded, "geometry", {}).values())
    if len(geometries) != 1:
        return None
    attributes = getattr(geometries[0].visual, "vertex_attributes", None) or {}
    return np.asarray(attributes["color"]) if "color" in attributes else None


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


def _vertex_colors(mesh, attribute: np.ndarray | None, linear: bool, textured: bool):
    """sRGB vertex colours in [0, 1] (or None): a texture's, sampled, when `textured`; else a
    glTF's COLOR_0 (`linear`, as glTF defines it; the `attribute` of `_color_attribute` when
    beside a material), else the visual's own colours."""
    from m3d.formats.images import linear_to_srgb

    visual = mesh.visual
    if textured:
        return _unit(np.asarray(visual.to_color().vertex_colors)).astype(np.float32)
    if attribute is not None and len(attribute) == len(mesh.vertices):
        colors = _unit(attribute)
    elif visual is None or visual.kind in (None, "texture"):  # "texture": a material alone
        return None
    else:
        colors = _unit(np.asarray(visual.vertex_colors))
    return (linear_to_srgb(colors) if linear else colors).astype(np.float32)


def _unit(colors: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] of normalized integer or float colours (an alpha channel dropped)."""
    rgb = colors[:, :3]
    if np.issubdtype(rgb.dtype, np.integer):
        return rgb / float(np.iinfo(rgb.dtype).max)
    return rgb.astype(np.float64)
