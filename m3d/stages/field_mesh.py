"""A field checkpoint as a surface mesh with its albedo field (for `m3d eval`, later export)."""

import torch

from m3d.fields.state import load_field
from m3d.geometry.isosurface import auto_threshold, density_isosurface
from m3d.stages.config import CoarseConfig, config_from_dict
from m3d.world.evaluate import SurfaceMesh


def field_surface_mesh(
    checkpoint, source: str, resolution: int = 64, faces_max: int = 20000
) -> SurfaceMesh:
    record = next(r for r in reversed(checkpoint.manifest.lineage) if r.stage == "coarse")
    cfg = config_from_dict(CoarseConfig, record.config, source)
    geometry, _, _ = load_field(cfg, checkpoint.tensors, source)
    geometry.eval()
    # The world's objects fit in radius 0.8; the field's bounding sphere has radius 2.
    found = density_isosurface(
        geometry.density,
        cfg.bound_radius,
        resolution=resolution,
        auto_level=auto_threshold(cfg.samples_per_ray),
    )

    @torch.no_grad()
    def albedo(points: torch.Tensor) -> torch.Tensor:
        return torch.cat([geometry.albedo(p.float()) for p in points.split(2**16)]).to(points)

    vertices, faces = _simplify(found.surface.vertices.detach(), found.surface.faces, faces_max)
    return SurfaceMesh(vertices, faces, None, albedo, single_surface=True)


def _simplify(vertices: torch.Tensor, faces: torch.Tensor, target: int):
    """At most `target` faces (fast-simplification's quadric decimation), for quick scoring."""
    if len(faces) <= target:
        return vertices, faces
    import fast_simplification

    reduction = 1 - target / len(faces)
    v, f = fast_simplification.simplify(vertices.numpy(), faces.numpy().astype("int64"), reduction)
    return torch.from_numpy(v).float(), torch.from_numpy(f).long()


def dmtet_surface_mesh(checkpoint, source: str, faces_max: int = 20000) -> SurfaceMesh:
    """The mesh of a `dmtet` checkpoint (marching tetrahedra), coloured by its volume texture."""
    from m3d.stages.mesh_state import load_mesh_model

    model = load_mesh_model(checkpoint.manifest, checkpoint.tensors, source)
    with torch.no_grad():
        surface = model.dmtet.surface()
    if len(surface.faces) == 0:
        from m3d.errors import InputError

        raise InputError(f"{source}: the mesh is empty (its SDF has no zero crossing)")

    @torch.no_grad()
    def albedo(points: torch.Tensor) -> torch.Tensor:
        return torch.cat([model.material(p.float()) for p in points.split(2**16)]).to(points)

    vertices, faces = _simplify(surface.vertices.detach(), surface.faces, faces_max)
    return SurfaceMesh(vertices, faces, None, albedo, single_surface=True)
