"""The surface of a field or dmtet checkpoint, with its albedo field: what `m3d export` bakes,
`m3d eval` scores (m3d.stages.scores) and `m3d render` draws (m3d.stages.views).

A field checkpoint's surface is its density isosurface at the extract stage's automatic level; a
dmtet checkpoint's is its marching-tetrahedra mesh, coloured by its volume texture.
"""

import torch

from m3d.errors import InputError
from m3d.fields.dmtet_state import load_mesh_model
from m3d.fields.state import load_field
from m3d.formats.checkpoint import Checkpoint
from m3d.geometry.isosurface import auto_threshold, density_isosurface
from m3d.geometry.mesh import Mesh
from m3d.stages.config import CoarseConfig, ExtractConfig
from m3d.stages.lineage import stage_config


def field_modules(checkpoint: Checkpoint, source: str):
    """The coarse config, geometry (in eval mode) and background of a field checkpoint."""
    cfg = stage_config(checkpoint.manifest, "coarse", CoarseConfig, source)
    geometry, background, _ = load_field(cfg, checkpoint.tensors, source)
    return cfg, geometry.eval(), background


def field_isosurface(checkpoint: Checkpoint, source: str, resolution: int):
    """A field checkpoint's geometry and its density isosurface on a `resolution` grid."""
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


def dmtet_model(checkpoint, source: str):
    """The DMTet mesh model of a `dmtet` checkpoint, built as its lineage's coarse and extract
    records say (m3d.fields.dmtet_state)."""
    coarse = stage_config(checkpoint.manifest, "coarse", CoarseConfig, source)
    extract = stage_config(checkpoint.manifest, "extract", ExtractConfig, source)
    return load_mesh_model(coarse, extract.grid, checkpoint.tensors, source)


def dmtet_surface(checkpoint: Checkpoint, source: str):
    """A dmtet checkpoint's modules and its mesh; an empty mesh is an InputError."""
    model = dmtet_model(checkpoint, source)
    with torch.no_grad():
        surface = model.dmtet.surface()
    if len(surface.faces) == 0:
        raise InputError(f"{source}: the mesh is empty (its SDF has no zero crossing)")
    return model, surface


def checkpoint_surface(checkpoint: Checkpoint, source: str, resolution: int = 64) -> Mesh:
    """A dmtet checkpoint's mesh coloured by its volume texture, or a field checkpoint's
    density isosurface on a `resolution` grid coloured by its albedo field."""
    if checkpoint.manifest.kind == "dmtet":
        model, found = dmtet_surface(checkpoint, source)
        albedo = model.material
    else:
        geometry, found = field_isosurface(checkpoint, source, resolution)
        albedo = geometry.albedo
    return Mesh(found.vertices.detach(), found.faces, albedo=albedo)
