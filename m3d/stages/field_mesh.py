"""The surface of a field or dmtet checkpoint, with its albedo field: what `m3d eval`, `m3d export`
and `m3d render` look at.

A field checkpoint's surface is its density isosurface at the extract stage's automatic level; a
dmtet checkpoint's is its marching-tetrahedra mesh, coloured by its volume texture. `m3d render`
draws a field itself (volume-rendered) and a dmtet checkpoint's mesh (`checkpoint_viewable`);
`m3d eval` scores the surface of a checkpoint or mesh file (`file_surface`).
"""

from pathlib import Path

import torch

from m3d.errors import InputError
from m3d.geometry.mesh import Mesh
from m3d.render.turntable import Viewable


def field_modules(checkpoint, source: str):
    """The coarse config, geometry (in eval mode) and background of a field checkpoint."""
    from m3d.fields.state import load_field
    from m3d.stages.config import CoarseConfig
    from m3d.stages.mesh_state import stage_config

    cfg = stage_config(checkpoint.manifest, "coarse", CoarseConfig, source)
    geometry, background, _ = load_field(cfg, checkpoint.tensors, source)
    return cfg, geometry.eval(), background


def field_isosurface(checkpoint, source: str, resolution: int):
    """A field checkpoint's geometry and its density isosurface on a `resolution` grid."""
    from m3d.geometry.isosurface import auto_threshold, density_isosurface

    cfg, geometry, _ = field_modules(checkpoint, source)
    try:
        found = density_isosurface(
            geometry.density,
            cfg.bound_radius,
            resolution=resolution,
            auto_level=auto_threshold(cfg.samples_per_ray),
        )
    except InputError as error:
        raise InputError(f"{source}: {error}") from None
    return geometry, found.surface


def dmtet_surface(checkpoint, source: str):
    """A dmtet checkpoint's modules and its mesh; an empty mesh is an InputError."""
    from m3d.stages.mesh_state import load_mesh_model

    model = load_mesh_model(checkpoint.manifest, checkpoint.tensors, source)
    with torch.no_grad():
        surface = model.dmtet.surface()
    if len(surface.faces) == 0:
        raise InputError(f"{source}: the mesh is empty (its SDF has no zero crossing)")
    return model, surface


def checkpoint_viewable(checkpoint, source: str, background=None) -> Viewable:
    """A field checkpoint (volume-rendered) or a dmtet checkpoint (its mesh, rasterized,
    coloured by its volume texture), ready to draw over `background` (directions to colours;
    None: the checkpoint's environment map)."""
    if checkpoint.manifest.kind == "dmtet":
        from m3d.render.turntable import mesh_viewable

        model, surface = dmtet_surface(checkpoint, source)
        behind = model.background if background is None else background
        return mesh_viewable(surface.vertices, surface.faces, model.material, behind)
    from m3d.render.turntable import field_viewable

    cfg, geometry, environment = field_modules(checkpoint, source)
    return field_viewable(geometry, environment if background is None else background, cfg)


def file_surface(path: str) -> Mesh:
    """What `m3d eval` scores in the file at `path`: a mesh file's triangles and vertex colours
    (by its extension), or else a checkpoint's (`scored_surface`); a file that is neither gets
    the checkpoint reader's message."""
    from m3d.errors import NotACheckpointError
    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.formats.meshes import MESH_SUFFIXES, read_mesh

    if Path(path).suffix.lower() in MESH_SUFFIXES:
        data = read_mesh(path)
        colors = data.vertex_colors
        return Mesh(
            torch.from_numpy(data.vertices),
            torch.from_numpy(data.faces),
            None if colors is None else torch.from_numpy(colors),
        )
    try:
        checkpoint = read_checkpoint_file(path)
    except NotACheckpointError as error:
        raise NotACheckpointError(
            f"{error}; it is not a mesh file m3d reads either (use {', '.join(MESH_SUFFIXES)})"
        ) from None
    return scored_surface(checkpoint, path)


def scored_surface(checkpoint, source: str) -> Mesh:
    """What `m3d eval` scores of a field or dmtet checkpoint: its surface (`checkpoint_surface`),
    decimated by `scored_mesh`; its lineage's configs are checked first."""
    from m3d.stages.lineage import check_lineage

    if checkpoint.kind not in ("field", "dmtet"):
        raise InputError(
            f"{source}: is a {checkpoint.kind} checkpoint; m3d eval scores field and dmtet "
            "checkpoints and mesh files"
        )
    sizes = {name: tensor.numel() for name, tensor in checkpoint.tensors.items()}
    check_lineage(checkpoint.manifest, source, sizes)
    return scored_mesh(checkpoint_surface(checkpoint, source))


def checkpoint_surface(checkpoint, source: str, resolution: int = 64) -> Mesh:
    """A dmtet checkpoint's mesh coloured by its volume texture, or a field checkpoint's
    density isosurface on a `resolution` grid coloured by its albedo field."""
    if checkpoint.manifest.kind == "dmtet":
        model, found = dmtet_surface(checkpoint, source)
        albedo = model.material
    else:
        geometry, found = field_isosurface(checkpoint, source, resolution)
        albedo = geometry.albedo
    return Mesh(found.vertices.detach(), found.faces, albedo=albedo)


def scored_mesh(surface: Mesh, faces_max: int = 20000) -> Mesh:
    """What m3d eval scores of a checkpoint's surface: at most `faces_max` faces (quadric
    decimation, for quick scoring), one level set."""
    from m3d.geometry.cleanup import quadric_decimation

    @torch.no_grad()
    def albedo(points: torch.Tensor) -> torch.Tensor:
        return torch.cat([surface.albedo(p.float()) for p in points.split(2**16)]).to(points)

    vertices, faces = surface.vertices.detach(), surface.faces
    if len(faces) > faces_max:
        v, f = quadric_decimation(vertices.numpy(), faces.numpy(), faces_max)
        vertices, faces = torch.from_numpy(v).float(), torch.from_numpy(f).long()
    return Mesh(vertices, faces, None, albedo, single_surface=True)
