"""Mesh files that open everywhere: glTF (.glb, .gltf), Wavefront OBJ (+ .mtl and texture), PLY.

`EXPORTERS` maps an output extension to a function `(mesh, stem) -> {file name: bytes}`; the first
file is the one named by the output path, the others (an OBJ's material and texture) go beside
it. Files are assembled with trimesh; an OBJ's texture file is written with OpenImageIO, and a
glTF file embeds the same 8-bit pixels as PNG through Pillow (trimesh embeds PIL images).

Frames: an `ExportMesh` is in m3d's world frame (+Z up, front +X, docs/conventions.md). glTF is +Y
up with its front +Z, so glTF files get the cyclic permutation (x, y, z) -> (y, z, x), which keeps
handedness; world units are written as metres. OBJ and PLY have no convention of their own and
keep the world frame, as `m3d eval` reads them back. The material is PBR with the baked base colour,
no metal and full roughness (the texture is albedo, lit by the renderer); a glTF without a
texture gets the same material with a white base colour, so that its COLOR_0 (linear, as glTF
defines it; m3d's colours are sRGB) shows as it is.
"""

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from m3d.errors import InputError
from m3d.formats.images import as_uint8, encode_image, srgb_to_linear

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


def to_gltf_frame(vertices: np.ndarray) -> np.ndarray:
    """World (+Z up, front +X) to glTF (+Y up, front +Z): (x, y, z) -> (y, z, x)."""
    return np.ascontiguousarray(vertices[:, [1, 2, 0]])


def export_glb(mesh: ExportMesh, stem: str) -> dict[str, bytes]:
    from trimesh.exchange.gltf import export_glb as trimesh_glb

    return {
        f"{stem}.glb": trimesh_glb(
            _scene(mesh),
            include_normals=mesh.normals is not None,
            tree_postprocessor=_finish_tree,
        )
    }


def export_gltf(mesh: ExportMesh, stem: str) -> dict[str, bytes]:
    """One self-contained .gltf: the .glb's JSON with its binary chunk as a data URI."""
    return {f"{stem}.gltf": glb_to_gltf(export_glb(mesh, stem)[f"{stem}.glb"])}


def glb_to_gltf(glb: bytes) -> bytes:
    """The same asset as JSON: the binary chunk (buffer 0) embedded as a base64 data URI."""
    import base64
    import json
    import struct

    _, _, length = struct.unpack_from("<4sII", glb, 0)
    offset, tree, binary = 12, None, b""
    while offset < length:
        size, kind = struct.unpack_from("<I4s", glb, offset)
        chunk = glb[offset + 8 : offset + 8 + size]
        if kind == b"JSON":
            tree = json.loads(chunk)
        elif kind == b"BIN\x00":
            binary = chunk
        offset += 8 + size
    if binary:
        encoded = base64.b64encode(binary).decode()
        tree["buffers"][0]["uri"] = f"data:application/octet-stream;base64,{encoded}"
    return json.dumps(tree, separators=(",", ":")).encode()


def export_obj(mesh: ExportMesh, stem: str) -> dict[str, bytes]:
    """`stem`.obj referencing `stem`.mtl, whose base colour map is `stem`.png (or .exr)."""
    from trimesh.exchange.obj import export_obj as trimesh_obj

    tri = _trimesh(mesh)
    text = trimesh_obj(
        tri,
        include_normals=mesh.normals is not None,
        include_texture=mesh.uv is not None,
        return_texture=False,
        header="m3d",
    )
    # trimesh names a material of its own; the material here is ours.
    lines = [line for line in text.splitlines() if not line.startswith(("mtllib", "usemtl"))]
    files = {f"{stem}.obj": b""}
    if mesh.texture is not None:
        image = f"{stem}.{mesh.texture_format}"
        lines = [f"mtllib {stem}.mtl", f"usemtl {stem}", *lines]
        files[f"{stem}.mtl"] = (
            f"newmtl {stem}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {image}\n".encode()
        )
        files[image] = encode_image(mesh.texture, mesh.texture_format)
    files[f"{stem}.obj"] = ("\n".join(lines) + "\n").encode()
    return files


def export_ply(mesh: ExportMesh, stem: str) -> dict[str, bytes]:
    """Binary PLY with per-vertex colours (when given)."""
    tri = _trimesh(mesh)
    return {f"{stem}.ply": tri.export(file_type="ply", encoding="binary")}


EXPORTERS = {".glb": export_glb, ".gltf": export_gltf, ".obj": export_obj, ".ply": export_ply}


def exporter_for(path: str | Path):
    """The exporter of `path`'s extension, in any case; the main file it gives is named with the
    extension as `path` spells it (UP.OBJ, beside UP.mtl and UP.png)."""
    suffix = Path(path).suffix
    if suffix.lower() not in EXPORTERS:
        raise InputError(
            f"{path}: unknown mesh format {suffix.lower() or '(no extension)'!r}; "
            f"use one of {', '.join(EXPORTERS)}"
        )
    exporter = EXPORTERS[suffix.lower()]
    return exporter if suffix == suffix.lower() else partial(_spelled, exporter, suffix)


def _spelled(exporter, suffix: str, mesh: ExportMesh, stem: str) -> dict[str, bytes]:
    """`exporter`'s files with the main one (the first) named `stem` + `suffix`."""
    files = exporter(mesh, stem)
    main = next(iter(files))
    return {(stem + suffix if name == main else name): data for name, data in files.items()}


def _trimesh(mesh: ExportMesh, gltf: bool = False):
    """The mesh as a trimesh object, in glTF's frame when `gltf` (with the PBR material)."""
    import trimesh
    from trimesh.visual import ColorVisuals, TextureVisuals

    visual = None
    if mesh.vertex_colors is not None:
        colors = srgb_to_linear(mesh.vertex_colors) if gltf else mesh.vertex_colors
        visual = ColorVisuals(vertex_colors=_rgba8(colors))
    elif mesh.uv is not None:
        material = _pbr(mesh.texture) if gltf and mesh.texture is not None else None
        visual = TextureVisuals(uv=mesh.uv, material=material)
    frame = to_gltf_frame if gltf else np.asarray
    tri = trimesh.Trimesh(frame(mesh.vertices), mesh.faces, visual=visual, process=False)
    if mesh.normals is not None:
        tri.vertex_normals = frame(mesh.normals)
    return tri


def _scene(mesh: ExportMesh):
    import trimesh

    if mesh.texture_format != "png":
        raise InputError("glTF textures are PNG; --texture-format exr is for .obj")
    return trimesh.Scene(_trimesh(mesh, gltf=True))


def _finish_tree(tree: dict) -> None:
    """What trimesh leaves out of the glTF JSON: buffer targets, a material for every primitive
    (one without a texture gets a non-metallic white one) and the generator."""
    _buffer_targets(tree)
    for gltf_mesh in tree.get("meshes", []):
        for primitive in gltf_mesh["primitives"]:
            if "material" not in primitive:
                materials = tree.setdefault("materials", [])
                materials.append(
                    {
                        "name": "m3d",
                        "pbrMetallicRoughness": {
                            "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                            "metallicFactor": METALLIC,
                            "roughnessFactor": ROUGHNESS,
                        },
                    }
                )
                primitive["material"] = len(materials) - 1
    tree.setdefault("asset", {})["generator"] = "m3d"


def _buffer_targets(tree: dict) -> None:
    """Mark vertex and index buffer views (the validator hints that engines want them)."""
    views = tree.get("bufferViews", [])
    for gltf_mesh in tree.get("meshes", []):
        for primitive in gltf_mesh["primitives"]:
            for accessor in primitive["attributes"].values():
                views[tree["accessors"][accessor]["bufferView"]]["target"] = 34962
            if "indices" in primitive:
                views[tree["accessors"][primitive["indices"]]["bufferView"]]["target"] = 34963


def _pbr(texture: np.ndarray):
    from PIL import Image
    from trimesh.visual.material import PBRMaterial

    return PBRMaterial(
        name="m3d", baseColorTexture=Image.fromarray(as_uint8(texture)),
        metallicFactor=METALLIC, roughnessFactor=ROUGHNESS, doubleSided=False,
    )  # fmt: skip


def _rgba8(colors: np.ndarray) -> np.ndarray:
    rgb = as_uint8(colors)
    return np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
