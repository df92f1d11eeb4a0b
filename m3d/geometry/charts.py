"""UV charts as sets of faces: which chart each face is in, boundaries straightened, and each
chart flattened again on its own.

xatlas grows charts face by face, so on an extracted surface their boundaries are ragged: faces
that reach into the neighbouring chart make teeth along the chart's outline, which pack loosely
(m3d.geometry.packing). `straightened` hands each such face to the chart it mostly borders, which
also absorbs the tiny charts xatlas leaves between large ones; `flattened` then gives every chart
its own least-squares conformal map (pymeshlab), scaled so that a unit of UV is a unit of surface.
"""

import numpy as np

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
    """(m, 3) int64: the face across each edge of each face (edge k runs from corner k to corner
    k+1), -1 on a border or where more than two faces share the edge."""
    edges = np.concatenate([faces[:, [k, (k + 1) % 3]] for k in range(3)])
    owner = np.arange(len(edges)) % len(faces)
    keys = np.sort(edges, 1)
    _, group, count = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    group = group.reshape(-1)
    order = np.argsort(group, kind="stable")
    paired = count[group[order]] == 2
    first = order[paired][0::2]  # the two half-edges of each shared edge sit side by side
    second = order[paired][1::2]
    across = np.full(len(edges), -1, np.int64)
    across[first], across[second] = owner[second], owner[first]
    return across.reshape(3, len(faces)).T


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
    """The mesh cut into the labelled charts (each connected piece of a label its own chart),
    each chart flattened by LSCM, or by xatlas where LSCM folds it over. Returns `source` (n,)
    int64, the input vertex each new vertex copies; `faces` (m, 3) int64, the same faces in the
    same order; `uv` (n, 2) float64, in units of the surface, charts side by side."""
    sources, uvs, new_faces, count, offset = [], [], np.zeros_like(faces), 0, 0.0
    for label in np.unique(labels):
        members = np.nonzero(labels == label)[0]
        for piece in _pieces(faces[members]):
            chosen = members[piece]
            used, local = np.unique(faces[chosen], return_inverse=True)
            local = local.reshape(-1, 3)
            points = vertices[used].astype(np.float64)
            uv = _conformal(points, local)
            if uv is None:
                used_in_piece, local, uv = _xatlas(points, local)
                used = used[used_in_piece]
            uv = uv - uv.min(0) + [offset, 0.0]  # side by side: charts must not touch
            offset = float(uv[:, 0].max()) + 1.0
            sources.append(used)
            uvs.append(uv)
            new_faces[chosen] = local + count
            count += len(used)
    return np.concatenate(sources).astype(np.int64), new_faces, np.concatenate(uvs)


def _pieces(faces: np.ndarray) -> list[np.ndarray]:
    """Indices of the faces of each piece connected through shared vertices."""
    labels = chart_labels(np.unique(faces, return_inverse=True)[1].reshape(-1, 3))
    return [np.nonzero(labels == k)[0] for k in range(int(labels.max()) + 1)]


def _conformal(points: np.ndarray, faces: np.ndarray) -> np.ndarray | None:
    """LSCM of one chart with its faces counter-clockwise, scaled to the chart's area; None
    when it fails or folds a face over."""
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
    signed = _signed_areas(uv, faces)
    if (signed > 0).sum() < len(signed) / 2:
        uv[:, 1], signed = -uv[:, 1], -signed  # mirrored: flip back to counter-clockwise
    if (signed <= 0).any():
        return None
    return uv * np.sqrt(surface_area(points, faces) / signed.sum())


def _xatlas(points: np.ndarray, faces: np.ndarray):
    """xatlas's charts of one piece (one or more), scaled to the piece's area."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(points.astype(np.float32), faces.astype(np.uint32))
    atlas.generate()
    source, new_faces, uv = atlas[0]
    uv = uv.astype(np.float64) * [atlas.width, atlas.height]
    new_faces = new_faces.astype(np.int64)
    scale = np.sqrt(
        surface_area(points[source], new_faces) / np.abs(_signed_areas(uv, new_faces)).sum()
    )
    return source.astype(np.int64), new_faces, uv * scale


def _signed_areas(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (uv[faces[:, k]] for k in range(3))
    return ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]) / 2


def surface_area(points: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (points[faces[:, k]] for k in range(3))
    return float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() / 2)
