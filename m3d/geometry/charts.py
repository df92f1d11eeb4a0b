"""UV charts as sets of faces: which chart each face is in, boundaries straightened, and each
chart flattened again on its own.

xatlas grows charts face by face, so on an extracted surface their boundaries are ragged: faces
that reach into the neighbouring chart make teeth along the chart's outline, which pack loosely
(m3d.geometry.packing). `straightened` hands each such face to the chart it mostly borders, which
also absorbs the tiny charts xatlas leaves between large ones; `flattened` then gives every chart
its own least-squares conformal map (pymeshlab), or xatlas's charts of it where that map folds a
face over or lays the chart over itself, scaled so that UV area equals surface area.
"""

import numpy as np
import torch

from m3d.geometry.mesh_ops import edge_topology

STRAIGHTENING_ROUNDS = 10  # passes of handing border faces to the chart they mostly border


def chart_labels(faces: np.ndarray) -> np.ndarray:
    """(m,) int64: for each face, its piece connected through shared vertices, numbered 0..k-1
    (xatlas gives every chart vertices of its own, so an unwrapped mesh's pieces are its charts)."""
    if len(faces) == 0:
        return np.zeros(0, np.int64)
    label = np.arange(int(faces.max()) + 1)
    while True:  # each vertex takes the smallest label of the faces around it, until stable
        smallest = label[faces].min(1)
        changed = label.copy()
        np.minimum.at(changed, faces.reshape(-1), np.repeat(smallest, 3))
        changed = changed[changed]
        if np.array_equal(changed, label):
            return np.unique(label[faces[:, 0]], return_inverse=True)[1].astype(np.int64)
        label = changed


def face_neighbours(faces: np.ndarray) -> np.ndarray:
    """(m, 3) int64: the face across each edge of each face, -1 on a border or where more than
    two faces share the edge (`edge_topology`, on numpy arrays)."""
    return edge_topology(torch.from_numpy(np.ascontiguousarray(faces))).numpy()


def straightened(faces: np.ndarray, labels: np.ndarray, rounds: int = STRAIGHTENING_ROUNDS):
    """The labels after `rounds` passes in which a face whose two neighbours share another chart
    joins that chart: teeth along chart boundaries are cut off, and charts of a face or two
    disappear into their surroundings."""
    neighbours = face_neighbours(faces)
    for _ in range(rounds):
        around = np.where(neighbours >= 0, labels[np.maximum(neighbours, 0)], -1)
        changed = labels.copy()
        for k in range(3):
            a, b = around[:, k], around[:, (k + 1) % 3]
            joins = (a == b) & (a >= 0) & (a != labels)
            changed[joins] = a[joins]
        if np.array_equal(changed, labels):
            break
        labels = changed
    return labels


def flattened(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray):
    """The mesh cut into the labelled charts (each piece of a label connected through edges its
    own chart), each chart flattened by LSCM, or by xatlas where that map is not one to one.
    Returns `source` (n,) int64, the input vertex each new vertex copies; `faces` (m, 3) int64,
    the same faces in the same order, each chart with vertices of its own; `uv` (n, 2) float64,
    UV area equal to surface area (charts where they fall: `pack` places them)."""
    pieces = _edge_pieces(face_neighbours(faces), labels)
    sources, uvs, new_faces, count = [], [], np.zeros(faces.shape, np.int64), 0
    for piece in np.unique(pieces):
        chosen = np.nonzero(pieces == piece)[0]
        used, local = np.unique(faces[chosen], return_inverse=True)
        local = local.reshape(-1, 3)
        points = vertices[used].astype(np.float64)
        uv = _conformal(points, local)
        if uv is None:
            used_in_piece, local, uv = _xatlas(points, local)
            used = used[used_in_piece]
        sources.append(used)
        uvs.append(uv)
        new_faces[chosen] = local + count
        count += len(used)
    return np.concatenate(sources).astype(np.int64), new_faces, np.concatenate(uvs)


def _edge_pieces(neighbours: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(m,) int64: for each face, the smallest face index of its piece, the faces of its label
    that it reaches across edges (two parts that meet at a vertex only are two pieces)."""
    piece = np.arange(len(labels))
    across = np.maximum(neighbours, 0)
    same = (neighbours >= 0) & (labels[across] == labels[:, None])
    while True:
        reached = np.minimum(piece, np.where(same, piece[across], piece[:, None]).min(1))
        reached = reached[reached]
        if np.array_equal(reached, piece):
            return piece
        piece = reached


def _conformal(points: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """LSCM of one chart with its faces counter-clockwise, scaled to the chart's area; None
    when it fails, folds a face over or lays the chart over itself."""
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(points, faces.astype(np.int32)))
    try:
        meshes.compute_texcoord_parametrization_least_squares_conformal_maps()
        uv = meshes.current_mesh().vertex_tex_coord_matrix().astype(np.float64)
    except pymeshlab.PyMeshLabException:
        return None
    if len(uv) != len(points) or not np.isfinite(uv).all():
        return None
    signed = signed_areas(uv, faces)
    if (signed > 0).sum() < len(signed) / 2:
        uv[:, 1], signed = -uv[:, 1], -signed  # mirrored: flip back to counter-clockwise
    area = surface_area(points, faces)
    if (signed <= 0).any() or area <= 0 or _crossing(uv, faces):
        return None
    return uv * np.sqrt(area / signed.sum())


def _crossing(uv: np.ndarray, faces: np.ndarray) -> bool:
    """Whether two of the chart's boundary edges cross: with no face folded over, a map whose
    boundary does not cross itself lays no part of the chart over another."""
    edges = boundary_edges(faces)
    a, b = uv[edges[:, 0]], uv[edges[:, 1]]
    for start in range(0, len(edges), 256):  # pairs in blocks, to bound memory
        block = slice(start, start + 256)
        p, q = a[block, None], b[block, None]
        shared = (edges[block, None, :, None] == edges[None, :, None, :]).any((2, 3))
        apart = (_side(p, q, a) * _side(p, q, b) < 0) & (_side(a, b, p) * _side(a, b, q) < 0)
        if (apart & ~shared).any():
            return True
    return False


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(k, 2) int64: the edges that belong to one face only, as that face orders them."""
    edges = np.concatenate([faces[:, [k, (k + 1) % 3]] for k in range(3)])
    _, group, count = np.unique(np.sort(edges, 1), axis=0, return_inverse=True, return_counts=True)
    return edges[count[group.reshape(-1)] == 1].astype(np.int64)


def _xatlas(points: np.ndarray, faces: np.ndarray):
    """xatlas's charts of one piece (one or more), scaled to the piece's area."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(points.astype(np.float32), faces.astype(np.uint32))
    atlas.generate()
    source, new_faces, uv = atlas[0]
    uv = uv.astype(np.float64) * [atlas.width, atlas.height]
    new_faces = new_faces.astype(np.int64)
    flat = np.abs(signed_areas(uv, new_faces)).sum()
    area = surface_area(points[source], new_faces)
    return source.astype(np.int64), new_faces, uv * (np.sqrt(area / flat) if flat > 0 else 1.0)


def signed_areas(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) the UV area of each face, positive where it runs counter-clockwise."""
    a, b, c = (uv[faces[:, k]] for k in range(3))
    return _side(a, b, c) / 2


def surface_area(points: np.ndarray, faces: np.ndarray) -> float:
    """The area of the faces in 3D."""
    a, b, c = (points[faces[:, k]] for k in range(3))
    return float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() / 2)


def _side(p, q, r):
    """Twice the signed area of the triangle p, q, r: which side of the line p-q r is on."""
    return (q - p)[..., 0] * (r - p)[..., 1] - (q - p)[..., 1] * (r - p)[..., 0]
