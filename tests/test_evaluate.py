"""The world evaluator: CIEDE2000, voxelization and the scores of `m3d eval`."""

import json

import numpy as np
import pytest
import torch
import trimesh

from m3d.geometry.mesh import Mesh
from m3d.world.appearance import COLORS, pattern_mask
from m3d.world.captions import parse
from m3d.world.color import ciede2000, delta_e, srgb_to_lab
from m3d.world.evaluate import evaluate
from m3d.world.objects import object_mesh
from m3d.world.voxels import occupancy

SAMPLES = 2000


def test_ciede2000_matches_sharma_wu_dalal_reference_pairs():
    pairs = [  # (Lab 1, Lab 2, dE00), from Sharma, Wu and Dalal (2005), Table 1
        ((50.0, 2.6772, -79.7751), (50.0, 0.0, -82.7485), 2.0425),
        ((50.0, 0.0, 0.0), (50.0, -1.0, 2.0), 2.3669),
        ((50.0, 2.49, -0.001), (50.0, -2.49, 0.0009), 7.1792),
        ((50.0, 2.5, 0.0), (73.0, 25.0, -18.0), 27.1492),
        ((60.2574, -34.0099, 36.2677), (60.4626, -34.1751, 39.4387), 1.2644),
        ((22.7233, 20.0904, -46.6940), (23.0331, 14.9730, -42.5619), 2.0373),
    ]
    first, second = torch.tensor([p[0] for p in pairs]), torch.tensor([p[1] for p in pairs])
    expected = torch.tensor([p[2] for p in pairs], dtype=torch.float64)
    assert torch.allclose(ciede2000(first, second), expected, atol=1e-4)
    assert torch.allclose(ciede2000(second, first), expected, atol=1e-4)
    white_black = srgb_to_lab(torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]))
    assert torch.allclose(
        white_black, torch.tensor([[100.0, 0, 0], [0.0, 0, 0]], dtype=torch.float64), atol=1e-3
    )
    red = torch.tensor([[0.85, 0.1, 0.1]])
    assert delta_e(red, red).item() == 0.0


def test_voxelization_matches_volume_and_counts_overlaps_once():
    sphere = trimesh.creation.icosphere(4, 0.6)
    occ = occupancy(
        torch.tensor(sphere.vertices, dtype=torch.float32), torch.tensor(sphere.faces), 64
    )
    assert occ.sum().item() * (2 / 64) ** 3 == pytest.approx(sphere.volume, rel=0.02)
    doubled = np.concatenate([sphere.vertices, sphere.vertices])
    doubled_faces = np.concatenate([sphere.faces, sphere.faces + len(sphere.vertices)])
    twice = occupancy(torch.tensor(doubled, dtype=torch.float32), torch.tensor(doubled_faces), 64)
    assert torch.equal(occ, twice)
    inside_out = occupancy(
        torch.tensor(sphere.vertices, dtype=torch.float32),
        torch.tensor(sphere.faces[:, ::-1].copy()),
        64,
    )
    assert not inside_out.any()


def painted(prompt: str, color: str | None = None, subdivide: int = 0) -> Mesh:
    """The ground-truth mesh of a caption with per-vertex colours (optionally recoloured)."""
    description = parse(prompt)
    mesh = object_mesh(description.object)
    vertices, faces, colors, count = [], [], [], 0
    for index, part in enumerate(mesh.parts):
        v, f = mesh.vertices, mesh.faces[mesh.face_part == index]
        for _ in range(subdivide):
            v, f = trimesh.remesh.subdivide(v, f)
        used = np.unique(f)
        v, f = v[used], np.searchsorted(used, f)
        c = np.tile(np.array(COLORS[color or description.color_of(part)], np.float32), (len(v), 1))
        if index == 0 and description.pattern != "plain":
            shown = pattern_mask(description.pattern, torch.tensor(v, dtype=torch.float32)).numpy()
            c[shown] = COLORS[description.pattern_color]
        vertices.append(v), faces.append(f + count), colors.append(c)
        count += len(v)
    return Mesh(*(torch.tensor(np.concatenate(x)) for x in (vertices, faces, colors)))


def test_ground_truth_scores_perfectly():
    scores = evaluate(
        painted("a mushroom with a blue cap"), parse("a mushroom with a blue cap"), samples=SAMPLES
    )
    assert scores.iou == 1.0 and scores.color_error < 1.0 and scores.chamfer < 0.02
    assert scores.pattern_score is None and scores.front_score is None
    cube = evaluate(painted("a red cube"), parse("a red cube"), samples=SAMPLES)
    assert cube.iou == 1.0 and cube.color_error == 0.0
    assert scores.roughness == pytest.approx(1.0, abs=0.02) and cube.roughness == 1.0


def test_roughness_is_one_at_any_size_and_tells_rough_and_rounded_surfaces_apart():
    cube = parse("a red cube")
    truth = painted("a red cube", subdivide=4)
    half = Mesh(truth.vertices * 0.5, truth.faces)
    assert evaluate(half, cube, samples=SAMPLES).roughness == pytest.approx(1.0, abs=0.03)
    g = torch.Generator().manual_seed(0)
    bumps = Mesh(
        truth.vertices + 0.02 * torch.randn(truth.vertices.shape, generator=g), truth.faces
    )
    assert evaluate(bumps, cube, samples=SAMPLES).roughness > 1.25
    ball = trimesh.creation.icosphere(4, radius=0.5)
    sphere = Mesh(torch.tensor(ball.vertices).float(), torch.tensor(ball.faces))
    assert evaluate(sphere, cube, samples=SAMPLES).roughness == pytest.approx(0.806, abs=0.03)
    speck = trimesh.creation.icosphere(1, radius=0.1)
    loose = Mesh(
        torch.cat([truth.vertices, torch.tensor(speck.vertices).float() + 0.8]),
        torch.cat([truth.faces, torch.tensor(speck.faces) + len(truth.vertices)]),
    )
    assert evaluate(loose, cube, samples=SAMPLES).roughness > 1.015, "a floater adds area"


def test_another_shape_and_a_wrong_colour_score_badly():
    assert evaluate(painted("a red cube"), parse("a red torus"), samples=SAMPLES).iou < 0.5
    assert evaluate(painted("a red cone"), parse("a red cylinder"), samples=SAMPLES).iou < 0.7
    wrong = evaluate(painted("a red cube", color="blue"), parse("a red cube"), samples=SAMPLES)
    assert wrong.iou == 1.0 and wrong.color_error > 30


def test_rotated_objects_without_a_front_are_matched_in_their_best_pose():
    truth = painted("a table")
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    turned = (
        truth.vertices @ torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float32).T
    )
    assert (
        evaluate(
            Mesh(turned, truth.faces, truth.vertex_colors), parse("a table"), samples=SAMPLES
        ).iou
        > 0.95
    )


def test_mirrored_and_janus_mugs_get_a_low_front_score():
    truth = painted("a mug")
    assert evaluate(truth, parse("a mug"), samples=SAMPLES).front_score == pytest.approx(1.0)
    mirrored_vertices = truth.vertices * torch.tensor([1.0, -1.0, 1.0])
    mirrored = Mesh(mirrored_vertices, truth.faces.flip(1), truth.vertex_colors)
    assert evaluate(mirrored, parse("a mug"), samples=SAMPLES).front_score < 0.1
    janus = Mesh(
        torch.cat([truth.vertices, mirrored_vertices]),
        torch.cat([truth.faces, truth.faces.flip(1) + len(truth.vertices)]),
        torch.cat([truth.vertex_colors, truth.vertex_colors]),
    )
    assert evaluate(janus, parse("a mug"), samples=SAMPLES).front_score < 0.1


def test_pattern_score_tells_a_patterned_surface_from_a_plain_one():
    prompt = "a blue cylinder with white stripes"
    description = parse(prompt)
    blue, white = (torch.tensor(COLORS[c]) for c in ("blue", "white"))

    def striped(points):
        return torch.where(pattern_mask("stripes", points)[:, None], white, blue)

    truth = painted(prompt)
    exact = Mesh(truth.vertices, truth.faces, albedo=striped)
    plain = evaluate(painted("a blue cylinder"), description, samples=SAMPLES)
    scores = evaluate(exact, description, samples=SAMPLES)
    assert scores.pattern_score > 0.95 and scores.color_error < plain.color_error
    assert plain.pattern_score == pytest.approx(0.5)
    shifted = Mesh(
        truth.vertices, truth.faces, albedo=lambda p: striped(p + torch.tensor([0, 0, 0.021]))
    )
    assert evaluate(shifted, description, samples=SAMPLES).pattern_score > 0.9, (
        "stripes count wherever their bands fall"
    )
    checked = Mesh(
        truth.vertices,
        truth.faces,
        albedo=lambda p: torch.where(pattern_mask("checks", p)[:, None], white, blue),
    )
    assert evaluate(checked, description, samples=SAMPLES).pattern_score < 0.7, "wrong pattern"
    noise = torch.Generator().manual_seed(0)

    def speckled(points):
        ink = torch.rand(len(points), generator=noise) < 0.5
        return torch.where(ink[:, None], white, blue)

    speckle = Mesh(truth.vertices, truth.faces, albedo=speckled)
    assert evaluate(speckle, description, samples=SAMPLES).pattern_score < 0.6, "not a pattern"


def test_a_dot_lattice_counts_at_any_azimuth_on_an_object_without_a_front():
    prompt = "a blue sphere with yellow dots"
    description = parse(prompt)
    blue, yellow = (torch.tensor(COLORS[c]) for c in ("blue", "yellow"))
    turn = torch.tensor([[0.866, 0.5, 0.0], [-0.5, 0.866, 0.0], [0.0, 0.0, 1.0]])  # 30 degrees
    truth = painted(prompt)

    def dotted(points):
        return torch.where(pattern_mask("dots", points @ turn.T)[:, None], yellow, blue)

    turned = Mesh(truth.vertices, truth.faces, albedo=dotted)
    assert evaluate(turned, description, samples=SAMPLES).pattern_score > 0.95
    noise = torch.Generator().manual_seed(0)
    speckle = Mesh(
        truth.vertices,
        truth.faces,
        albedo=lambda p: torch.where(
            (torch.rand(len(p), generator=noise) < 0.1)[:, None], yellow, blue
        ),
    )
    assert evaluate(speckle, description, samples=SAMPLES).pattern_score < 0.6, "not a pattern"


def test_eval_command_reads_a_mesh_file_and_prints_json(tmp_path, m3d):
    truth = painted("a house with a blue door")
    colors = np.concatenate(
        [truth.vertex_colors.numpy() * 255, np.full((len(truth.vertices), 1), 255)], 1
    )
    from m3d.formats.mesh_frames import rotation

    path = tmp_path / "house.ply"  # PLY is +Z up with the front towards -Y
    trimesh.Trimesh(
        truth.vertices.numpy() @ rotation(".ply").T,
        truth.faces.numpy(),
        vertex_colors=colors.astype(np.uint8),
        process=False,
    ).export(path)
    result = m3d("eval", str(path), "--prompt", "a house with a blue door", "--samples", "3000")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert set(report) >= {"iou", "chamfer", "color_error", "pattern_score", "front_score"}
    assert report["roughness"] == pytest.approx(1.0, abs=0.03)  # what batches record too
    assert (
        report["iou"] == 1.0
        and report["front_score"] == pytest.approx(1.0)
        and report["color_error"] < 2
    )
    glb = tmp_path / "house.glb"  # glTF is +Y up: world (x, y, z) is stored as (y, z, x)
    yup = truth.vertices.numpy() @ rotation(".glb").T
    assert np.array_equal(yup, truth.vertices.numpy()[:, [1, 2, 0]])
    trimesh.Trimesh(yup, truth.faces.numpy(), process=False).export(glb)
    report = json.loads(m3d("eval", str(glb), "--prompt", "a house", "--samples", "3000").stdout)
    assert report["iou"] == 1.0 and report["color_error"] is None


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--prompt", "a red dragon"], "not in the builtin world's vocabulary"),
        (["--prompt", "a red cube"], "not a mesh file m3d reads"),
    ],
)
def test_eval_command_errors(args, message, tmp_path, m3d):
    path = tmp_path / "thing.txt"
    path.write_text("hello")
    result = m3d("eval", str(path), *args)
    assert result.returncode == 2 and message in result.stderr.decode()
    assert len(result.stderr.decode().splitlines()) == 1


def test_eval_command_refuses_checkpoints_it_cannot_score(tmp_path, m3d):
    from builders import tiny_checkpoint

    from m3d.formats.checkpoint import checkpoint_to_bytes

    path = tmp_path / "pixel.prior"
    path.write_bytes(checkpoint_to_bytes(tiny_checkpoint("prior")))
    result = m3d("eval", str(path), "--prompt", "a red cube")
    assert result.returncode == 2
    assert "is a prior checkpoint; m3d eval scores field and dmtet" in result.stderr.decode()


def test_eval_command_reads_textured_gltf(tmp_path, m3d):
    from PIL import Image

    mesh = object_mesh("cube")
    uv = np.random.default_rng(0).random((len(mesh.vertices), 2))
    texture = Image.new("RGB", (8, 8), tuple(int(c * 255 + 0.5) for c in COLORS["red"]))
    visual = trimesh.visual.TextureVisuals(uv=uv, image=texture)
    path = tmp_path / "cube.glb"
    trimesh.Trimesh(mesh.vertices[:, [1, 2, 0]], mesh.faces, visual=visual, process=False).export(
        path
    )
    red = json.loads(m3d("eval", str(path), "--prompt", "a red cube", "--samples", "2000").stdout)
    blue = json.loads(m3d("eval", str(path), "--prompt", "a blue cube", "--samples", "2000").stdout)
    assert red["iou"] == 1.0 and red["color_error"] < 1.0 and blue["color_error"] > 30


def test_eval_scores_a_dmtet_checkpoint_of_a_known_sphere(tmp_path, m3d):
    import torch.nn.functional as F
    from builders import sphere_field_checkpoint

    from m3d.formats.checkpoint import checkpoint_to_bytes
    from m3d.stages import extract
    from m3d.stages.config import ExtractConfig

    level = float(F.softplus(torch.tensor(-2.0)))  # the field's density there: radius 0.6
    dmtet = extract.run(
        sphere_field_checkpoint(), source="f.m3d", cfg=ExtractConfig(grid=32, threshold=str(level))
    )
    path = tmp_path / "sphere.dmtet.m3d"
    path.write_bytes(checkpoint_to_bytes(dmtet))
    result = m3d("eval", str(path), "--prompt", "a red sphere", "--resolution", "48")
    assert result.returncode == 0, result.stderr.decode()
    scores = json.loads(result.stdout)
    assert scores["iou"] > 0.9, "the world's sphere has radius 0.6 too"
    assert scores["color_error"] < 5, "sigmoid(2, -2, -2) is close to the world's red"
    other = m3d("eval", str(path), "--prompt", "a blue cube", "--resolution", "48")
    assert json.loads(other.stdout)["iou"] < 0.8 and json.loads(other.stdout)["color_error"] > 30


def test_hidden_samples_of_closed_parts_match_the_full_winding_number():
    """Two overlapping closed spheres, one with its vertices split along a seam as glTF files
    have them: summing only the other parts' winding gives the full winding number's verdict."""
    from m3d.world.evaluate import _face_parts, _winding_of_other_parts
    from m3d.world.voxels import winding_number

    a, b = trimesh.creation.icosphere(2, 0.5), trimesh.creation.icosphere(2, 0.4)
    split = np.concatenate([a.vertices, a.vertices[:5]])  # duplicated seam vertices
    faces_a = a.faces.copy()
    faces_a[faces_a < 5] += len(a.vertices)  # some faces use the copies
    faces_a[: len(faces_a) // 2] = a.faces[: len(faces_a) // 2]
    vertices = torch.tensor(np.concatenate([split, b.vertices + [0.6, 0, 0]]), dtype=torch.float32)
    faces = torch.tensor(np.concatenate([faces_a, b.faces + len(split)]))
    mesh = Mesh(vertices, faces)
    labels, closed = _face_parts(vertices, faces)
    assert len(labels.unique()) == 2 and bool(closed[labels].all())
    g = torch.Generator().manual_seed(0)
    face = torch.randint(0, len(faces), (400,), generator=g)
    tri = vertices[faces[face]]
    normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    points = tri.mean(1) + 1e-3 * normal / normal.norm(dim=-1, keepdim=True)
    fast = _winding_of_other_parts(points, face, mesh) < 0.5
    full = winding_number(points, vertices, faces) < 0.5
    assert torch.equal(fast, full) and 0 < int((~fast).sum()) < 200, "some hidden, not all"
    opened = Mesh(vertices, faces[1:])  # a hole in the first sphere: its own faces are summed
    labels, closed = _face_parts(vertices, faces[1:])
    assert closed[labels].tolist() == [False] * (len(faces_a) - 1) + [True] * len(b.faces)
    kept = face > 0
    fast = _winding_of_other_parts(points[kept], face[kept] - 1, opened)
    full = winding_number(points[kept], vertices, faces[1:])
    assert torch.allclose(fast, full, atol=1e-5)


def _box(extents, center=(0.0, 0.0, 0.0)) -> Mesh:
    box = trimesh.creation.box(extents=extents)
    box.apply_translation(center)
    return Mesh(torch.from_numpy(box.vertices), torch.from_numpy(box.faces))


def test_mesh_iou_of_overlapping_boxes_and_of_a_box_larger_than_the_world():
    from m3d.world.evaluate import mesh_iou

    unit, shifted = _box((1.0, 1.0, 1.0)), _box((1.0, 1.0, 1.0), (0.5, 0.0, 0.0))
    assert mesh_iou(unit, unit) == 1.0
    assert mesh_iou(unit, shifted) == pytest.approx(1 / 3, abs=0.02)  # 0.5 shared of 1.5
    # A field's surface may leave the world's [-1, 1]^3: the cube grows to hold both meshes.
    big = _box((3.0, 3.0, 3.0))
    assert mesh_iou(unit, big) == pytest.approx(1 / 27, abs=0.01)
    assert mesh_iou(big, unit) == mesh_iou(unit, big)
    # No turns: a shifted box against its half-turn about the up axis barely overlaps.
    turned = _box((1.0, 1.0, 1.0), (-0.5, 0.0, 0.0))
    assert mesh_iou(shifted, turned) == 0.0


def test_eval_command_against_another_mesh(tmp_path, m3d):
    from m3d.formats.mesh_frames import rotation

    a, b = tmp_path / "a.ply", tmp_path / "b.ply"
    for path, mesh in ((a, _box((1.0, 1.0, 1.0))), (b, _box((1.0, 1.0, 1.0), (0.5, 0, 0)))):
        vertices = mesh.vertices.numpy() @ rotation(".ply").T
        trimesh.Trimesh(vertices, mesh.faces.numpy(), process=False).export(path)
    result = m3d("eval", str(a), "--against", str(b))
    assert result.returncode == 0, result.stderr.decode()
    report = json.loads(result.stdout)
    assert report["iou_against"] == pytest.approx(1 / 3, abs=0.02) and "iou" not in report
    both = json.loads(m3d("eval", str(a), "--against", str(a), "--prompt", "a red cube").stdout)
    # The same mesh as .glb (+Y up) against the .ply (+Z up), both turned back: one surface.
    shifted = _box((1.0, 1.0, 1.0), (0.5, 0, 0))
    glb = tmp_path / "b.glb"
    trimesh.Trimesh(shifted.vertices.numpy()[:, [1, 2, 0]], shifted.faces.numpy()).export(glb)
    assert json.loads(m3d("eval", str(glb), "--against", str(b)).stdout)["iou_against"] == 1.0
    graded = evaluate(_box((1.0, 1.0, 1.0)), parse("a red cube")).iou
    assert both["iou_against"] == 1.0 and both["iou"] == graded and both["against"] == str(a)
    for args, message in (
        ([], "give --prompt CAPTION (the ground truth), --against PATH, or both"),
        (["--against", "-"], "--against: give the path of a mesh file or checkpoint"),
        (["--against", str(tmp_path / "none.ply")], "no such file"),
    ):
        result = m3d("eval", str(a), *args)
        assert result.returncode == 2 and message in result.stderr.decode(), args
        assert len(result.stderr.decode().splitlines()) == 1
