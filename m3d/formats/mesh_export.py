"""Mesh files that open everywhere: glTF (.glb, .gltf), Wavefront OBJ (+ .mtl and texture), PLY,
and USD (.usda, .usdc, .usdz) when usd-core is installed.

`EXPORTERS` maps an output extension to a function `(mesh, stem, asset) -> {file name: bytes}`;
the first file is the one named by the output path, the others (an OBJ's material and texture,
a .gltf's buffer and texture, a .usda's or .usdc's texture) go beside it. Side files are named
after the main file and its format (`texture_name`: a.obj's texture is a_obj_albedo.png, a
.gltf's a_gltf_albedo.png), so that the formats of one asset share a folder without one
overwriting another's. glTF is laid out by m3d.formats.gltf and USD by m3d.formats.usd; OBJ and
PLY are assembled with trimesh; an OBJ's texture file is written with OpenImageIO, a glTF's
and a USD's are the same 8-bit pixels as PNG.

Each format gets its own axes and the asset's origin (m3d.formats.mesh_frames), recorded in the
file with the prompt and m3d's version; node, mesh and material are named after the asset. The
material is PBR with the baked base colour, no metal and full roughness (the texture is albedo,
lit by the renderer); a glTF without a texture gets the same material with a white base colour,
so that its COLOR_0 (linear, as glTF defines it; m3d's colours are sRGB) shows as it is.
"""

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from m3d.errors import InputError
from m3d.formats.images import as_uint8, encode_image, srgb_to_linear
from m3d.formats.mesh_frames import placed, text_record, turned

METALLIC, ROUGHNESS = 0.0, 1.0  # every exported glTF material: an albedo, no metal


@dataclass(frozen=True)
class ExportMesh:
    """What a mesh file holds: what an exporter writes and `m3d.formats.meshes.read_mesh` reads
    back (in the world frame). Arrays: vertices (n, 3) float32, faces (m, 3) int64, uv (n, 2)
    float32 with (0, 0) the texture's bottom-left corner, texture (h, w, 3) float32 in [0, 1],
    vertex_colors (n, 3) float32 in [0, 1], normals (n, 3) float32 unit vertex normals (equal on
    both sides of a UV seam, so shading shows no seams)."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    texture_format: str = "png"  # or "exr" (OBJ only: glTF textures are PNG or JPEG)


@dataclass(frozen=True)
class Asset:
    """What a file says of its asset besides the mesh: the name of its node, mesh and material,
    the prompt, where its origin lies (m3d.formats.mesh_frames.ORIGINS) and, for .gltf, whether
    its buffer and texture are embedded as data URIs instead of files beside it."""

    name: str = "m3d"
    prompt: str = ""
    origin: str = "bottom"
    embed: bool = False


def slug(text: str, fallback: str = "m3d") -> str:
    """A name for files and scene objects: lowercase ASCII letters, digits and hyphens (accents
    dropped)."""
    import re
    import unicodedata

    plain = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    words = re.findall(r"[a-z0-9]+", plain.lower())
    return "-".join(words)[:64].strip("-") or fallback


def texture_name(stem: str, suffix: str, texture_format: str = "png") -> str:
    """The file name of the texture beside `stem` + `suffix` (a.obj: a_obj_albedo.png)."""
    return f"{stem}_{suffix.lstrip('.').lower()}_albedo.{texture_format}"


def export_glb(mesh: ExportMesh, stem: str, asset: Asset = Asset()) -> dict[str, bytes]:
    from m3d.formats.gltf import glb

    return {f"{stem}.glb": glb(*_gltf_tree(mesh, asset))}


def export_gltf(mesh: ExportMesh, stem: str, asset: Asset = Asset()) -> dict[str, bytes]:
    """`stem`.gltf with `stem`.bin and its texture beside it, or one file with `asset.embed`."""
    from m3d.formats.gltf import gltf_files

    image = texture_name(stem, ".gltf")
    return gltf_files(*_gltf_tree(mesh, asset), stem, asset.embed, image)


def export_obj(mesh: ExportMesh, stem: str, asset: Asset = Asset()) -> dict[str, bytes]:
    """`stem`.obj referencing `stem`.mtl, whose base colour map is `stem`_obj_albedo.png (or
    .exr)."""
    from trimesh.exchange.obj import export_obj as trimesh_obj

    tri, placement = _trimesh(mesh, ".obj", asset)
    text = trimesh_obj(
        tri,
        include_normals=mesh.normals is not None,
        include_texture=mesh.uv is not None,
        return_texture=False,
        header=None,
    )
    # trimesh names a material of its own; the material here is ours, named after the asset.
    body = [line for line in text.splitlines() if not line.startswith(("mtllib", "usemtl", "#"))]
    textured = mesh.texture is not None
    lines = [
        text_record(placement, ".obj"),
        *([f"mtllib {stem}.mtl"] if textured else []),
        f"o {asset.name}",
        *([f"usemtl {asset.name}"] if textured else []),
        *body,
    ]
    files = {f"{stem}.obj": b""}
    if textured:
        image = texture_name(stem, ".obj", mesh.texture_format)
        files[f"{stem}.mtl"] = (
            f"newmtl {asset.name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {image}\n"
        ).encode()
        files[image] = encode_image(mesh.texture, mesh.texture_format)
    files[f"{stem}.obj"] = ("\n".join(lines) + "\n").encode()
    return files


def export_ply(mesh: ExportMesh, stem: str, asset: Asset = Asset()) -> dict[str, bytes]:
    """Binary PLY with per-vertex colours (when given) and the record in a header comment; no
    UVs, as PLY has no texture maps (three.js's PLYLoader fails on trimesh's)."""
    from dataclasses import replace

    tri, placement = _trimesh(replace(mesh, uv=None, texture=None), ".ply", asset)
    magic, encoding, rest = tri.export(file_type="ply", encoding="binary").split(b"\n", 2)
    comment = text_record(placement, ".ply").encode()  # after the format line, as PLY wants
    return {f"{stem}.ply": b"\n".join([magic, encoding, comment, rest])}


def export_usda(mesh: ExportMesh, stem: str, asset: Asset = Asset()) -> dict[str, bytes]:
    """`stem`.usda (text) with its texture beside it."""
    return _usd_files(mesh, stem, asset, "usda")


def export_usdc(mesh: ExportMesh, stem: str, asset: Asset = Asset()) -> dict[str, bytes]:
    """`stem`.usdc (USD's binary crate format) with its texture beside it."""
    return _usd_files(mesh, stem, asset, "usdc")


def export_usdz(mesh: ExportMesh, stem: str, asset: Asset = Asset()) -> dict[str, bytes]:
    """`stem`.usdz: one package holding the layer and its texture."""
    return _usd_files(mesh, stem, asset, "usdz")


EXPORTERS = {
    ".glb": export_glb,
    ".gltf": export_gltf,
    ".obj": export_obj,
    ".ply": export_ply,
    ".usda": export_usda,
    ".usdc": export_usdc,
    ".usdz": export_usdz,
}
USD = (".usda", ".usdc", ".usdz")  # the formats of the optional extra m3d[usd]


def exporter_for(path: str | Path):
    """The exporter of `path`'s extension, in any case; the main file it gives is named with the
    extension as `path` spells it (UP.OBJ, beside UP.mtl and UP.png)."""
    suffix = Path(path).suffix
    if suffix.lower() not in EXPORTERS:
        raise InputError(
            f"{path}: unknown mesh format {suffix.lower() or '(no extension)'!r}; "
            f"use one of {', '.join(EXPORTERS)}"
        )
    if suffix.lower() in USD:  # fails here, before any work, when usd-core is missing
        from m3d.formats.usd import require

        require()
    exporter = EXPORTERS[suffix.lower()]
    return exporter if suffix == suffix.lower() else partial(_spelled, exporter, suffix)


def _spelled(
    exporter, suffix: str, mesh: ExportMesh, stem: str, asset: Asset = Asset()
) -> dict[str, bytes]:
    """`exporter`'s files with the main one (the first) named `stem` + `suffix`."""
    files = exporter(mesh, stem, asset)
    main = next(iter(files))
    return {(stem + suffix if name == main else name): data for name, data in files.items()}


def _trimesh(mesh: ExportMesh, suffix: str, asset: Asset):
    """The mesh as a trimesh object in the axes and placement of `suffix`, and the record."""
    import trimesh
    from trimesh.visual import ColorVisuals, TextureVisuals

    visual = None
    if mesh.vertex_colors is not None:
        visual = ColorVisuals(vertex_colors=_rgba8(mesh.vertex_colors))
    elif mesh.uv is not None:
        visual = TextureVisuals(uv=mesh.uv)
    vertices, placement = placed(mesh.vertices, suffix, asset.origin, asset.prompt)
    tri = trimesh.Trimesh(vertices, mesh.faces, visual=visual, process=False)
    if mesh.normals is not None:
        tri.vertex_normals = turned(mesh.normals, suffix)
    return tri, placement


def _gltf_tree(mesh: ExportMesh, asset: Asset) -> tuple[dict, bytes]:
    from m3d import __version__
    from m3d.formats.gltf import Material, asset_tree

    primitive, placement = _primitive(mesh, asset, ".glb")
    return asset_tree(
        primitive,
        Material(METALLIC, ROUGHNESS),
        asset.name,
        placement.record(),
        f"m3d {__version__}",
    )


def _usd_files(mesh: ExportMesh, stem: str, asset: Asset, packaging: str) -> dict[str, bytes]:
    from m3d import __version__
    from m3d.formats.gltf import Material
    from m3d.formats.usd import usd_files

    primitive, placement = _primitive(mesh, asset, "." + packaging)
    material, generator = Material(METALLIC, ROUGHNESS), f"m3d {__version__}"
    texture = texture_name(stem, "." + packaging)
    return usd_files(
        primitive, material, asset.name, placement.record(), generator, stem, packaging, texture
    )


def _primitive(mesh: ExportMesh, asset: Asset, suffix: str):
    """The mesh in the axes and placement of `suffix` (glTF's, which USD's files take too) as a
    glTF primitive: linear RGBA8 vertex colours, the texture as PNG; and the placement."""
    from m3d.formats.gltf import Primitive

    if mesh.texture_format != "png":
        raise InputError(f"{suffix} textures are PNG; --texture-format exr is for .obj")
    vertices, placement = placed(mesh.vertices, suffix, asset.origin, asset.prompt)
    colors = None if mesh.vertex_colors is None else _rgba8(srgb_to_linear(mesh.vertex_colors))
    primitive = Primitive(
        vertices,
        mesh.faces,
        normals=None if mesh.normals is None else turned(mesh.normals, suffix),
        uv=mesh.uv,
        colors=colors,
        texture_png=None if mesh.texture is None else encode_image(mesh.texture, "png"),
    )
    return primitive, placement


def _rgba8(colors: np.ndarray) -> np.ndarray:
    rgb = as_uint8(colors)
    return np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
