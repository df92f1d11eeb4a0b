"""The export stage: a field or dmtet checkpoint to a cleaned, decimated, UV-textured mesh.

1. surface: a dmtet checkpoint's marching-tetrahedra mesh, or a field's density isosurface on a
   grid of `resolution` cells at the extract stage's automatic level;
2. cleanup with pymeshlab (m3d.geometry.cleanup);
3. decimation with fast-simplification: to the fewest faces within `max_error` of the surface
   (`faces` auto), or to about `faces`;
4. UV unwrapping with xatlas (m3d.geometry.uv);
5. albedo baking: each texel's 3D point is looked up in the texture field, and the texels
   between charts are filled from their neighbours (m3d.render.bake).
The result is an `ExportMesh` that m3d.formats.mesh_export writes as .glb, .gltf, .obj, .ply,
.usda, .usdc or .usdz,
named after the prompt unless given a name, with the placement `origin` asks for.

`run` is the stage: what `m3d export` calls; it returns the files to write, by name.
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from m3d.errors import InputError
from m3d.formats.mesh_export import Asset, ExportMesh, exporter_for, slug, texture_name
from m3d.geometry.cleanup import clean, decimate, decimate_within
from m3d.geometry.mesh import Mesh
from m3d.geometry.mesh_ops import vertex_normals
from m3d.geometry.uv import chart_count, coverage, unwrap
from m3d.render.bake import bake
from m3d.stages.collapse import refuse_collapsed
from m3d.stages.config import ExportConfig, check
from m3d.stages.progress import Progress, ProgressEvent
from m3d.stages.surfaces import checkpoint_surface

STEPS = ("surface", "cleanup", "decimation", "unwrap", "bake")


def run(
    checkpoint,
    cfg: ExportConfig,
    *,
    target: str,
    progress: Progress | None = None,
    source: str = "<stdin>",
    name: str | None = None,
) -> tuple[dict[str, bytes], ExportMesh]:
    """The files (name: bytes, the main file first) of the mesh file `target` (its extension
    picks the format) for a field or dmtet checkpoint, and the mesh they hold. `name` names the
    scene objects (default: a slug of the prompt)."""
    exporter = exporter_for(target)
    cfg = resolved(cfg, target)
    check_name(name)
    mesh = export(checkpoint, source, cfg, progress)
    prompt = checkpoint.manifest.prompt
    asset = Asset(name or slug(prompt), prompt, cfg.origin, cfg.embed)
    return exporter(mesh, Path(target).stem, asset), mesh


def resolved(cfg: ExportConfig, target: str) -> ExportConfig:
    """`cfg` checked against the format of `target` (a .ply carries colour per vertex)."""
    check(cfg)
    suffix = Path(target).suffix.lower()
    if not cfg.texture and cfg.vertex_colors:
        raise InputError("--no-texture and --vertex-colors: choose one")
    if cfg.texture_format == "exr" and suffix != ".obj":
        raise InputError(f"--texture-format exr: {suffix} files take PNG textures; use .obj")
    if cfg.embed and suffix != ".gltf":
        hint = f"a {suffix} is one file already" if suffix in (".glb", ".usdz") else "use .gltf"
        raise InputError(f"--embed is for .gltf files, not {suffix}; {hint}")
    if suffix == ".ply" and cfg.texture:
        cfg = replace(cfg, vertex_colors=True)  # PLY has no texture maps
    return cfg


def check_name(name: str | None) -> None:
    """A name for the file's scene objects: printable, on one line (OBJ and MTL are lines)."""
    if name is not None and (not name.strip() or not name.isprintable()):
        raise InputError(f"--name {name!r}: give a name of printable characters on one line")


def file_names(cfg: ExportConfig, target: str) -> list[str]:
    """The names of the files `run` gives for `target`: OUT.obj has OUT.mtl and its texture
    (`texture_name`: OUT_obj_albedo.png) beside it, unless it has no texture; OUT.gltf has
    OUT.bin, and its texture when textured, unless --embed; OUT.usda and OUT.usdc have their
    texture when textured."""
    cfg, path = resolved(cfg, target), Path(target)
    suffix = path.suffix.lower()
    texture = [texture_name(path.stem, suffix, cfg.texture_format)]
    if not cfg.texture or cfg.vertex_colors:
        texture = []
    if suffix == ".obj" and texture:
        return [path.name, f"{path.stem}.mtl", *texture]
    if suffix == ".gltf" and not cfg.embed:
        return [path.name, f"{path.stem}.bin", *texture]
    if suffix in (".usda", ".usdc"):
        return [path.name, *texture]
    return [path.name]


def export(checkpoint, source: str, cfg: ExportConfig, progress: Progress | None = None):
    """The `ExportMesh` of a field or dmtet checkpoint; steps are reported as progress."""

    def report(step: str) -> None:
        if progress is not None:
            progress(ProgressEvent(STEPS.index(step) + 1, len(STEPS), metrics={}))

    refuse_collapsed(checkpoint, source, "export")
    surface = source_surface(checkpoint, source, cfg.resolution)
    report("surface")
    vertices, faces = clean(surface.vertices, surface.faces, cfg.min_component)
    if len(faces) == 0:
        raise InputError(f"{source}: nothing is left of the surface after removing specks")
    report("cleanup")
    if cfg.faces == "auto":
        vertices, faces = decimate_within(vertices, faces, cfg.max_error, cfg.face_budget)
    elif int(cfg.faces):
        vertices, faces = decimate(vertices, faces, int(cfg.faces))
    report("decimation")
    return textured(vertices, faces, surface.albedo, cfg, report)


def textured(vertices, faces, albedo, cfg: ExportConfig, report=lambda step: None) -> ExportMesh:
    """Steps 4 and 5 for a cleaned mesh: UVs and baked texture, or vertex colours, or neither."""
    normals = _vertex_normals(vertices, faces)
    if cfg.vertex_colors or not cfg.texture:
        colors = _query(albedo, vertices) if cfg.vertex_colors else None
        for step in ("unwrap", "bake"):
            report(step)
        return ExportMesh(vertices.astype(np.float32), faces, vertex_colors=colors, normals=normals)
    cut = unwrap(vertices, faces, cfg.texture_size)
    report("unwrap")
    positions = torch.from_numpy(vertices[cut.source]).float()
    baked = bake(
        positions, torch.from_numpy(cut.faces), torch.from_numpy(cut.uv), albedo, cfg.texture_size
    )
    report("bake")
    return ExportMesh(
        positions.numpy(),
        cut.faces,
        uv=cut.uv,
        texture=baked.texture.numpy(),
        normals=normals[cut.source],
        texture_format=cfg.texture_format,
    )


def summary(mesh: ExportMesh) -> str:
    """Faces, vertices and, when textured, the texture and how its charts use it."""
    text = f"{len(mesh.faces)} faces, {len(mesh.vertices)} vertices"
    if mesh.texture is None:
        return text
    height, width = mesh.texture.shape[:2]
    return (
        f"{text}, {width}x{height} texture, {chart_count(mesh.faces)} UV charts covering "
        f"{coverage(mesh.uv, mesh.faces):.0%} of it"
    )


def source_surface(checkpoint, source: str, resolution: int) -> Mesh:
    """Step 1: the checkpoint's surface (float64 vertices, for cleanup) and its albedo field."""
    found = checkpoint_surface(checkpoint, source, resolution)
    return Mesh(found.vertices.double(), found.faces.long(), albedo=found.albedo)


def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    normals = vertex_normals(torch.from_numpy(vertices).float(), torch.from_numpy(faces))
    return normals.numpy()


@torch.no_grad()
def _query(albedo, vertices: np.ndarray, chunk: int = 2**16) -> np.ndarray:
    points = torch.from_numpy(vertices).float()
    colors = torch.cat([albedo(p).float() for p in points.split(chunk)])
    return colors.clamp(0, 1).numpy()
