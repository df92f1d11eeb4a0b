"""glTF 2.0 as m3d writes it: one node, one mesh, one material, in three packagings.

`asset_tree` lays out the JSON and its binary buffer for a mesh that is already in glTF's axes
(m3d.formats.mesh_frames): positions with their bounds, normals, UVs (flipped to glTF's
top-left origin), COLOR_0 as normalized 8-bit RGBA, indices as 16-bit integers when every
index fits (below 65535, the primitive-restart value) and 32-bit otherwise, and the base colour
texture as PNG. Every buffer view starts on a 4-byte boundary and those of vertices and indices
name their target, as the Khronos validator asks.

- `.glb`: the JSON and the buffer in one binary file (`glb`);
- `.gltf`: the JSON beside `STEM.bin` and its texture (`gltf_files`);
- `.gltf --embed`: the JSON alone, the buffer (texture included) as a base64 data URI.
"""

import base64
import copy
import json
import struct
from dataclasses import dataclass
from urllib.parse import quote

import numpy as np

from m3d.formats import json_text

FLOAT, UNSIGNED_BYTE, UNSIGNED_SHORT, UNSIGNED_INT = 5126, 5121, 5123, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
LINEAR, LINEAR_MIPMAP_LINEAR, CLAMP_TO_EDGE = 9729, 9987, 33071
TRIANGLES = 4


@dataclass(frozen=True)
class Primitive:
    """One triangle mesh in glTF's axes: float32 positions (n, 3), unit normals (n, 3) or None,
    uv (n, 2) with (0, 0) the texture's bottom-left or None, linear RGBA8 colours (n, 4) or
    None, faces (m, 3), the PNG bytes of the base colour texture or None."""

    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    uv: np.ndarray | None = None
    colors: np.ndarray | None = None
    texture_png: bytes | None = None


@dataclass(frozen=True)
class Material:
    """A metallic-roughness material (the base colour is white, times the texture if any)."""

    metallic: float
    roughness: float


class _Buffer:
    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict] = []

    def view(self, payload: bytes, target: int | None = None) -> int:
        self.data += b"\x00" * (-len(self.data) % 4)
        entry = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(payload)}
        if target is not None:
            entry["target"] = target
        self.views.append(entry)
        self.data += payload
        return len(self.views) - 1


def asset_tree(
    primitive: Primitive, material: Material, name: str, extras: dict, generator: str
) -> tuple[dict, bytes]:
    """The glTF JSON (one scene, node, mesh and material, all called `name`; `extras` in
    `asset.extras`) and its binary buffer, with the texture in a buffer view."""
    buffer, accessors = _Buffer(), []

    def accessor(values: np.ndarray, kind: str, component: int, target: int, **more) -> int:
        view = buffer.view(np.ascontiguousarray(values).tobytes(), target)
        accessors.append(
            {"bufferView": view, "componentType": component, "count": len(values), "type": kind}
            | more
        )
        return len(accessors) - 1

    positions = primitive.positions.astype(np.float32)
    attributes = {
        "POSITION": accessor(
            positions,
            "VEC3",
            FLOAT,
            ARRAY_BUFFER,
            min=positions.min(0).tolist(),
            max=positions.max(0).tolist(),
        )
    }
    if primitive.normals is not None:
        attributes["NORMAL"] = accessor(
            primitive.normals.astype(np.float32), "VEC3", FLOAT, ARRAY_BUFFER
        )
    if primitive.uv is not None:
        flipped = np.stack([primitive.uv[:, 0], 1 - primitive.uv[:, 1]], 1).astype(np.float32)
        attributes["TEXCOORD_0"] = accessor(flipped, "VEC2", FLOAT, ARRAY_BUFFER)
    if primitive.colors is not None:
        attributes["COLOR_0"] = accessor(
            primitive.colors.astype(np.uint8), "VEC4", UNSIGNED_BYTE, ARRAY_BUFFER, normalized=True
        )
    small = len(positions) <= 65535
    indices = primitive.faces.astype(np.uint16 if small else np.uint32).reshape(-1)
    index = accessor(
        indices, "SCALAR", UNSIGNED_SHORT if small else UNSIGNED_INT, ELEMENT_ARRAY_BUFFER
    )
    pbr = {
        "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
        "metallicFactor": material.metallic,
        "roughnessFactor": material.roughness,
    }
    tree = {
        "asset": {"version": "2.0", "generator": generator, "extras": extras},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0}],
        "meshes": [
            {
                "name": name,
                "primitives": [
                    {"attributes": attributes, "indices": index, "material": 0, "mode": TRIANGLES}
                ],
            }
        ],
        "materials": [{"name": name, "pbrMetallicRoughness": pbr, "doubleSided": False}],
        "accessors": accessors,
    }
    if primitive.texture_png is not None:
        image = buffer.view(primitive.texture_png)
        tree["images"] = [{"name": name, "bufferView": image, "mimeType": "image/png"}]
        tree["samplers"] = [
            {
                "magFilter": LINEAR,
                "minFilter": LINEAR_MIPMAP_LINEAR,
                "wrapS": CLAMP_TO_EDGE,
                "wrapT": CLAMP_TO_EDGE,
            }
        ]
        tree["textures"] = [{"sampler": 0, "source": 0}]
        pbr["baseColorTexture"] = {"index": 0}
    data = bytes(buffer.data) + b"\x00" * (-len(buffer.data) % 4)
    tree["bufferViews"] = buffer.views
    tree["buffers"] = [{"byteLength": len(data)}]
    return tree, data


def glb(tree: dict, data: bytes) -> bytes:
    """The binary form: a 12-byte header, the JSON chunk (space-padded), the BIN chunk."""
    text = json.dumps(tree, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    chunks = struct.pack("<I4s", len(text), b"JSON") + text
    chunks += struct.pack("<I4s", len(data), b"BIN\x00") + data
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def gltf_files(
    tree: dict, data: bytes, stem: str, embed: bool, image_name: str
) -> dict[str, bytes]:
    """The .gltf form: `stem`.gltf with `stem`.bin and the texture `image_name` beside it, or
    (`embed`) the JSON alone with the buffer as a data URI."""
    tree = copy.deepcopy(tree)  # a copy to change
    if embed:
        encoded = base64.b64encode(data).decode()
        tree["buffers"][0]["uri"] = f"data:application/octet-stream;base64,{encoded}"
        return {f"{stem}.gltf": _json(tree)}
    files = {f"{stem}.gltf": b"", f"{stem}.bin": b""}
    if "images" in tree:  # the texture leaves the buffer for a file of its own
        image_view = tree["images"][0].pop("bufferView")
        del tree["images"][0]["mimeType"]
        view = tree["bufferViews"].pop(image_view)
        image = data[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]
        data = data[: view["byteOffset"]]  # the image's view is the last one
        data += b"\x00" * (-len(data) % 4)
        tree["images"][0]["uri"] = quote(image_name)
        tree["buffers"][0]["byteLength"] = len(data)
        files[image_name] = image
    tree["buffers"][0]["uri"] = quote(f"{stem}.bin")
    files[f"{stem}.bin"] = data
    files[f"{stem}.gltf"] = _json(tree)
    return files


def read_tree(raw: bytes) -> dict:
    """The JSON of a .glb or .gltf file's bytes."""
    if raw[:4] != b"glTF":
        return json_text.loads(raw)
    size, kind = struct.unpack_from("<I4s", raw, 12)
    if kind != b"JSON":
        raise ValueError("the first chunk of a .glb is not JSON")
    return json_text.loads(raw[20 : 20 + size])


def _json(tree: dict) -> bytes:
    return json.dumps(tree, indent=1).encode() + b"\n"
