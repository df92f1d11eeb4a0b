"""Charts straightened and flattened again, and packed by their shape."""

import numpy as np
import pytest
import trimesh
from PIL import Image, ImageDraw

from m3d.geometry.charts import (
    _conformal,
    boundary_edges,
    chart_labels,
    face_neighbours,
    flattened,
    straightened,
)
from m3d.geometry.packing import _outline, pack
from m3d.geometry.uv import chart_count, coverage


def grid_mesh(n: int):
    """A unit square of n x n cells, two faces each (the first of a cell below its diagonal)."""
    xs = np.linspace(0, 1, n + 1)
    vertices = np.array([[x, y, 0.0] for y in xs for x in xs])
    faces = []
    for j in range(n):
        for i in range(n):
            a, b, c, d = (
                j * (n + 1) + i,
                j * (n + 1) + i + 1,
                (j + 1) * (n + 1) + i,
                (j + 1) * (n + 1) + i + 1,
            )
            faces += [[a, b, d], [a, d, c]]
    return vertices, np.array(faces)


def signed_areas(uv, faces):
    a, b, c = (uv[faces[:, k]] for k in range(3))
    return ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]) / 2


def cells_of_each_chart(uv, faces, size):
    """For each chart, the texels its triangles touch (filled and outlined)."""
    labels = chart_labels(faces)
    masks = []
    for label in range(labels.max() + 1):
        image = Image.new("1", (size, size), 0)
        draw = ImageDraw.Draw(image)
        for face in faces[labels == label]:
            draw.polygon([tuple(p) for p in (uv[face] * size).tolist()], fill=1, outline=1)
        masks.append(np.array(image, bool))
    return masks


def test_face_neighbours_are_across_each_edge():
    faces = np.array([[0, 1, 2], [2, 1, 3], [3, 1, 4]])  # edge k: opposite corner k
    assert face_neighbours(faces).tolist() == [[1, -1, -1], [2, -1, 0], [-1, -1, 1]]


def test_chart_labels_number_the_pieces_connected_through_vertices():
    faces = np.array([[0, 1, 2], [5, 6, 7], [2, 3, 4]])
    assert chart_labels(faces).tolist() == [0, 1, 0]


def test_straightening_cuts_off_teeth_and_absorbs_a_chart_of_one_face():
    vertices, faces = grid_mesh(8)
    centres = vertices[faces].mean(1)
    labels = (centres[:, 0] > 0.5).astype(np.int64)  # left half 0, right half 1, along a grid line
    neighbours = face_neighbours(faces)
    assert np.array_equal(straightened(faces, labels), labels)  # a straight boundary stays
    inside = [f for f in range(len(faces)) if (neighbours[f] >= 0).all()]
    border = [f for f in inside if (labels[neighbours[f]] != labels[f]).any()]
    assert len(border) == 14  # the faces along the middle line, less the two at the square's edge
    island = int(np.argmin(np.linalg.norm(centres[:, :2] - [0.2, 0.2], axis=1)))
    for face in border:  # teeth across every pair of a face's edges, on either side
        teethed = labels.copy()
        teethed[face] = 1 - labels[face]  # a face that the other half reaches into
        teethed[island] = 2  # a chart of one face inside the left half
        assert np.array_equal(straightened(faces, teethed), labels), face


def disk(n: int = 24):
    """A flat disk of radius 1 cut from a grid of n x n cells, (vertices (k, 2), faces)."""
    vertices, faces = grid_mesh(n)
    vertices = vertices[:, :2] * 2 - 1
    faces = faces[np.linalg.norm(vertices[faces].mean(1), axis=1) < 1]
    used, faces = np.unique(faces, return_inverse=True)
    return vertices[used], faces.reshape(-1, 3)


def union_and_sum(uv, faces, size=1024):
    """The texels the faces cover, and the sum of the faces' areas in texels: a chart laid over
    itself sums to more than it covers."""
    scale = (size - 1) / np.ptp(uv, 0).max()
    corners = (uv - uv.min(0)) * scale
    image = Image.new("1", (size, size), 0)
    draw = ImageDraw.Draw(image)
    for face in faces:
        draw.polygon([tuple(p) for p in corners[face].tolist()], fill=1)
    return int(np.array(image).sum()), float(np.abs(signed_areas(corners, faces)).sum())


def test_a_conformal_map_that_lays_a_chart_over_itself_is_not_kept():
    points, faces = disk(24)
    radius, angle = np.linalg.norm(points, axis=1), np.arctan2(points[:, 1], points[:, 0])
    # LSCM lays the saddle's lobes over one another (its faces sum to 1.3 times what they
    # cover) without folding a face over: only its crossing boundary gives it away
    saddle = np.c_[points, radius**2 * np.cos(4 * angle)]
    flat = np.c_[points, np.zeros(len(points))]
    assert _conformal(flat, faces) is not None and _conformal(saddle, faces) is None
    source, cut, uv = flattened(saddle, faces, np.zeros(len(faces), np.int64))
    assert np.array_equal(source[cut], faces)
    for chart in range(chart_count(cut)):  # xatlas's charts of it: none over itself
        own = cut[chart_labels(cut) == chart]
        union, total = union_and_sum(uv, own, 512)
        assert total <= 1.02 * union, (chart, union, total)


def test_a_label_whose_parts_meet_at_a_vertex_is_two_charts():
    points, faces = disk(8)
    flat = np.c_[points, np.zeros(len(points))]
    left = flat[faces].mean(1)[:, 0] < 0
    top = flat[faces].mean(1)[:, 1] > 0
    labels = (left == top).astype(np.int64)  # quadrants: opposite ones meet at the centre only
    source, cut, uv = flattened(flat, faces, labels)
    assert chart_count(cut) == 4 and np.array_equal(source[cut], faces)


def test_outline_follows_every_border_edge_once():
    points, faces = disk(12)
    ring = faces[np.linalg.norm(points[faces].mean(1), axis=1) > 0.4]  # an annulus
    loops = _outline(ring)
    assert len(loops) == 2 and sum(map(len, loops)) == len(boundary_edges(ring))
    bowtie = np.array([[0, 1, 2], [0, 3, 4]])  # two triangles that share a vertex
    flipped = np.array([[0, 1, 2], [1, 2, 3]])  # the second face runs against the first
    for faces_ in (bowtie, flipped):
        loops = _outline(faces_)
        edges = {frozenset(e) for e in boundary_edges(faces_).tolist()}
        walked = [
            frozenset((a, b))
            for loop in loops
            for a, b in zip(loop, np.roll(loop, -1), strict=True)
        ]
        assert sorted(map(sorted, walked)) == sorted(map(sorted, edges))


def test_flattened_charts_keep_faces_and_area_and_are_not_folded():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    centres = vertices[faces].mean(1)
    octants = (centres > 0).astype(int) @ [1, 2, 4]
    source, cut, uv = flattened(vertices, faces, octants)
    assert cut.shape == faces.shape and np.array_equal(source[cut], faces)
    assert chart_count(cut) == 8
    signed = signed_areas(uv, cut)
    assert (signed > 0).all()  # counter-clockwise, none folded over
    area = (
        np.linalg.norm(
            np.cross(*(vertices[faces[:, k]] - vertices[faces[:, 0]] for k in (1, 2))), axis=1
        )
        / 2
    )
    for octant in range(8):
        chosen = octants == octant
        assert signed[chosen].sum() == pytest.approx(area[chosen].sum(), rel=1e-6)
    # a closed surface has no conformal map of its own: xatlas cuts it, and areas still hold
    source, cut, uv = flattened(vertices, faces, np.zeros(len(faces), np.int64))
    assert np.array_equal(source[cut], faces) and chart_count(cut) > 1
    assert np.abs(signed_areas(uv, cut)).sum() == pytest.approx(area.sum(), rel=1e-6)


def test_shape_packing_interlocks_wedges_without_overlap_and_keeps_their_shape():
    # 16 thin triangles, each its own chart: by bounding boxes they could fill at most half
    corners, faces = [], []
    for i in range(16):
        length, half_width = 1.0 + 0.3 * (i % 3), np.sin(np.radians(10))
        corners += [[3 * i, 0], [3 * i + 2 * half_width, 0], [3 * i + half_width, length]]
        faces.append([3 * i, 3 * i + 1, 3 * i + 2])
    uv, faces = np.array(corners), np.array(faces)
    packed = pack(uv, faces, grid=256, padding=1)
    assert packed.min() >= 0 and packed.max() <= 1
    assert coverage(packed, faces) > 0.55
    ratios = signed_areas(packed.astype(np.float64), faces) / signed_areas(uv, faces)
    assert np.allclose(ratios, ratios[0], rtol=1e-4)  # one scale for all, none mirrored
    sides = [np.linalg.norm(p[faces] - p[np.roll(faces, 1, axis=1)], axis=2) for p in (uv, packed)]
    assert np.allclose(
        sides[1] / sides[0], np.sqrt(ratios[0]), rtol=0.05
    )  # turned (and stretched a little)
    masks = cells_of_each_chart(packed, faces, 256)
    assert np.sum(masks, axis=0).max() == 1  # no texel holds two charts


def test_packing_a_mesh_of_many_charts_leaves_no_texel_to_two_of_them():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    vertices, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    labels = ((vertices[faces].mean(1) + 1) * 2).astype(int) @ [1, 5, 25]  # 4 x 4 x 4 blocks
    _, cut, uv = flattened(vertices, faces, labels)
    packed = pack(uv, cut, grid=512, padding=1)
    assert chart_count(cut) > 20 and coverage(packed, cut) > 0.4
    assert np.sum(cells_of_each_chart(packed, cut, 512), axis=0).max() == 1
