"""How close a generated mesh is to the ground truth of a world caption.

Scores (docs/world.md): volumetric IoU of voxelized occupancy in the canonical frame (for objects
without a front, the best over rotations about the up axis), symmetric Chamfer distance between
outer-surface samples, mean CIEDE2000 between the predicted albedo and the ground-truth albedo at
each predicted sample (the part is that of the nearest ground-truth sample), a pattern score
(balanced accuracy of telling pattern from base colour on the main part, best over shifts of
the pattern within one period and, for objects without a front, over the same turns about the
up axis as the IoU; patterned captions only), a front score (feature on the correct side and not
on the mirrored one, objects with a front only) and a roughness (the outer surface's area over
the ground truth's scaled to the same volume: 1 for the true shape at any size, above 1 for a
rough or loose surface, below 1 for a rounder one).
"""

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from m3d.geometry.mesh import Mesh
from m3d.world.appearance import PERIOD, pattern_mask, rgb
from m3d.world.captions import Description
from m3d.world.color import delta_e
from m3d.world.objects import OBJECTS, object_mesh
from m3d.world.voxels import occupancy, winding_number

ROTATIONS = 24  # about the up axis, for objects without a front


@dataclass(frozen=True)
class Scores:
    iou: float
    chamfer: float
    color_error: float | None
    pattern_score: float | None
    front_score: float | None
    roughness: float | None


def ground_truth(description: Description) -> Mesh:
    mesh = object_mesh(description.object)
    return Mesh(torch.from_numpy(mesh.vertices), torch.from_numpy(mesh.faces))


def evaluate(
    predicted: Mesh,
    description: Description,
    resolution: int = 64,
    samples: int = 20000,
    seed: int = 0,
) -> Scores:
    spec = OBJECTS[description.object]
    truth = ground_truth(description)
    target = occupancy(truth.vertices, truth.faces, resolution)
    # 1. IoU, over rotations about z when the object has no front; the best pose is kept.
    angles = _turns(description)
    iou, angle = best_turn(predicted, target, angles, resolution)
    albedo = predicted.albedo
    if albedo is not None and angle:  # the field is queried in the mesh's own frame
        albedo = lambda points: predicted.albedo(rotated(points, -angle))  # noqa: E731
    posed = Mesh(
        rotated(predicted.vertices, angle),
        predicted.faces,
        predicted.vertex_colors,
        albedo,
        predicted.single_surface,
    )
    # 2. Surface samples of both; nearest ground-truth sample of each predicted one.
    generator = torch.Generator().manual_seed(seed)
    pred_points, pred_colors = _sample(posed, samples, generator)
    true_points, true_face = _sample_faces(truth, samples, generator)
    to_truth, nearest = _nearest(pred_points, true_points)
    to_pred, _ = _nearest(true_points, pred_points)
    chamfer = 0.5 * (to_truth.mean() + to_pred.mean()).item()
    # 3. Roughness: the outer surface's area against the truth's at the same volume.
    areas = (
        _outer_area(posed, len(pred_points), samples),
        _outer_area(truth, len(true_points), samples),
    )
    fine = 2 * resolution  # volumes finer than the IoU's voxels: a cube's faces fall between them
    volumes = (
        occupancy(posed.vertices, posed.faces, fine),
        occupancy(truth.vertices, truth.faces, fine),
    )
    roughness = _roughness(areas, tuple(int(v.sum()) for v in volumes))
    # 4. Colours against the ground-truth albedo there.
    part = torch.from_numpy(object_mesh(description.object).face_part)[true_face[nearest]]
    true_colors, shown = _albedo(description, pred_points, part)  # part from the nearest sample
    color_error = (
        delta_e(pred_colors, true_colors).mean().item() if pred_colors is not None else None
    )
    pattern = None
    if description.pattern != "plain" and pred_colors is not None:
        on_body = part == 0
        base = torch.tensor(rgb(description.color_of(spec.main))).expand(int(on_body.sum()), 3)
        ink = torch.tensor(rgb(description.pattern_color)).expand_as(base)
        said = delta_e(pred_colors[on_body], ink) < delta_e(pred_colors[on_body], base)
        turns = angles if description.pattern != "stripes" else [0.0]  # bands: turn-invariant
        pattern = max(
            _pattern_score(description.pattern, said, rotated(pred_points[on_body], a))
            for a in turns
        )
    front = _front_score(posed, description, resolution, target) if spec.front else None
    return Scores(iou, chamfer, color_error, pattern, front, roughness)


def best_turn(
    predicted: Mesh, target: Tensor, angles: list[float], resolution: int = 64
) -> tuple[float, float]:
    """The voxel IoU of `predicted` with the occupancy `target` at the best of `angles` about
    the up axis, and that angle (the first of a tie)."""
    iou, angle = -1.0, 0.0
    for a in angles:
        voxels = occupancy(rotated(predicted.vertices, a), predicted.faces, resolution)
        if (score := _iou(voxels, target)) > iou:
            iou, angle = score, a
    return iou, angle


def pose(predicted: Mesh, description: Description, resolution: int = 64) -> float:
    """The angle about the up axis at which `evaluate` scores `predicted` against the truth."""
    truth = ground_truth(description)
    target = occupancy(truth.vertices, truth.faces, resolution)
    return best_turn(predicted, target, _turns(description), resolution)[1]


def _turns(description: Description) -> list[float]:
    """The poses `evaluate` tries: none for an object with a front, else ROTATIONS about z."""
    if OBJECTS[description.object].front:
        return [0.0]
    return [2 * math.pi * k / ROTATIONS for k in range(ROTATIONS)]


def _outer_area(mesh: Mesh, kept: int, drawn: int) -> float:
    """Area of the outer surface: the faces' area times the share of the `drawn` area-weighted
    samples that were `kept` as visible (all, for a single level set)."""
    tri = mesh.vertices.double()[mesh.faces.long()]
    area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=-1).sum()
    return 0.5 * float(area) * kept / drawn


def _roughness(areas: tuple[float, float], voxels: tuple[int, int]) -> float | None:
    """The predicted outer area over the true one scaled to the predicted volume (`voxels`:
    the voxel counts of both, on one grid), so that a copy of the truth at any size scores 1:
    above 1 a rougher or loose surface, below 1 one rounder than the truth. None for an empty
    mesh."""
    (predicted, true), (filled, target) = areas, voxels
    if filled == 0 or true == 0:
        return None
    return predicted / true * (target / filled) ** (2 / 3)


def _front_score(
    predicted: Mesh, description: Description, resolution: int, target: Tensor
) -> float:
    """Share of the feature's voxels filled, times the share of its mirror image left empty."""
    spec, mesh = OBJECTS[description.object], object_mesh(description.object)
    keep = torch.from_numpy(mesh.face_part == mesh.parts.index(spec.front.part))
    feature = occupancy(
        torch.from_numpy(mesh.vertices), torch.from_numpy(mesh.faces)[keep], resolution
    )
    feature &= ~_body_occupancy(mesh, spec.front.part, resolution)
    mirror = torch.flip(feature, dims=(spec.front.mirror,)) & ~target
    pred = occupancy(predicted.vertices, predicted.faces, resolution)
    correct = (pred & feature).sum() / feature.sum().clamp_min(1)
    wrong = (pred & mirror).sum() / mirror.sum().clamp_min(1)
    return (correct * (1 - wrong)).item()


def _body_occupancy(mesh, feature: str, resolution: int) -> Tensor:
    """Occupancy of every part but the feature: its voxels inside the body do not count."""
    keep = torch.from_numpy(mesh.face_part != mesh.parts.index(feature))
    return occupancy(
        torch.from_numpy(mesh.vertices), torch.from_numpy(mesh.faces)[keep], resolution
    )


def _albedo(description: Description, points: Tensor, part: Tensor) -> tuple[Tensor, Tensor]:
    """Ground-truth colours at points on the given parts, and where the pattern shows."""
    spec = OBJECTS[description.object]
    colors = torch.tensor([rgb(description.color_of(p)) for p in spec.part_names])[part]
    shown = pattern_mask(description.pattern, points) & (part == 0)
    if description.pattern != "plain":
        colors = torch.where(shown[:, None], torch.tensor(rgb(description.pattern_color)), colors)
    return colors, shown


def mesh_iou(a: Mesh, b: Mesh, resolution: int = 64) -> float:
    """Voxel IoU of two meshes in one frame (no turns: an edit keeps its input's frame), on a
    cube about the origin that holds both (at least the world's [-1, 1]^3)."""
    points = torch.cat([a.vertices.detach(), b.vertices.detach()]).double()
    bound = max(1.0, 1.01 * float(points.abs().max())) if len(points) else 1.0
    return _iou(
        occupancy(a.vertices.detach(), a.faces, resolution, bound),
        occupancy(b.vertices.detach(), b.faces, resolution, bound),
    )


def _iou(a: Tensor, b: Tensor) -> float:
    return ((a & b).sum() / (a | b).sum().clamp_min(1)).item()


def rotated(vertices: Tensor, angle: float) -> Tensor:
    """`vertices` turned by `angle` (radians) about the up axis."""
    c, s = math.cos(angle), math.sin(angle)
    rotation = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=vertices.dtype)
    return vertices @ rotation.T


def _sample_faces(mesh: Mesh, n: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Area-weighted uniform points on the outer surface, and their faces.

    Points on faces that lie inside another part of the same mesh (the wall tops under a roof)
    are not on the visible surface and are dropped.
    """
    tri = mesh.vertices.double()[mesh.faces.long()]
    area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=-1)
    face = torch.multinomial(area / area.sum(), n, replacement=True, generator=generator)
    u, v = (
        torch.rand(n, generator=generator, dtype=torch.float64),
        torch.rand(n, generator=generator, dtype=torch.float64),
    )
    flip = u + v > 1
    u, v = torch.where(flip, 1 - u, u), torch.where(flip, 1 - v, v)
    t = tri[face]
    points = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    normal = torch.linalg.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    if mesh.single_surface:
        return points.float(), face
    outside = points + 1e-3 * normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    visible = _winding_of_other_parts(outside.float(), face, mesh) < 0.5
    return points[visible].float(), face[visible]


def _winding_of_other_parts(points: Tensor, face: Tensor, mesh: Mesh) -> Tensor:
    """Winding number of each point (just outside its face) with respect to the mesh. A point
    just outside a closed connected part gets nothing from it, so for a part that is closed only
    the other parts are summed: the same number for far fewer point-triangle pairs (a 30k-face
    mesh with a few specks: seconds instead of minutes; a 290k-face surface with a pinhole:
    seconds instead of hours). An open part's own faces are summed too."""
    labels, closed = _face_parts(mesh.vertices, mesh.faces)
    out = torch.zeros(len(points))
    for part in labels.unique():
        mine = labels[face] == part
        summed = labels != part if closed[part] else torch.ones_like(labels, dtype=torch.bool)
        if mine.any() and summed.any():
            out[mine] = winding_number(points[mine], mesh.vertices, mesh.faces[summed])
    return out


OPEN_EDGES = 1e-3
"""Share of a part's edges that may be unshared (not between exactly two faces) while it counts
as closed: a pinhole changes its winding number just outside it by about nothing."""


def _face_parts(vertices: Tensor, faces: Tensor) -> tuple[Tensor, Tensor]:
    """Connected part of each face (vertices welded by position: UV seams split them), and
    whether each part (indexed by label) is closed: at most OPEN_EDGES of its edges are not
    shared by exactly two faces."""
    _, welded = torch.unique(vertices, dim=0, return_inverse=True)
    corners = welded[faces.long()]
    labels = torch.arange(int(welded.max()) + 1)
    while True:  # each vertex takes the smallest label of the faces around it
        face_label = labels[corners].min(1).values
        updated = labels.scatter_reduce(
            0, corners.reshape(-1), face_label.repeat_interleave(3), "amin"
        )
        if torch.equal(updated, labels):
            break
        labels = updated
    edges = torch.cat([corners[:, [0, 1]], corners[:, [1, 2]], corners[:, [2, 0]]]).sort(1).values
    _, shared, counts = torch.unique(edges, dim=0, return_inverse=True, return_counts=True)
    unshared = (counts[shared] != 2).double()
    edge_label = face_label.repeat(3)
    size = len(labels)
    open_share = torch.zeros(size, dtype=torch.float64).index_add_(0, edge_label, unshared)
    total = torch.zeros(size, dtype=torch.float64).index_add_(
        0, edge_label, torch.ones_like(unshared)
    )
    return face_label, open_share <= OPEN_EDGES * total


def _sample(mesh: Mesh, n: int, generator: torch.Generator) -> tuple[Tensor, Tensor | None]:
    points, face = _sample_faces(mesh, n, generator)
    if mesh.albedo is not None:
        return points, mesh.albedo(points).float()
    if mesh.vertex_colors is None:
        return points, None
    corners = mesh.faces.long()[face]
    tri = mesh.vertices.double()[corners]
    weights = _barycentric(points.double(), tri)
    colors = (weights[..., None] * mesh.vertex_colors.double()[corners]).sum(1)
    return points, colors.float()


def _barycentric(p: Tensor, tri: Tensor) -> Tensor:
    a, b, c = tri.unbind(1)
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(-1), (v0 * v1).sum(-1), (v1 * v1).sum(-1)
    d20, d21 = (v2 * v0).sum(-1), (v2 * v1).sum(-1)
    denominator = (d00 * d11 - d01 * d01).clamp_min(1e-30)
    v = (d11 * d20 - d01 * d21) / denominator
    w = (d00 * d21 - d01 * d20) / denominator
    return torch.stack([1 - v - w, v, w], -1)


def _nearest(queries: Tensor, points: Tensor, chunk: int = 4096) -> tuple[Tensor, Tensor]:
    """Distance to, and index of, the nearest of `points` for every query."""
    distances, indices = [], []
    for start in range(0, len(queries), chunk):
        d = torch.cdist(queries[start : start + chunk], points)
        value, index = d.min(dim=1)
        distances.append(value), indices.append(index)
    return torch.cat(distances), torch.cat(indices)


PHASES = 4  # shifts of the pattern per period and axis that the pattern score tries


def _pattern_score(pattern: str, said: Tensor, points: Tensor) -> float:
    """Balanced accuracy of `said` (ink or not, per point) against the pattern, best over
    translations of the pattern by fractions of its period: a generated texture cannot know the
    world's arbitrary phase, so stripes count as stripes wherever their bands fall. (The caller
    also turns the points: on an object without a front the lattice's azimuth is as arbitrary.)"""
    steps = torch.arange(PHASES, dtype=points.dtype) * PERIOD / PHASES
    zero = torch.zeros((), dtype=points.dtype)
    if pattern == "stripes":  # bands along z: only z shifts matter
        shifts = [
            torch.stack([zero, zero, dz]) for dz in torch.arange(2 * PHASES) * PERIOD / (2 * PHASES)
        ]
    else:
        shifts = [torch.stack([dx, dy, dz]) for dx in steps for dy in steps for dz in steps]
    return max(_balanced_accuracy(said, pattern_mask(pattern, points + d)) for d in shifts)


def _balanced_accuracy(said: Tensor, truth: Tensor) -> float:
    positives, negatives = truth.sum().clamp_min(1), (~truth).sum().clamp_min(1)
    true_positive = (said & truth).sum() / positives
    true_negative = (~said & ~truth).sum() / negatives
    return (0.5 * (true_positive + true_negative)).item()
