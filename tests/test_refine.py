"""Extract and refine: DMTet geometry, its regularizer and renderer, the stages, the commands."""

import json
import signal
import subprocess
import time
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from m3d.errors import InputError
from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.manifest import PriorRef
from m3d.geometry.dmtet import DMTet
from m3d.geometry.mesh_ops import face_normals, normal_consistency, vertex_normals
from m3d.render.raster import edge_topology
from m3d.stages.config import PRESETS, ExtractConfig

RADIUS = 0.5


def _sphere_dmtet(resolution: int = 16) -> DMTet:
    dmtet = DMTet(resolution, torch.full((3,), -0.8), torch.full((3,), 0.8))
    with torch.no_grad():
        dmtet.sdf.copy_(dmtet.rest_positions.norm(dim=-1) - RADIUS)
    return dmtet


def test_dmtet_gradients_reach_the_sdf_and_the_deformation():
    dmtet = _sphere_dmtet().double()
    with torch.no_grad():
        dmtet.deformation.normal_(0, 0.5, generator=torch.Generator().manual_seed(0))
    surface = dmtet.surface()
    target = torch.randn(surface.vertices.shape, generator=torch.Generator().manual_seed(1))
    target = target.double()
    (surface.vertices * target).sum().backward()
    crossing = surface.edges.unique()
    assert (
        dmtet.sdf.grad[crossing].abs().sum() > 0
        and dmtet.deformation.grad[crossing].abs().sum() > 0
    )
    # Finite differences through the deformation of one vertex of a crossing edge.
    index = int(surface.edges[0, 0])
    analytic = dmtet.deformation.grad[index].clone()
    numeric = torch.zeros(3, dtype=torch.float64)
    for axis in range(3):
        values = []
        for sign in (1, -1):
            with torch.no_grad():
                dmtet.deformation[index, axis] += sign * 1e-6
                values.append(float((dmtet.surface().vertices * target).sum()))
                dmtet.deformation[index, axis] -= sign * 1e-6
        numeric[axis] = (values[0] - values[1]) / 2e-6
    assert analytic.abs().max() > 1e-3
    assert torch.allclose(analytic, numeric, rtol=1e-5, atol=1e-8), (analytic, numeric)


def test_deformation_moves_vertices_at_most_half_a_cell():
    dmtet = _sphere_dmtet(8)
    with torch.no_grad():
        dmtet.deformation.fill_(50.0)
    moved = (dmtet.positions() - dmtet.rest_positions).abs()
    assert torch.allclose(moved, torch.full_like(moved, 1.6 / 16), atol=1e-5)


def test_normal_consistency_is_zero_when_flat_and_grows_with_the_fold():
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    flat = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    topology = edge_topology(faces)
    assert float(normal_consistency(flat, faces, topology)) == pytest.approx(0, abs=1e-7)
    folded = flat.clone()
    folded[3, 2] = 1.0  # the second face turns up by 45 degrees about the diagonal
    n = face_normals(folded, faces)
    expected = 1 - float((n[0] * n[1]).sum())
    assert float(normal_consistency(folded, faces, topology)) == pytest.approx(expected)
    assert 0.05 < expected < 0.5
    positions = folded.double().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda p: normal_consistency(p, faces, topology), (positions,), eps=1e-6
    )


def test_vertex_normals_of_a_sphere_point_outwards():
    surface = _sphere_dmtet(24).surface()
    normals = vertex_normals(surface.vertices.detach(), surface.faces)
    radial = F.normalize(surface.vertices.detach(), dim=-1)
    assert (normals * radial).sum(-1).min() > 0.9


def test_surface_render_shows_the_mesh_over_the_environment_map_and_moves_it():
    from m3d.fields.field import Background
    from m3d.render.cameras import orbit_cameras
    from m3d.render.surface import render_surface

    surface = _sphere_dmtet(16).surface()
    vertices = surface.vertices.detach().clone().requires_grad_()
    torch.manual_seed(0)
    background = Background(8)
    cameras = orbit_cameras(2, elevation=10.0, distance=2.0, focal=1.0)
    red = lambda p: torch.tensor([1.0, 0.0, 0.0]).expand(len(p), 3)  # noqa: E731
    out = render_surface(vertices, surface.faces, red, background, cameras, 32, ("albedo",) * 2,
                         torch.zeros(2))  # fmt: skip
    inside, outside = out.masks == 1, out.masks == 0  # not blended by the antialiasing
    assert inside.any() and outside.any()
    assert torch.allclose(out.images[inside], torch.tensor([1.0, 0.0, 0.0]), atol=1e-5)
    directions = cameras.rays(32, 32).directions[outside]
    with torch.no_grad():
        assert torch.allclose(out.images[outside], background(directions), atol=1e-5)
    # The sphere's radius seen at focal 1 from distance 2: its disc covers pi r^2 / ...
    expected = torch.pi * (RADIUS / (2**2 - RADIUS**2) ** 0.5) ** 2 * 32 * 32
    assert float(out.masks[0].detach().sum()) == pytest.approx(expected, rel=0.05)
    out.masks.sum().backward()
    assert vertices.grad.abs().sum() > 0, "the silhouette moves the vertices"


# --- extract ---------------------------------------------------------------------------------


def _plain_field_checkpoint(seed: int = 0):
    from builders import sphere_field_checkpoint

    return sphere_field_checkpoint(seed)


def _level_radius(level: float) -> float:
    inverse_softplus = float(torch.log(torch.expm1(torch.tensor(level))))
    return 0.5 * (1 - inverse_softplus / 10)


def test_extract_of_a_known_field_gives_its_sphere_and_keeps_colour_and_environment():
    from m3d.stages.extract import extract
    from m3d.stages.mesh_state import load_mesh_model

    field = _plain_field_checkpoint()
    out = extract(field, "f.m3d", ExtractConfig(grid=32, threshold="2"))
    loaded = checkpoint_from_bytes(checkpoint_to_bytes(out), "d.m3d")
    assert loaded.manifest.kind == "dmtet" and loaded.manifest.prompt == "a red sphere"
    assert [r.stage for r in loaded.manifest.lineage] == ["coarse", "extract"]
    assert loaded.manifest.lineage[-1].config == {"grid": 32, "threshold": "2"}
    model = load_mesh_model(loaded.manifest, loaded.tensors, "d.m3d")
    surface = model.dmtet.surface()
    radius = surface.vertices.detach().norm(dim=-1)
    assert float(radius.mean()) == pytest.approx(_level_radius(2.0), rel=0.02)
    low, high = model.dmtet.low, model.dmtet.high
    assert (high - low).max() < 2 * _level_radius(2.0) + 0.6, "the box is tight"
    points = torch.rand(50, 3) - 0.5
    red = torch.sigmoid(torch.tensor([2.0, -2.0, -2.0]))
    assert torch.allclose(model.material(points), red.expand(50, 3), atol=1e-6)
    assert torch.equal(
        loaded.tensors["background.out.weight"], field.tensors["background.out.weight"]
    )


def test_extract_with_auto_threshold_records_the_level_it_used():
    from m3d.geometry.isosurface import auto_threshold
    from m3d.stages.extract import extract

    out = extract(_plain_field_checkpoint(), "f.m3d", ExtractConfig(grid=16))
    assert float(out.manifest.lineage[-1].config["threshold"]) == pytest.approx(auto_threshold(64))


@pytest.mark.parametrize("threshold", ["1000", "-1"])  # empty, all full
def test_extract_refuses_a_level_without_surface(threshold):
    from m3d.stages.extract import extract

    with pytest.raises(InputError, match="--threshold"):
        extract(_plain_field_checkpoint(), "f.m3d", ExtractConfig(grid=16, threshold=threshold))


# --- refine ----------------------------------------------------------------------------------


def _latent_prior():
    from m3d.priors.builtin.model import BuiltinLatentPrior, LatentConfig

    torch.manual_seed(0)
    prior = BuiltinLatentPrior(
        LatentConfig(
            image_size=32,
            widths=(16, 32, 64),
            text_width=32,
            text_layers=1,
            heads=2,
            vae_width=16,
            vae_blocks=1,
            latent_channels=4,
        )  # fmt: skip
    )
    with torch.no_grad():  # a denoiser with an opinion, so that SDS gradients are not zero
        prior.denoiser.out[-1].weight.normal_(0, 0.05)
    for module in prior.modules().values():
        module.eval().requires_grad_(False)
    return prior


REFINE = replace(PRESETS["cpu"].refine, iters=4, batch=1, resolution=32)


def _dmtet_checkpoint():
    from m3d.stages.extract import extract

    return extract(_plain_field_checkpoint(), "f.m3d", ExtractConfig(grid=12, threshold="2"))


def test_refine_iterations_change_the_mesh_and_texture_and_record_their_run():
    from m3d.stages.refine import optimize, start_run

    prior, dmtet = _latent_prior(), _dmtet_checkpoint()
    run = start_run(dmtet, "d.m3d", REFINE, 1, PriorRef("test"), prompt="a blue sphere")
    before = {k: v.clone() for k, v in run.checkpoint().tensors.items()}
    events = []
    optimize(run, prior, events.append)
    assert [e.step for e in events] == [1, 2, 3, 4]
    after = checkpoint_from_bytes(checkpoint_to_bytes(run.checkpoint()), "r.m3d")
    for name in ("sdf", "deformation", "material.encoding", "material.albedo.out.weight"):
        assert not torch.equal(before[name], after.tensors[name]), name
    assert torch.equal(before["background.out.weight"], after.tensors["background.out.weight"])
    assert after.manifest.prompt == "a blue sphere" and after.manifest.kind == "dmtet"
    assert [r.stage for r in after.manifest.lineage] == ["coarse", "extract", "refine"]
    assert after.manifest.lineage[-1].iterations == 4


def test_the_texture_and_the_geometry_learn_at_their_own_rates():
    from m3d.stages.refine import optimize, start_run

    prior, dmtet = _latent_prior(), _dmtet_checkpoint()
    for lr, texture_lr in ((1e-2, 0.0), (0.0, 1e-2)):
        run = start_run(
            dmtet,
            "d.m3d",
            replace(REFINE, lr=lr, texture_lr=texture_lr, textureless_prob=0.0),
            1,
            None,
        )
        before = {k: v.clone() for k, v in run.checkpoint().tensors.items()}
        optimize(run, prior, lambda e: None, stop=2)
        after = run.checkpoint().tensors
        moved = {k for k in ("sdf", "deformation", "material.encoding") if not torch.equal(
            before[k], after[k])}  # fmt: skip
        assert moved == ({"sdf", "deformation"} if lr else {"material.encoding"}), (lr, moved)
    assert PRESETS["cpu"].refine.texture_lr < PRESETS["cpu"].refine.lr  # measured, see config


def test_a_resumed_refine_equals_an_uninterrupted_one():
    from m3d.stages.refine import optimize, resume_run, start_run

    prior, dmtet = _latent_prior(), _dmtet_checkpoint()
    straight = start_run(dmtet, "d.m3d", REFINE, 2, PriorRef("test"))
    optimize(straight, prior, lambda e: None)
    first = start_run(dmtet, "d.m3d", REFINE, 2, PriorRef("test"))
    optimize(first, prior, lambda e: None, stop=2)
    data = checkpoint_to_bytes(first.checkpoint(with_optimizer=True))
    resumed = resume_run(checkpoint_from_bytes(data, "x.m3d"), "x.m3d")
    assert resumed.iteration == 2
    optimize(resumed, prior, lambda e: None)
    for name, value in straight.checkpoint().tensors.items():
        assert torch.equal(value, resumed.checkpoint().tensors[name]), name


# --- the commands, through real subprocesses ------------------------------------------------


@pytest.fixture(scope="module")
def prior_files(tmp_path_factory):
    """(pixel, latent) tiny random prior files written by the training recipes' code."""
    from test_coarse import _prior

    from m3d.priors.builtin.recipes import LatentRecipe, LatentTrainConfig, PixelRecipe, TrainConfig
    from m3d.priors.builtin.train import named_parameters, to_checkpoint

    folder = tmp_path_factory.mktemp("priors")
    pixel = PixelRecipe(_prior(), TrainConfig(steps=1))
    latent = LatentRecipe(_latent_prior(), LatentTrainConfig(steps=1, scenes=1, views=1))
    paths = []
    for name, recipe in (("pixel", pixel), ("latent", latent)):
        optimizer = torch.optim.Adam(named_parameters(recipe).values())
        path = folder / f"{name}.prior"
        path.write_bytes(checkpoint_to_bytes(to_checkpoint(recipe, optimizer, 1, seconds=0.1)))
        paths.append(str(path))
    return paths


COARSE = ["--iters", "2", "--batch", "1", "--resolution", "16"]
FAST = ["--iters", "2", "--batch", "1", "--resolution", "32"]


def test_coarse_pipes_into_refine_and_the_result_is_scored(tmp_path, m3d, prior_files):
    from conftest import M3D

    pixel, latent = prior_files
    coarse = subprocess.Popen([str(M3D), "-q", "coarse", "a red cube", "--prior", pixel, *COARSE],
                              stdout=subprocess.PIPE)  # fmt: skip
    out = tmp_path / "cube.mesh.m3d"
    refine = subprocess.run([str(M3D), "refine", "--prior", latent, *FAST, "--grid", "16",
                             "-o", str(out)], stdin=coarse.stdout, capture_output=True,
                            timeout=120)  # fmt: skip
    coarse.stdout.close()
    assert coarse.wait(timeout=120) == 0 and refine.returncode == 0, refine.stderr.decode()
    assert "refine: iteration 2/2" in refine.stderr.decode()
    info = json.loads(m3d("info", str(out)).stdout)["manifest"]
    assert info["kind"] == "dmtet" and info["prompt"] == "a red cube"
    assert [r["stage"] for r in info["lineage"]] == ["coarse", "extract", "refine"]
    assert info["prior"]["id"] == latent
    coarse_cfg, refine_cfg = info["lineage"][0]["config"], info["lineage"][-1]["config"]
    from m3d.priors.builtin.model import BuiltinLatentPrior, BuiltinPixelPrior

    assert coarse_cfg["guidance_scale"] == BuiltinPixelPrior.guidance_scale  # the priors' own
    assert refine_cfg["guidance_scale"] == BuiltinLatentPrior.guidance_scale != 100.0
    scores = m3d("eval", str(out), "--prompt", "a red cube", "--resolution", "32")
    assert scores.returncode == 0, scores.stderr.decode()
    assert 0 <= json.loads(scores.stdout)["iou"] <= 1


def test_extract_then_refine_with_a_new_prompt_and_a_preview(tmp_path, m3d, prior_files):
    field, dmtet = tmp_path / "f.m3d", tmp_path / "d.m3d"
    field.write_bytes(checkpoint_to_bytes(_plain_field_checkpoint()))
    made = m3d("extract", str(field), "--grid", "16", "--threshold", "2", "-o", str(dmtet))
    assert made.returncode == 0, made.stderr.decode()
    preview = tmp_path / "previews"
    preview.mkdir()
    out = tmp_path / "r.m3d"
    result = m3d("refine", str(dmtet), "--prompt", "a red sphere with white dots", "--prior",
                 prior_files[1], *FAST, "--preview", str(preview), "-o", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr.decode()
    assert json.loads(m3d("info", str(out)).stdout)["manifest"]["prompt"].endswith("white dots")
    assert (preview / "refine.png").stat().st_size > 1000


def test_an_interrupted_refine_keeps_its_work_and_resumes(tmp_path, prior_files):
    from conftest import M3D, run

    field = tmp_path / "f.m3d"
    field.write_bytes(checkpoint_to_bytes(_plain_field_checkpoint()))
    out = tmp_path / "run.m3d"
    args = ["--prior", prior_files[1], "--batch", "1", "--resolution", "32", "-o", str(out)]
    process = subprocess.Popen([str(M3D), "refine", str(field), "--grid", "12", "--iters", "10000",
                                "--save-every", "1", *args], stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.monotonic() + 100
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=60) == 130
    saved = checkpoint_from_bytes(out.read_bytes(), str(out))
    done = saved.manifest.lineage[-1].iterations
    assert saved.manifest.optimizer is not None and 1 <= done < 10000
    last = process.stderr.read().decode().strip().splitlines()[-1]
    assert last == (f"m3d refine: interrupted; saved {out} at iteration {done}; continue it "
                    f"with --resume {out}")  # fmt: skip
    again = run([str(M3D), "refine", "--resume", str(out), "--iters", str(done + 1), *args,
                 "--overwrite"])  # fmt: skip
    assert again.returncode == 0, again.stderr.decode()
    assert f"iteration {done + 1}/{done + 1}" in again.stderr.decode()
    resumed = checkpoint_from_bytes(out.read_bytes(), str(out))
    assert resumed.manifest.lineage[-1].iterations == done + 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["FIELD", "--prompt", "a red dragon"], "'dragon' not in the builtin priors' vocabulary"),
        (["FIELD", "--prior", "PIXEL"], "refine needs a latent prior"),
        (["FIELD", "--threshold", "high"], "--threshold 'high': give 'auto' or a number"),
        (["FIELD", "--threshold", "1000"], "that level gives an empty or all-full mesh"),
        (["DMTET", "--grid", "8"], "--grid and --threshold apply to a field checkpoint"),
        (["FIELD", "--save-every", "5"], "--save-every writes the checkpoint to OUTPUT"),
        (["PIXEL"], "is a prior checkpoint"),
    ],
)
def test_refine_refuses_bad_input_in_one_line(args, message, m3d, tmp_path, prior_files):
    field, dmtet = tmp_path / "f.m3d", tmp_path / "d.m3d"
    field.write_bytes(checkpoint_to_bytes(_plain_field_checkpoint()))
    dmtet.write_bytes(checkpoint_to_bytes(_dmtet_checkpoint()))
    names = {"FIELD": str(field), "DMTET": str(dmtet), "PIXEL": prior_files[0]}
    args = [names.get(a, a) for a in args]
    if "--prior" not in args:
        args += ["--prior", prior_files[1]]
    output = [] if "--save-every" in args else ["-o", str(tmp_path / "x.m3d")]
    result = m3d("refine", *args, *FAST, *output, cwd=tmp_path)
    assert result.returncode == 2 and message in result.stderr.decode(), result.stderr.decode()
    assert len(result.stderr.decode().strip().splitlines()) == 1
    assert not (tmp_path / "x.m3d").exists()


def test_eval_scores_a_dmtet_checkpoint_of_a_known_sphere(tmp_path, m3d):
    from m3d.stages.extract import extract

    level = float(F.softplus(torch.tensor(-2.0)))  # the field's density there: radius 0.6
    dmtet = extract(
        _plain_field_checkpoint(), "f.m3d", ExtractConfig(grid=32, threshold=str(level))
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


@pytest.mark.parametrize(
    "prompt",
    [
        "a red cube with white stripes",
        "a blue sphere with yellow dots",
        "a green cylinder with white checks",
    ],
)
def test_the_cpu_volume_texture_can_hold_every_world_pattern(prompt):
    """Fitted to the ground-truth albedo directly, the `cpu` preset's volume texture (its hash
    grid and MLP) shows the pattern to the evaluator: refine's patterns are not capped by it."""
    import trimesh

    from m3d.fields.field import Material
    from m3d.fields.state import hash_config
    from m3d.world.appearance import COLORS, pattern_mask
    from m3d.world.captions import parse
    from m3d.world.evaluate import SurfaceMesh, evaluate, ground_truth
    from m3d.world.objects import OBJECTS, object_mesh

    description = parse(prompt)
    mesh = object_mesh(description.object)
    body = trimesh.Trimesh(mesh.vertices, mesh.faces[mesh.face_part == 0], process=False)
    base = torch.tensor(COLORS[description.color_of(OBJECTS[description.object].main)])
    ink = torch.tensor(COLORS[description.pattern_color])
    coarse = PRESETS["cpu"].coarse
    torch.manual_seed(0)
    texture = Material(hash_config(coarse), coarse.mlp_hidden, coarse.bound_radius)
    optimizer = torch.optim.Adam(texture.parameters(), lr=1e-2)
    for step in range(300):
        points = torch.from_numpy(body.sample(4096, seed=step)).float()
        truth = torch.where(pattern_mask(description.pattern, points)[:, None], ink, base)
        loss = (texture(points) - truth).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    truth_mesh = ground_truth(description)
    fitted = SurfaceMesh(truth_mesh.vertices, truth_mesh.faces, albedo=lambda p: texture(p.float()))
    with torch.no_grad():
        scores = evaluate(fitted, description, samples=4000)
    assert scores.pattern_score > 0.85, scores
