"""The coarse field's surface regularizers: the orientation loss and the tie between the
predicted normals and the density's own."""

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F
from builders import small_coarse_config, tiny_pixel_prior

from m3d.render import regularizers
from m3d.render.volume import Samples
from m3d.stages.coarse import optimize, start_run


def _ball_density(points):
    """The density of a ball of radius 0.5 (the coarse field's initial blob)."""
    return F.softplus(10 * (1 - points.norm(dim=-1) / 0.5))


def _samples(points, normals, directions, weights=None):
    weights = torch.full((len(points),), 0.5) if weights is None else weights
    return Samples(points, weights, normals, directions, rays=len(points))


def test_the_orientation_loss_counts_only_normals_that_face_away_from_the_camera():
    directions = torch.tensor([[1.0, 0.0, 0.0]]).expand(4, 3)
    towards = -directions
    assert float(regularizers.orientation(_samples(torch.zeros(4, 3), towards, directions))) == 0
    away = _samples(torch.zeros(4, 3), directions, directions, torch.tensor([0.5, 0.5, 0, 1.0]))
    assert float(regularizers.orientation(away)) == pytest.approx(2.0 / 4)  # Σ w · 1², over rays
    tilted = F.normalize(torch.tensor([[1.0, 1.0, 0.0]]), dim=-1).expand(4, 3)
    half = regularizers.orientation(_samples(torch.zeros(4, 3), tilted, directions))
    assert float(half) == pytest.approx(0.5 * 0.5)  # w · cos(45°)², per ray


def test_the_normal_tie_is_zero_for_the_densitys_own_normals_and_reaches_the_density():
    g = torch.Generator().manual_seed(0)
    points = F.normalize(torch.randn(256, 3, generator=g), dim=-1) * 0.45  # near its surface
    outward = F.normalize(points, dim=-1)
    directions = -outward
    ties = {}
    for name, normals in [("own", outward), ("flipped", -outward)]:
        samples = _samples(points, normals, directions)
        ties[name] = float(regularizers.normal_tie(_ball_density, samples, 512, 0.01, g))
    assert ties["own"] < 1e-3 and ties["flipped"] == pytest.approx(4.0, abs=1e-2)
    scale = torch.ones((), requires_grad=True)  # the density's own parameter

    def scaled(p):
        return _ball_density(p * scale)

    samples = _samples(points, outward + 0.3, directions)
    regularizers.normal_tie(scaled, samples, 512, 0.01, g).backward()
    assert scale.grad is not None
    empty = _samples(points, outward, directions, torch.zeros(256))
    assert float(regularizers.normal_tie(_ball_density, empty, 64, 0.01, g)) == 0


def test_a_coarse_run_with_the_regularizers_reports_and_records_them():
    cfg = small_coarse_config(iters=2, orientation_weight=100.0, normal_tie_weight=10.0)
    events = []
    run = optimize(
        start_run("a red cube", cfg, seed=0, prior_ref=None), tiny_pixel_prior(), events.append
    )
    assert {"orientation", "normal_tie"} <= set(events[-1].metrics)
    assert all(e.metrics["normal_tie"] > 0 for e in events)
    record = run.checkpoint(with_optimizer=False).manifest.lineage[-1].config
    assert record["orientation_weight"] == 100.0 and record["normal_tie_weight"] == 10.0
    plain = optimize(
        start_run(
            "a red cube",
            replace(cfg, orientation_weight=0.0, normal_tie_weight=0.0),
            seed=0,
            prior_ref=None,
        ),
        tiny_pixel_prior(),
    )
    assert not torch.equal(plain.geometry.encoding.table, run.geometry.encoding.table)
