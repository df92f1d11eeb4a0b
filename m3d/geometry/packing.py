"""Packing UV charts into the texture square by their shape.

xatlas packs a chart by its outline too, but places charts of ragged or wedge-like outline (a
cone's side, cut into sectors) loosely: 55% to 59% of the square on the benchmark's cones. This
packer turns each chart to any of `TURNS` angles and drops it onto a skyline: the square is
filled from the bottom up, and a chart lands where its lower outline meets what lies below.
Charts are rasterized on a grid (the cells inside their outline and the cells the outline is
drawn through), and a chart being placed is grown by `padding` cells, so that charts end about
that far apart. Of the places and turns it takes the one whose top is lowest, plus `waste` times
the mean depth of the gaps it leaves under itself (in cells); charts go in from the largest (by
area or by extent), and the scale is the largest that fits, found by bisection. Holes under an
overhang are not filled.
"""

import numpy as np

from m3d.geometry.charts import boundary_edges, chart_labels, signed_areas

TURNS = 32  # angles tried for a large chart; a small one (under 2% of the area) tries 4
SMALL = 0.02
BISECTIONS = 6  # steps of the scale search for the share of the square the charts fill
MOST = 0.85  # the largest share it tries


def pack(
    uv: np.ndarray,
    faces: np.ndarray,
    grid: int = 512,
    padding: int = 1,
    order: str = "area",
    waste: float = 0.0,
    at_least: float = 0.3,
) -> np.ndarray | None:
    """(n, 2) float32 UVs in [0, 1] for the charts of `uv` (pieces connected through shared
    vertices, in any common unit), packed into a square of `grid` cells so that they fill more
    than `at_least` of it; None if they fit at no scale the search tries."""
    charts = _charts(uv.astype(np.float64), faces)
    size = {"area": lambda chart: chart.area, "extent": lambda chart: chart.extent}[order]
    ranking = sorted(range(len(charts)), key=lambda i: -size(charts[i]))
    total = sum(chart.area for chart in charts)
    if total <= 0:
        return None
    low, high, best = at_least, MOST, None
    for _ in range(BISECTIONS):
        fill = (low + high) / 2
        scale = np.sqrt(fill * grid * grid / total)
        placed = _drop(charts, ranking, scale, grid, padding, waste, total)
        if placed is None:
            high = fill
        else:
            low, best = fill, (placed, scale)
    if best is None:
        return None
    placed, scale = best
    packed = np.zeros((len(uv), 2))
    for chart, (turn, shift, x, y) in zip(charts, placed, strict=True):
        packed[chart.vertices] = ((chart.points * scale) @ turn.T - shift + [x, y]) / grid
    low_corner, high_corner = packed.min(0), packed.max(0)  # stretched to the square, as xatlas
    margin = padding / grid
    packed = (packed - low_corner) / (high_corner - low_corner) * (1 - 2 * margin) + margin
    return packed.astype(np.float32)


class _Chart:
    """One chart: its vertices, their points, its outline loops, area and largest extent."""

    def __init__(self, vertices: np.ndarray, points: np.ndarray, loops: list, area: float):
        self.vertices, self.points, self.loops, self.area = vertices, points, loops, area
        self.extent = float(np.ptp(points, axis=0).max())


def _charts(uv: np.ndarray, faces: np.ndarray) -> list[_Chart]:
    labels = chart_labels(faces)
    charts = []
    for label in range(int(labels.max()) + 1):
        vertices, local = np.unique(faces[labels == label], return_inverse=True)
        local = local.reshape(-1, 3)
        points = uv[vertices]
        area = float(np.abs(signed_areas(points, local)).sum())
        charts.append(_Chart(vertices, points, [points[loop] for loop in _outline(local)], area))
    return charts


def _outline(faces: np.ndarray) -> list[np.ndarray]:
    """The chart's boundary as closed loops of vertex indices: each edge of one face only in
    exactly one loop, followed whichever way the faces run (where the boundary touches itself
    at a vertex, one loop may pass it twice)."""
    edges = boundary_edges(faces)
    around: dict[int, list[int]] = {}
    for index, (start, end) in enumerate(edges.tolist()):
        around.setdefault(start, []).append(index)
        around.setdefault(end, []).append(index)
    used = np.zeros(len(edges), bool)
    loops = []
    for first in range(len(edges)):
        if used[first]:
            continue
        used[first] = True
        start, at = edges[first].tolist()
        loop = [start]
        while at != start:
            loop.append(at)
            step = next((e for e in around[at] if not used[e]), None)
            if step is None:  # an open chain (a border the faces do not close): ends here
                break
            used[step] = True
            at = int(edges[step, 1] if edges[step, 0] == at else edges[step, 0])
        loops.append(np.array(loop))
    return loops


def _drop(charts, ranking, scale, grid, padding, waste, total):
    """The turn, shift and cell of each chart dropped onto the skyline at this scale, or None
    when one does not fit (`total`: the charts' area)."""
    skyline = np.zeros(grid, np.int64)  # the height filled in each column
    placed: list = [None] * len(charts)
    for index in ranking:
        chart = charts[index]
        turns = TURNS if chart.area >= SMALL * total else 4
        best = None
        for k in range(turns):
            turn = _rotation(2 * np.pi * k / turns)
            mask, shift = _mask([(loop * scale) @ turn.T for loop in chart.loops])
            drop = _lowest(skyline, mask, padding, waste)
            if drop is not None and (best is None or drop[0] < best[0]):
                best = (*drop, turn, shift, mask)
        if best is None:
            return None
        _, x, y, turn, shift, mask = best
        filled = mask.any(0)
        top = np.where(filled, y + mask.shape[0] - mask[::-1].argmax(0), 0)
        span = slice(x, x + mask.shape[1])
        skyline[span] = np.maximum(skyline[span], top)
        placed[index] = (turn, shift, x, y)
    return placed


def _lowest(skyline: np.ndarray, mask: np.ndarray, padding: int, waste: float):
    """(score, x, y): where the chart of this mask, grown by `padding`, rests lowest on the
    skyline by the packer's score; None where it fits nowhere."""
    grown = _grown(mask, padding)
    height, width = grown.shape
    if width > len(skyline) or height > len(skyline):
        return None
    filled = grown.any(0)
    bottom = grown.argmax(0)
    below = np.lib.stride_tricks.sliding_window_view(skyline, width)
    rest = np.where(filled, below - bottom, np.iinfo(np.int64).min).max(1).clip(0)
    gaps = np.where(filled, rest[:, None] + bottom - below, 0).sum(1) / filled.sum()
    top = rest + height - grown[::-1].argmax(0)[filled].min()
    score = np.where(top <= len(skyline), top + waste * gaps, np.inf)
    x = int(np.argmin(score))
    if not np.isfinite(score[x]):
        return None
    return float(score[x]), x + padding, int(rest[x]) + padding  # the cell of the mask's corner


def _rotation(angle: float) -> np.ndarray:
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


def _mask(loops: list[np.ndarray]):
    """The cells the loops' polygons touch (rows are y), cropped to them, and the shift that
    takes a point to its cell coordinates."""
    from PIL import Image, ImageDraw

    points = np.concatenate(loops)
    low = points.min(0) - 1.0
    width, height = (np.ceil(points.max(0) - low).astype(int) + 2).tolist()
    image = Image.new("1", (width, height), 0)
    draw = ImageDraw.Draw(image)
    for loop in loops:
        corners = [tuple(p) for p in (loop - low).tolist()]
        if len(corners) >= 3:
            draw.polygon(corners, fill=1)
        draw.line(corners + corners[:1], fill=1)  # the cells the outline crosses, too
    mask = np.array(image, bool)
    rows, columns = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    mask = mask[rows[0] : rows[-1] + 1, columns[0] : columns[-1] + 1]
    return mask, low + [columns[0], rows[0]]


def _grown(mask: np.ndarray, padding: int) -> np.ndarray:
    """The mask with every cell within `padding` cells of it (rows, columns and diagonals)."""
    height, width = mask.shape[0] + 2 * padding, mask.shape[1] + 2 * padding
    padded = np.pad(mask, 2 * padding)
    grown = np.zeros((height, width), bool)
    for dy in range(2 * padding + 1):
        for dx in range(2 * padding + 1):
            grown |= padded[dy : dy + height, dx : dx + width]
    return grown
