"""The objects of the builtin world: five primitives and six composites built from parts.

Every object is a canonical mesh in m3d's world frame (+Z up, front facing +X, centred at the
origin, within radius 0.8) made of closed, outward-oriented part meshes; each face knows its part,
so colours can be given per part. Objects with a front say where their distinctive feature is
(the mug's handle, the house's door, the snowman's nose) and which mirror image of it would be
the wrong one.
"""

import math
from dataclasses import dataclass, field
from functools import cache
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import trimesh


@dataclass(frozen=True)
class Part:
    """A primitive mesh placed in the object: scaled, then rotated, then moved."""

    name: str
    shape: str  # box, sphere, cylinder, cone, pyramid, torus
    size: tuple[float, ...]
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # degrees about x, then y, then z
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Front:
    """Where an object's distinctive front feature is, and the mirror that would be wrong.

    `part` names the feature; `mirror` is the axis (0 = x, 1 = y) whose reflection moves it to the
    wrong side (the Janus failure puts it on both).
    """

    part: str
    mirror: int


@dataclass(frozen=True)
class ObjectSpec:
    """A world object: its parts, default part colours, main part and front (if any)."""

    name: str
    parts: tuple[Part, ...]
    colors: dict[str, str] = field(default_factory=dict)
    front: Front | None = None

    @property
    def main(self) -> str:
        return self.parts[0].name

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(p.name for p in self.parts))


def _primitive(name: str, shape: str, size: tuple[float, ...], **kw) -> ObjectSpec:
    return ObjectSpec(name, (Part("body", shape, size, **kw),), {"body": "white"})


OBJECTS: dict[str, ObjectSpec] = {
    "cube": _primitive("cube", "box", (0.9, 0.9, 0.9)),
    "sphere": _primitive("sphere", "sphere", (0.6,)),
    "cylinder": _primitive("cylinder", "cylinder", (0.45, 1.0)),
    "cone": _primitive("cone", "cone", (0.5, 1.1), offset=(0.0, 0.0, -0.55)),
    "torus": _primitive("torus", "torus", (0.45, 0.18)),
    "mushroom": ObjectSpec(
        "mushroom",
        (
            Part("cap", "sphere", (0.45,), offset=(0.0, 0.0, 0.1), scale=(1.0, 1.0, 0.55)),
            Part("stem", "cylinder", (0.14, 0.6), offset=(0.0, 0.0, -0.2)),
        ),
        {"cap": "red", "stem": "white"},
    ),
    "snowman": ObjectSpec(
        "snowman",
        (
            Part("body", "sphere", (0.3,), offset=(0.0, 0.0, -0.32)),
            Part("body", "sphere", (0.22,), offset=(0.0, 0.0, 0.12)),
            Part("body", "sphere", (0.15,), offset=(0.0, 0.0, 0.43)),
            Part("nose", "cone", (0.04, 0.17), offset=(0.13, 0.0, 0.43), rotation=(0.0, 90.0, 0.0)),
        ),
        {"body": "white", "nose": "orange"},
        Front("nose", 0),
    ),
    "table": ObjectSpec(
        "table",
        (
            Part("top", "box", (1.1, 0.8, 0.08), offset=(0.0, 0.0, 0.2)),
            *(
                Part("legs", "box", (0.08, 0.08, 0.62), offset=(sx * 0.47, sy * 0.32, -0.12))
                for sx in (-1, 1)
                for sy in (-1, 1)
            ),
        ),
        {"top": "brown", "legs": "brown"},
    ),
    "mug": ObjectSpec(
        "mug",
        (
            Part("body", "cylinder", (0.3, 0.7)),
            Part(
                "handle", "torus", (0.17, 0.05), offset=(0.0, 0.3, 0.0), rotation=(0.0, 90.0, 0.0)
            ),
        ),
        {"body": "white", "handle": "white"},
        Front("handle", 1),
    ),
    "house": ObjectSpec(
        "house",
        (
            Part("walls", "box", (0.8, 0.8, 0.6), offset=(0.0, 0.0, -0.2)),
            Part("roof", "pyramid", (0.64, 0.44), offset=(0.0, 0.0, 0.08)),  # over the wall tops
            Part("door", "box", (0.06, 0.2, 0.34), offset=(0.41, 0.0, -0.33)),
        ),
        {"walls": "white", "roof": "red", "door": "brown"},
        Front("door", 0),
    ),
    "tree": ObjectSpec(
        "tree",
        (
            Part("trunk", "cylinder", (0.09, 0.4), offset=(0.0, 0.0, -0.4)),
            Part("leaves", "cone", (0.42, 0.85), offset=(0.0, 0.0, -0.28)),
        ),
        {"trunk": "brown", "leaves": "green"},
    ),
}
PRIMITIVES = ("cube", "sphere", "cylinder", "cone", "torus")


@dataclass(frozen=True)
class ObjectMesh:
    """Vertices (V, 3) float32, faces (F, 3) int64, per-face part index (F,), part names."""

    vertices: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    parts: tuple[str, ...]


@cache
def object_mesh(name: str) -> ObjectMesh:
    """The canonical mesh of a world object (cached)."""
    spec = OBJECTS[name]
    names = spec.part_names
    vertices, faces, face_part, count = [], [], [], 0
    for part in spec.parts:
        mesh = _part_mesh(part)
        vertices.append(mesh.vertices)
        faces.append(mesh.faces + count)
        face_part.append(np.full(len(mesh.faces), names.index(part.name)))
        count += len(mesh.vertices)
    return ObjectMesh(
        np.concatenate(vertices).astype(np.float32),
        np.concatenate(faces).astype(np.int64),
        np.concatenate(face_part).astype(np.int64),
        names,
    )


def _part_mesh(part: Part) -> "trimesh.Trimesh":
    import trimesh.creation  # only where a world object is built: a prompt is parsed without it

    s = part.size
    if part.shape == "box":
        mesh = trimesh.creation.box(s)
    elif part.shape == "sphere":
        mesh = trimesh.creation.icosphere(3, s[0])
    elif part.shape == "cylinder":
        mesh = trimesh.creation.cylinder(s[0], s[1], sections=48)
    elif part.shape in ("cone", "pyramid"):
        mesh = trimesh.creation.cone(s[0], s[1], sections=48 if part.shape == "cone" else 4)
        if part.shape == "pyramid":  # square base aligned with the axes
            mesh.apply_transform(_rotation((0.0, 0.0, 45.0)))
    elif part.shape == "torus":
        mesh = trimesh.creation.torus(s[0], s[1], major_sections=48, minor_sections=16)
    else:
        raise ValueError(f"unknown part shape {part.shape!r}")
    mesh.apply_scale(part.scale) if part.scale != (1.0, 1.0, 1.0) else None
    mesh.apply_transform(_rotation(part.rotation))
    mesh.apply_translation(part.offset)
    if mesh.volume < 0:  # a mirroring scale would turn it inside out
        mesh.invert()
    return mesh


def _rotation(degrees: tuple[float, float, float]) -> np.ndarray:
    import trimesh.transformations

    x, y, z = (math.radians(d) for d in degrees)
    rx = trimesh.transformations.rotation_matrix(x, (1, 0, 0))
    ry = trimesh.transformations.rotation_matrix(y, (0, 1, 0))
    rz = trimesh.transformations.rotation_matrix(z, (0, 0, 1))
    return rz @ ry @ rx
