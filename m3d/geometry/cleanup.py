"""Making an extracted surface fit for export: cleanup (pymeshlab) and decimation.

Marching tetrahedra and cubes give meshes with duplicated and degenerate pieces, specks of
stray surface and now and then a non-manifold edge. `clean` removes those with pymeshlab and
makes the orientation consistent and outward; `decimate` reduces the face count with
fast-simplification's quadric decimation and cleans again, since collapses can leave
degenerate faces. `decimate_within` finds the fewest faces whose surface stays within a
distance of the original, relative to its size (`surface_distance`: the symmetric Hausdorff
distance at seeded samples, measured with pymeshlab), within a budget of faces. Arrays are
numpy: vertices (n, 3) float64, faces (m, 3) int64; `clean` also takes a `Mesh`'s CPU tensors.
"""

import numpy as np
from torch import Tensor


def clean(
    vertices: np.ndarray | Tensor, faces: np.ndarray | Tensor, min_component: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """Duplicates, degenerate faces, non-manifold edges and vertices removed; components whose
    diameter is below `min_component` of the bounding-box diagonal dropped; faces oriented
    coherently and, for a closed mesh, outwards."""
    import pymeshlab

    meshes = pymeshlab.MeshSet()
    vertices, faces = (x.numpy() if isinstance(x, Tensor) else x for x in (vertices, faces))
    meshes.add_mesh(pymeshlab.Mesh(vertices.astype(np.float64), faces.astype(np.int32)))
    meshes.meshing_remove_duplicate_vertices()
    meshes.meshing_remove_duplicate_faces()
    meshes.meshing_remove_null_faces()
    meshes.meshing_repair_non_manifold_edges()
    meshes.meshing_repair_non_manifold_vertices()
    meshes.meshing_remove_connected_component_by_diameter(
        mincomponentdiag=pymeshlab.PercentageValue(100 * min_component)
    )
    meshes.meshing_remove_unreferenced_vertices()
    if meshes.current_mesh().face_number() > 0:
        meshes.meshing_re_orient_faces_coherently()
    mesh = meshes.current_mesh()
    cleaned_vertices, cleaned_faces = mesh.vertex_matrix(), mesh.face_matrix().astype(np.int64)
    if signed_volume(cleaned_vertices, cleaned_faces) < 0:  # coherent, but inwards
        cleaned_faces = cleaned_faces[:, ::-1].copy()
    return cleaned_vertices, cleaned_faces


def decimate(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """At most about `target` faces (quadric decimation), cleaned again; unchanged if fewer."""
    if len(faces) <= target:
        return vertices, faces
    return clean(*quadric_decimation(vertices, faces, target), min_component=0.0)


def decimate_within(
    vertices: np.ndarray, faces: np.ndarray, bound: float, budget: int, floor: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """The decimation with the fewest faces (to within 10%, at least `floor`) whose surface lies
    within `bound` times the bounding-box diagonal of the original, and never more than about
    `budget` faces: a surface too rough to keep within `bound` in that many (a noisy field's
    isosurface) is decimated to the budget. A bisection on the face count, since the distance
    grows as faces go."""
    limit = bound * float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    best = (vertices, faces)
    if len(faces) > budget:
        best = decimate(vertices, faces, budget)
        if surface_distance(vertices, faces, *best) > limit:
            return best  # too rough to keep within the bound in the budget's faces
    low, high = floor, len(best[1])  # the answer lies in (low, high]
    while high > 1.1 * low and high > floor:
        target = int(np.sqrt(low * high))
        candidate = decimate(vertices, faces, target)
        if len(candidate[1]) and surface_distance(vertices, faces, *candidate) <= limit:
            best, high = candidate, min(target, len(candidate[1]))
        else:
            low = target
    return best


def surface_distance(
    vertices: np.ndarray,
    faces: np.ndarray,
    other_vertices: np.ndarray,
    other_faces: np.ndarray,
    samples: int = 20000,
) -> float:
    """The larger of the two one-sided Hausdorff distances between two surfaces, measured at
    every vertex of each and at `samples` points on its faces. The points are drawn with a
    fixed seed and handed to pymeshlab as vertices (all of which it then measures), since its
    own face sampling draws from a random state that lives as long as the process: the same
    meshes would otherwise measure differently in a process's first export and its later
    ones."""
    import pymeshlab

    surfaces = ((vertices, faces), (other_vertices, other_faces))
    meshes = pymeshlab.MeshSet()
    for v, f in surfaces:
        meshes.add_mesh(pymeshlab.Mesh(v.astype(np.float64), f.astype(np.int32)))
    for v, f in surfaces:
        points = np.concatenate([v, _surface_points(v, f, samples)]).astype(np.float64)
        meshes.add_mesh(pymeshlab.Mesh(points))
    return max(
        meshes.get_hausdorff_distance(
            sampledmesh=2 + a,
            targetmesh=1 - a,
            samplevert=True,
            sampleface=False,
            samplenum=len(meshes.mesh(2 + a).vertex_matrix()),
        )["max"]
        for a in (0, 1)
    )


def _surface_points(vertices: np.ndarray, faces: np.ndarray, count: int) -> np.ndarray:
    """`count` points on the faces, area-weighted, from a fixed seed."""
    generator = np.random.default_rng(0)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    chosen = generator.choice(len(faces), count, p=area / area.sum())
    u, v = generator.random((2, count))
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    return a[chosen] + u[:, None] * (b - a)[chosen] + v[:, None] * (c - a)[chosen]


def quadric_decimation(
    vertices: np.ndarray, faces: np.ndarray, target: int
) -> tuple[np.ndarray, np.ndarray]:
    """fast-simplification's quadric decimation to about `target` faces, nothing else."""
    import fast_simplification

    return fast_simplification.simplify(
        vertices.astype(np.float64), faces.astype(np.int64), target_count=target
    )


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by the faces (positive when they face outwards; meaningful if closed)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)
