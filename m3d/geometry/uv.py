"""UV unwrapping with xatlas: charts cut from the mesh and packed into one texture square.

xatlas splits vertices along chart seams, so the unwrapped mesh has more vertices than its
source (each with one UV) and the same faces in the same order.

Charts are grown on a smoothed copy of the mesh (Taubin smoothing, which keeps its size), with
the same faces: an extracted surface carries the ripple of its marching grid, and xatlas, which
grows a chart while its faces' normals agree, splits the raw surface into a few large charts
and many tiny ones (a plain cylinder: 62 charts, 51 of them under 20 faces). Smoothed, the same
cylinder gets 13. The UVs are those of the smoothed copy, whose faces differ from the mesh's by
the ripple alone, so texels keep their size on the real surface. The charts are packed twice
and the tighter layout kept; a loose one in a texture of `RETRY_SIZE` or more is tried again
with its charts straightened and packed by their shape (m3d.geometry.charts,
m3d.geometry.packing), then with other chart options (`unwrap`).

xatlas's chart growing costs about the square of the face count (0.3 to 0.6 s at 4k faces, 23 s
at 50k on this project's 2-core CPU), so a mesh of more than `LARGE` faces (a --faces N above
it) is charted for speed instead: charts of at most 1/64 of the surface, no re-growing
iterations; more charts, in a few seconds (bench/export.py, docs/performance.md). `LARGE` sits
above the face counts that `--faces auto` gives the benchmark's bumpiest refined meshes (up to
about 21k), which capped charts would cut into hundreds.
"""

from dataclasses import dataclass

import numpy as np

from m3d.geometry.charts import chart_labels, flattened, signed_areas, straightened, surface_area
from m3d.geometry.packing import pack

SMOOTHING_STEPS = 30  # Taubin smoothing of the copy the charts are grown on
LARGE = 30000  # faces above which charts are capped for speed
CHARTS_PER_AREA = 64  # the cap: a chart covers at most 1/64 of the surface
TARGET = 0.6  # share of the texture a layout should cover; below it, other layouts are tried
PACKINGS = (("area", 0.0), ("extent", 0.5), ("area", 0.5), ("extent", 0.0))  # (order, waste)
PACKING_GRID = 512  # the largest grid charts are packed by shape on (cost grows as its square)
RETRY_SIZE = 256  # smaller textures are not tried again: their padding takes what a packing wins
RETRIES = (  # then chart options of xatlas tried in turn
    {"straightness_weight": 12.0, "max_cost": 1.0},  # straighter chart boundaries
    {"normal_deviation_weight": 4.0},  # flatter charts
)


@dataclass(frozen=True)
class Unwrapped:
    """The mesh cut along its seams: `source` maps each new vertex to the vertex it copies."""

    source: np.ndarray  # (n,) int64 indices into the input vertices
    faces: np.ndarray  # (m, 3) int64, same faces as the input's
    uv: np.ndarray  # (n, 2) float32 in [0, 1], (0, 0) the texture's bottom-left corner
    utilization: float  # share of the texture square the charts cover (`coverage`)


def unwrap(vertices: np.ndarray, faces: np.ndarray, texture_size: int, padding: int = 2):
    """Charts and their packing for a square texture of `texture_size` texels, with
    `padding` texels between charts. Up to `LARGE` faces the charts are packed twice, by
    xatlas's packer at the texture's size and by its brute-force packer on a grid of half the
    size (as fast, and often tighter). While the best layout covers less than `TARGET` of a
    texture of at least `RETRY_SIZE` texels a side, its charts are straightened, flattened
    again and packed by their shape in each of `PACKINGS`, then grown again with each of
    `RETRIES` and packed by the brute-force packer. The layout that covers most is kept."""
    grown = smoothed(vertices, faces).astype(np.float32)
    full, half = (texture_size, padding, False), (texture_size // 2, max(1, padding // 2), True)
    if len(faces) > LARGE:
        capped = {"max_chart_area": surface_area(vertices, faces) / CHARTS_PER_AREA}
        capped["max_iterations"] = 0
        return _layout(grown, faces, capped, full)
    layouts = [_layout(grown, faces, {}, full), _layout(grown, faces, {}, half)]
    tries = _tries(grown, faces, layouts, texture_size, padding, half)
    while texture_size >= RETRY_SIZE and max(layout.utilization for layout in layouts) < TARGET:
        layout = next(tries, None)
        if layout is None:
            break
        layouts.append(layout)
    return max(layouts, key=lambda layout: layout.utilization)


def _tries(
    grown: np.ndarray, faces: np.ndarray, layouts: list, texture_size: int, padding: int, half
):
    """The layouts tried again, one at a time: the charts of the best layout so far
    straightened, flattened again and packed by their shape in each of `PACKINGS` (on a grid of
    half the texture's size, at most `PACKING_GRID`), then xatlas's with each of `RETRIES`
    packed as `half` (resolution, padding, brute force)."""
    best = max(layouts, key=lambda layout: layout.utilization)
    source, cut, uv = flattened(grown, faces, straightened(faces, chart_labels(best.faces)))
    grid = min(texture_size // 2, PACKING_GRID)
    cells = max(1, round(padding * grid / texture_size))
    for order, waste in PACKINGS:
        covered = max(layout.utilization for layout in layouts)  # a looser one is not made
        packed = pack(uv, cut, grid, cells, order, waste, at_least=covered)
        if packed is not None:
            yield Unwrapped(source, cut, packed, coverage(packed, cut))
    for options in RETRIES:
        yield _layout(grown, faces, options, half)


def _layout(grown: np.ndarray, faces: np.ndarray, options: dict, packing: tuple) -> Unwrapped:
    """One xatlas atlas of the mesh with these chart options (over rounder charts than
    xatlas's defaults) and packing (resolution, padding, brute force)."""
    import xatlas

    charts = xatlas.ChartOptions()
    charts.roundness_weight = 0.5  # rounder charts than xatlas's 0.01: fewer ragged ones
    for name, value in options.items():
        setattr(charts, name, value)
    placing = xatlas.PackOptions()
    placing.resolution, placing.padding, placing.bruteForce = packing
    placing.bilinear = True
    atlas = xatlas.Atlas()
    atlas.add_mesh(grown, faces.astype(np.uint32))
    atlas.generate(charts, placing)
    source, new_faces, uv = atlas[0]
    new_faces, uv = new_faces.astype(np.int64), uv.astype(np.float32)
    return Unwrapped(source.astype(np.int64), new_faces, uv, coverage(uv, new_faces))


def smoothed(vertices: np.ndarray, faces: np.ndarray, steps: int = SMOOTHING_STEPS) -> np.ndarray:
    """The vertices after `steps` of Taubin smoothing (pymeshlab), faces unchanged."""
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertices.astype(np.float64), faces.astype(np.int32)))
    meshes.apply_coord_taubin_smoothing(stepsmoothnum=steps)
    return meshes.current_mesh().vertex_matrix()


def chart_count(faces: np.ndarray) -> int:
    """The charts of an unwrapped mesh: its pieces connected through shared vertices (xatlas
    gives every chart vertices of its own)."""
    return int(chart_labels(faces).max()) + 1 if len(faces) else 0


def coverage(uv: np.ndarray, faces: np.ndarray) -> float:
    """The share of the texture square that the UV triangles cover (charts do not overlap)."""
    return float(np.abs(signed_areas(uv.astype(np.float64), faces)).sum())
