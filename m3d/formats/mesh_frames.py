"""The axes of each mesh format, where an exported asset's origin lies, and the record of both.

m3d's world is +Z up with the front facing +X (docs/conventions.md). Files take the convention
their readers assume:

- glTF (.glb, .gltf), as its specification defines, OBJ, as Blender's default OBJ importer
  and three.js's OBJLoader assume, and USD (.usda, .usdc, .usdz), whose stage declares
  upAxis Y as AR Quick Look wants: +Y up, front +Z. File = (y, z, x) of the world.
- PLY (and, read back, STL and OFF), which have no common convention: +Z up, front -Y, as
  Blender's PLY importer assumes and where Blender puts a .glb's front (its front view looks
  along +Y). File = (y, -x, z) of the world, a quarter turn about the vertical.

Both are rotations, so handedness and face winding are kept. An export then moves the object
(`--origin`): `bottom` stands it on the ground plane (up = 0) centred in the two horizontal
axes, `center` puts its bounding-box centre at the origin. The `Placement` is recorded in the
file (glTF `asset.extras`; a `# m3d {json}` line in OBJ, a `comment m3d {json}` line in PLY's
header) with the prompt and m3d's version, so that `read_placement` and
m3d.formats.meshes.read_mesh bring the mesh back to the world frame exactly.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from m3d.formats import json_text

if TYPE_CHECKING:  # numpy is imported where it is used: the command line's --help stays light
    import numpy as np

ORIGINS = ("bottom", "center")
Y_UP = (".glb", ".gltf", ".obj", ".usda", ".usdc", ".usdz")
_Y_UP_ROWS = ((0, 1, 0), (0, 0, 1), (1, 0, 0))  # file = rows @ world
_Z_UP_ROWS = ((0, 1, 0), (-1, 0, 0), (0, 0, 1))
RECORD_LINES = {".obj": "# m3d ", ".ply": "comment m3d "}  # how OBJ and PLY hold the record


def rotation(suffix: str) -> np.ndarray:
    """The (3, 3) rotation from world to file axes of a format (`suffix` such as '.ply')."""
    import numpy as np

    return np.array(_Y_UP_ROWS if suffix.lower() in Y_UP else _Z_UP_ROWS, np.float32)


def up_axis(suffix: str) -> int:
    """The file axis that points up: 1 (Y) for glTF, OBJ and USD, 2 (Z) for the others."""
    return 1 if suffix.lower() in Y_UP else 2


@dataclass(frozen=True)
class Placement:
    """What an export records: `world_origin` is where the world's origin lies in the file's
    coordinates (file = rotation @ world + world_origin)."""

    origin: str
    world_origin: tuple[float, float, float]
    prompt: str = ""
    m3d_version: str = ""

    def record(self) -> dict:
        return {**asdict(self), "world_origin": list(self.world_origin)}


def placed(
    points: np.ndarray, suffix: str, origin: str, prompt: str = ""
) -> tuple[np.ndarray, Placement]:
    """World points (n, 3) in a format's axes, moved as `origin` asks, and the record of it."""
    import numpy as np

    from m3d import __version__

    if len(points) == 0:
        from m3d.errors import InputError

        raise InputError("the mesh holds no vertices; nothing to write")
    axes = points @ rotation(suffix).T
    low, high = axes.min(0), axes.max(0)
    shift = -(low + high) / 2
    if origin == "bottom":
        shift[up_axis(suffix)] = -low[up_axis(suffix)]
    moved = (axes + shift).astype(np.float32)
    world_origin = tuple(round(float(v), 7) for v in shift)
    return moved, Placement(origin, world_origin, prompt, __version__)


def turned(vectors: np.ndarray, suffix: str) -> np.ndarray:
    """World directions (normals) in a format's axes."""
    import numpy as np

    return np.ascontiguousarray((vectors @ rotation(suffix).T).astype(np.float32))


def to_world(points: np.ndarray, suffix: str, placement: Placement | None) -> np.ndarray:
    """A file's points back in the world frame (`placement`: what the file records, if any)."""
    import numpy as np

    if placement is not None:
        points = points - np.asarray(placement.world_origin, np.float32)
    return np.ascontiguousarray((points @ rotation(suffix)).astype(np.float32))


def placement_from(record) -> Placement | None:
    """The `Placement` of a recorded dict, or None when it is not one (a file m3d did not
    write, or one edited since)."""
    import math

    try:
        origin, world_origin = record["origin"], record["world_origin"]
        values = tuple(float(v) for v in world_origin)
        if origin not in ORIGINS or len(values) != 3 or not all(map(math.isfinite, values)):
            return None
        return Placement(
            origin, values, str(record.get("prompt", "")), str(record.get("m3d_version", ""))
        )
    except (KeyError, TypeError, ValueError):
        return None


def text_record(placement: Placement, suffix: str) -> str:
    """The one-line record of an OBJ ('# m3d {...}') or PLY ('comment m3d {...}') file."""
    return RECORD_LINES[suffix] + json.dumps(placement.record(), ensure_ascii=True)


def read_placement(path: Path) -> Placement | None:
    """The record of an OBJ or PLY file m3d wrote (in its first lines), or None."""
    if path.suffix.lower() not in RECORD_LINES:
        return None
    prefix = RECORD_LINES[path.suffix.lower()].encode()
    with open(path, "rb") as file:
        for _ in range(64):
            line = file.readline(1 << 16)  # a record is one short line
            if not line or line.startswith(b"end_header"):
                break
            if line.startswith(prefix):
                try:
                    return placement_from(json_text.loads(line[len(prefix) :]))
                except ValueError:
                    return None
    return None
