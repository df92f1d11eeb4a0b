"""Run inside Blender: import each file with Blender's default importer and say what it shows.

    blender -b --factory-startup --python tests/viewers/blender_import.py -- FILE...

For each file, one JSON line: the bounds of the imported objects in Blender's world (+Z up, its
front view looking along +Y), the horizontal direction the figure's nose points to (of the four
horizontal directions, the one whose outermost vertices span 0.2 in height) and of its ear (0.4
tall, on its right as seen from the front), and how the material
gets its base colour (an image texture, a colour attribute, or a plain value) and its metallic
value. tests/viewers/check.py writes the files and reads these lines.
"""

import json
import sys

import bpy
import numpy
from mathutils import Vector

if "bool" not in numpy.__dict__:  # Blender 3.4's glTF importer uses an alias numpy 1.24 removed
    numpy.bool = bool


def import_file(path: str) -> None:
    suffix = path.lower().rsplit(".", 1)[-1]
    if suffix in ("glb", "gltf"):
        bpy.ops.import_scene.gltf(filepath=path)
    elif suffix == "obj":
        bpy.ops.wm.obj_import(filepath=path)
    elif suffix == "ply":
        bpy.ops.import_mesh.ply(filepath=path)
    else:
        raise SystemExit(f"{path}: no importer")


def base_colour(material) -> dict:
    if material is None or not material.use_nodes:
        return {"source": "none", "metallic": None}
    bsdf = next((n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is None:
        return {"source": "no principled BSDF", "metallic": None}
    socket = bsdf.inputs["Base Color"]
    source = "value"
    if socket.is_linked:
        node = socket.links[0].from_node
        while node.type not in ("TEX_IMAGE", "VERTEX_COLOR", "ATTRIBUTE") and any(
            i.is_linked for i in node.inputs
        ):
            node = next(i for i in node.inputs if i.is_linked).links[0].from_node
        source = {"TEX_IMAGE": "image", "VERTEX_COLOR": "attribute", "ATTRIBUTE": "attribute"}.get(
            node.type, node.type
        )
    return {"source": source, "metallic": round(bsdf.inputs["Metallic"].default_value, 3)}


def describe(path: str) -> dict:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    import_file(path)
    objects = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    points = [o.matrix_world @ v.co for o in objects for v in o.data.vertices]
    low = Vector([min(p[a] for p in points) for a in range(3)])
    high = Vector([max(p[a] for p in points) for a in range(3)])

    def height_at(axis: int, sign: int) -> float:
        end = high[axis] if sign > 0 else low[axis]
        tip = [p.z for p in points if abs(p[axis] - end) < 1e-4]
        return max(tip) - min(tip)

    heights = {("+" if s > 0 else "-") + "XY"[a]: height_at(a, s) for a in (0, 1) for s in (1, -1)}
    nose = min(heights, key=lambda side: abs(heights[side] - 0.2))
    ear = min(heights, key=lambda side: abs(heights[side] - 0.4))
    obj = objects[0]
    material = obj.active_material
    has_colours = bool(getattr(obj.data, "color_attributes", None)) and len(
        obj.data.color_attributes
    )
    return {
        "file": path.rsplit("/", 1)[-1],
        "objects": [o.name for o in objects],
        "material": None if material is None else material.name,
        "low": [round(v, 4) for v in low],
        "high": [round(v, 4) for v in high],
        "nose": nose,
        "ear": ear,
        "color_attributes": bool(has_colours),
        **base_colour(material),
    }


for file in sys.argv[sys.argv.index("--") + 1 :]:
    print("M3D " + json.dumps(describe(file)), flush=True)
