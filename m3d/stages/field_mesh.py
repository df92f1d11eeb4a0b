"""The surface of a field or dmtet checkpoint, with its albedo field: what `m3d eval`, `m3d export`
and `m3d render` look at.

A field checkpoint's surface is its density isosurface at the extract stage's automatic level; a
dmtet checkpoint's is its marching-tetrahedra mesh, coloured by its volume texture.
"""

import torch

from m3d.errors import InputError
from m3d.world.evaluate import SurfaceMesh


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


def field_surface_mesh(
    checkpoint, source: str, resolution: int = 64, faces_max: int = 20000
) -> SurfaceMesh:
    geometry, surface = field_isosurface(checkpoint, source, resolution)
    return _scored_mesh(surface, geometry.albedo, faces_max)


def dmtet_surface_mesh(checkpoint, source: str, faces_max: int = 20000) -> SurfaceMesh:
    model, surface = dmtet_surface(checkpoint, source)
    return _scored_mesh(surface, model.material, faces_max)


def _scored_mesh(surface, albedo_field, faces_max: int) -> SurfaceMesh:
    """At most `faces_max` faces (quadric decimation, for quick scoring), one level set."""
    from m3d.geometry.cleanup import quadric_decimation

    @torch.no_grad()
    def albedo(points: torch.Tensor) -> torch.Tensor:
        return torch.cat([albedo_field(p.float()) for p in points.split(2**16)]).to(points)

    vertices, faces = surface.vertices.detach(), surface.faces
    if len(faces) > faces_max:
        v, f = quadric_decimation(vertices.numpy(), faces.numpy(), faces_max)
        vertices, faces = torch.from_numpy(v).float(), torch.from_numpy(f).long()
    return SurfaceMesh(vertices, faces, None, albedo, single_surface=True)
