"""Packing UV charts into the texture square by their shape.

xatlas packs a chart by its outline too, but places charts of ragged or wedge-like outline (a
cone's side, cut into sectors) loosely: 55% to 59% of the square on the benchmark's cones. This
packer turns each chart to any of `TURNS` angles and drops it onto a skyline: the square is
filled from the bottom up, and a chart lands where its lower outline meets what lies below
(rasterized on a grid, conservatively, with `padding` cells between charts). Of the places and
turns it takes the one whose top is lowest, counting the gaps it leaves under it at `waste`
cells of height per cell of gap; charts go in from the largest (by area or by extent), and the
scale is the largest that fits, found by bisection. Holes under an overhang are not filled.
"""

import numpy as np

from m3d.geometry.charts import chart_labels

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
    extent = {"area": lambda c: c.area, "extent": lambda c: c.extent}[order]
    order_ = sorted(range(len(charts)), key=lambda i: -extent(charts[i]))
    total = sum(chart.area for chart in charts)
    low, high, best = at_least, MOST, None
    for _ in range(BISECTIONS):
        fill = (low + high) / 2
        scale = np.sqrt(fill * grid * grid / total)
        placed = _drop(charts, order_, scale, grid, padding, waste, total)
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
        own = faces[labels == label]
        vertices, local = np.unique(own, return_inverse=True)
        local = local.reshape(-1, 3)
        points = uv[vertices]
        a, b, c = (points[local[:, k]] for k in range(3))
        area = float(
            np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]).sum() / 2
        )
        loops = [points[loop] for loop in _outline(local)]
        charts.append(_Chart(vertices, points, loops, area))
    return charts


def _outline(faces: np.ndarray) -> list[np.ndarray]:
    """The chart's boundary as closed loops of vertex indices: every edge of one face only, each
    in exactly one loop (a vertex where the boundary touches itself starts or ends several)."""
    edges = np.concatenate([faces[:, [k, (k + 1) % 3]] for k in range(3)])
    _, group, count = np.unique(np.sort(edges, 1), axis=0, return_inverse=True, return_counts=True)
    border = edges[count[group.reshape(-1)] == 1]
    leaving: dict[int, list[int]] = {}
    for start, end in border.tolist():
        leaving.setdefault(start, []).append(end)
    loops = []
    for first in list(leaving):
        while leaving.get(first):
            loop, at = [first], leaving[first].pop()
            while at != first and leaving.get(at):
                loop.append(at)
                at = leaving[at].pop()
            loops.append(np.array(loop))
    return loops


def _drop(charts, order, scale, grid, padding, waste, total):
    """The turn, shift and cell of each chart dropped onto the skyline at this scale, or None
    when one does not fit."""
    skyline = np.zeros(grid, np.int64)
    placed: list = [None] * len(charts)
    for index in order:
        chart, best = charts[index], None
        turns = TURNS if chart.area >= SMALL * total else 4
        for k in range(turns):
            turn = _rotation(2 * np.pi * k / turns)
            mask, shift = _mask([(loop * scale) @ turn.T for loop in chart.loops], padding)
            height, width = mask.shape
            if width > grid or height > grid:
                continue
            filled = mask.any(0)
            bottom = np.where(filled, mask.argmax(0), height)
            top = np.where(filled, height - mask[::-1].argmax(0), 0)
            below = np.lib.stride_tricks.sliding_window_view(skyline, width)
            y = (below - bottom).max(1).clip(0)  # lowest place at each x
            gaps = np.where(filled, y[:, None] + bottom - below, 0).sum(1)
            score = y + top.max() + waste * gaps / filled.sum()
            score[y + top.max() > grid] = np.inf
            x = int(np.argmin(score))
            if np.isfinite(score[x]) and (best is None or score[x] < best[0]):
                best = (score[x], x, int(y[x]), turn, shift, top)
        if best is None:
            return None
        _, x, y, turn, shift, top = best
        span = slice(x, x + len(top))
        skyline[span] = np.maximum(skyline[span], np.where(top > 0, y + top, 0))
        placed[index] = (turn, shift, x, y)
    return placed


def _rotation(angle: float) -> np.ndarray:
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


def _mask(loops: list[np.ndarray], padding: int):
    """The cells that the loops' polygons touch, grown by `padding` cells (rows are y), and the
    shift that takes a point to its cell coordinates."""
    from PIL import Image, ImageDraw

    points = np.concatenate(loops)
    low = points.min(0) - padding - 0.5
    width, height = (np.ceil(points.max(0) - low).astype(int) + padding + 2).tolist()
    image = Image.new("1", (width, height), 0)
    draw = ImageDraw.Draw(image)
    for loop in loops:
        if len(loop) >= 3:
            draw.polygon([tuple(p) for p in (loop - low).tolist()], fill=1, outline=1)
        else:
            draw.line([tuple(p) for p in (loop - low).tolist()], fill=1)
    mask = np.array(image, bool)
    grown = np.pad(mask, padding)
    out = np.zeros_like(mask)
    for dy in range(2 * padding + 1):
        for dx in range(2 * padding + 1):
            out |= grown[dy : dy + height, dx : dx + width]
    return out, low
