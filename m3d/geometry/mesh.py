"""The one mesh type that geometry, stages, world and render hand each other.

A `Mesh` is torch tensors in m3d's world frame (docs/conventions.md): vertices (V, 3) float
(float32, or float64 where the export stage hands it to pymeshlab), faces (F, 3) int64 with
outward-facing triangles. Its colour, where it has one, is either per-vertex (`vertex_colors`) or
a function from surface points to colours (`albedo`: a texture field, queried where it is
needed). Files have their own type, `m3d.formats.mesh_export.ExportMesh` (numpy, with UVs and a
texture image), since `m3d.formats` sits below this package.
"""

from collections.abc import Callable
from dataclasses import dataclass

from jaxtyping import Float, Int
from torch import Tensor


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh, with its albedo (sRGB in [0, 1]) if it has one."""

    vertices: Float[Tensor, "V 3"]
    faces: Int[Tensor, "F 3"]
    vertex_colors: Float[Tensor, "V 3"] | None = None
    albedo: Callable[[Tensor], Tensor] | None = None
    """(k, 3) points -> (k, 3) colours in [0, 1]: a texture field."""
    single_surface: bool = False
    """One level set (an extracted isosurface): no inner faces."""
    edges: Int[Tensor, "V 2"] | None = None
    """Marching tetrahedra's output only: the grid edge each vertex lies on (texture lookups)."""
