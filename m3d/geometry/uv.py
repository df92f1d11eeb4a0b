"""UV unwrapping with xatlas: charts cut from the mesh and packed into one texture square.

xatlas splits vertices along chart seams, so the unwrapped mesh has more vertices than its
source (each with one UV) and the same faces in the same order.

xatlas's defaults are too slow for an interactive export: on a 50k-face isosurface of a coarse
field they take about 48 s on this project's 2-core CPU, nearly all in the iterations that
re-grow charts, and on a 50k-face sphere 17 s, most in growing unlimited charts. Without the
re-growing iterations and with charts of at most 1/64 of the surface, the same meshes take 2.9 s
and 1.7 s, for the same or a slightly smaller share of the texture used (77% and 71%;
bench/export.py, docs/performance.md).
"""

from dataclasses import dataclass

import numpy as np

CHARTS_PER_AREA = 64  # a chart covers at most 1/64 of the surface


@dataclass(frozen=True)
class Unwrapped:
    """The mesh cut along its seams: `source` maps each new vertex to the vertex it copies."""

    source: np.ndarray  # (n,) int64 indices into the input vertices
    faces: np.ndarray  # (m, 3) int64, same faces as the input's
    uv: np.ndarray  # (n, 2) float32 in [0, 1], (0, 0) the texture's bottom-left corner
    utilization: float  # share of the texture square covered by charts


def unwrap(vertices: np.ndarray, faces: np.ndarray, texture_size: int, padding: int = 2):
    """Charts and their packing for a square texture of `texture_size` texels, with
    `padding` texels between charts."""
    import xatlas

    area = float(np.linalg.norm(_cross(vertices, faces), axis=1).sum() / 2)
    charts = xatlas.ChartOptions()
    charts.max_chart_area = area / CHARTS_PER_AREA
    charts.max_iterations = 0
    packing = xatlas.PackOptions()
    packing.resolution = texture_size
    packing.padding = padding
    packing.bilinear = True
    atlas = xatlas.Atlas()
    atlas.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    atlas.generate(charts, packing)
    source, new_faces, uv = atlas[0]
    return Unwrapped(
        source.astype(np.int64),
        new_faces.astype(np.int64),
        uv.astype(np.float32),
        float(atlas.utilization),
    )


def _cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return np.cross(b - a, c - a)
