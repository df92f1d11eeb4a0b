"""Volume rendering over packed ray samples, the occupancy grid, and the coarse field."""

import math

import torch
from torch import nn

from m3d.fields.field import Background, Geometry
from m3d.fields.hashgrid import HashGridConfig
from m3d.geometry.occupancy import OccupancyGrid
from m3d.render.cameras import Cameras
from m3d.render.volume import render_volume, sphere_interval
from m3d.stages.config import PRESETS

PAPER = PRESETS["paper"].coarse


class Ball(nn.Module):
    """Density `sigma` inside a ball of radius `r` at the origin, a fixed albedo."""

    def __init__(self, sigma: float, r: float = 0.5) -> None:
        super().__init__()
        self.sigma, self.r = nn.Parameter(torch.tensor(sigma)), r

    def density(self, points):
        return (points.norm(dim=-1) < self.r).float() * self.sigma

    def forward(self, points):
        from m3d.fields.field import FieldSample

        n = points.shape[0]
        albedo = torch.tensor([0.8, 0.2, 0.1]).expand(n, 3)
        return FieldSample(self.density(points), albedo, nn.functional.normalize(points, dim=-1))


class Black(nn.Module):
    def forward(self, directions):
        return torch.zeros_like(directions)


def _front_camera(focal=1.0):
    zero = torch.zeros(1)
    return Cameras(zero, zero, torch.tensor([2.0]), torch.tensor([focal]), torch.zeros(1, 3))


def test_sphere_interval():
    near, far = sphere_interval(torch.tensor([[3.0, 0, 0]]), torch.tensor([[-1.0, 0, 0]]), 2.0)
    assert torch.allclose(near, torch.tensor([1.0])) and torch.allclose(far, torch.tensor([5.0]))
    _, far = sphere_interval(torch.tensor([[3.0, 3, 0]]), torch.tensor([[-1.0, 0, 0]]), 2.0)
    assert far < 0, "a ray that misses"


def test_opacity_through_a_ball_matches_beer_lambert():
    ball = Ball(sigma=2.0)
    out = render_volume(
        ball, Black(), _front_camera(), 9, torch.Generator().manual_seed(0), samples_per_ray=2048
    )
    centre = out.opacity[0, 4, 4]
    assert abs(centre - (1 - math.exp(-2.0 * 1.0))) < 5e-3, "path length 1 through the centre"
    assert out.opacity[0, 0, 0] < 1e-6, "a corner ray misses the ball"
    # Expected depth: entry at 1.5 plus the mean of s ~ 2 exp(-2 s) on [0, 1].
    expected = 1.5 + 0.5 - math.exp(-2) / (1 - math.exp(-2))
    assert abs(out.depth[0, 4, 4] / centre - expected) < 5e-3
    colour = out.images[0, 4, 4] / centre
    assert torch.allclose(colour, torch.tensor([0.8, 0.2, 0.1]), atol=1e-3)


def test_opacity_gradient_matches_finite_differences():
    def opacity(sigma):
        ball = Ball(sigma)
        out = render_volume(
            ball, Black(), _front_camera(), 5, torch.Generator().manual_seed(0), samples_per_ray=256
        )
        return out.opacity.sum(), ball

    total, ball = opacity(1.5)
    total.backward()
    numeric = (opacity(1.5 + 1e-3)[0] - opacity(1.5 - 1e-3)[0]) / 2e-3
    assert abs(ball.sigma.grad - numeric) < 1e-2 * abs(numeric)


def test_occupancy_filter_keeps_the_image_and_drops_empty_samples():
    ball = Ball(sigma=30.0)
    grid = OccupancyGrid(32, 2.0, PAPER.occupancy_init, PAPER.occupancy_decay)
    for seed in range(8):  # 20 * 0.6^8 = 0.34: empty cells fall below the threshold 0.01 / step
        grid.update(ball.density, torch.Generator().manual_seed(seed))
    args = (ball, Black(), _front_camera(), 16, torch.Generator().manual_seed(0))
    full = render_volume(*args, samples_per_ray=512)
    args = (ball, Black(), _front_camera(), 16, torch.Generator().manual_seed(0))
    skipped = render_volume(*args, occupancy=grid, samples_per_ray=512)
    assert skipped.samples < full.samples / 4
    assert torch.allclose(skipped.images, full.images, atol=1e-4)


def test_the_coarse_field_starts_as_a_blob_at_the_origin_and_learns():
    shape = (
        PAPER.mlp_hidden,
        PAPER.bound_radius,
        PAPER.density_bias_scale,
        PAPER.density_bias_radius,
    )
    geometry = Geometry(HashGridConfig(4, 10, 2, 4, 32), *shape)
    centre, outside = geometry.density(torch.tensor([[0.0, 0, 0], [1.5, 0, 0]]))
    assert centre > 5 and outside < 1e-3, "softplus(10 (1 - |x| / 0.5)) before any training"
    out = render_volume(
        geometry,
        Background(PAPER.background_hidden),
        _front_camera(),
        8,
        torch.Generator().manual_seed(0),
        samples_per_ray=128,
    )
    out.images.mean().backward()
    assert geometry.encoding.table.grad.abs().sum() > 0
    assert geometry.density_albedo.hidden.weight.grad.abs().sum() > 0


def test_a_backdrop_replaces_the_environment_map_behind_the_views_it_picks():
    from m3d.render.backdrop import Backdrop

    class Grey(nn.Module):
        def __init__(self):
            super().__init__()
            self.level = nn.Parameter(torch.tensor(0.5))

        def forward(self, directions):
            return self.level.expand(directions.shape[0], 3)

    zero = torch.zeros(2)
    cameras = Cameras(zero, zero, torch.full((2,), 2.0), torch.ones(2), torch.zeros(2, 3))
    ball, sky = Ball(sigma=50.0), Grey()
    colors = torch.tensor([[0.1, 0.9, 0.3], [0.7, 0.7, 0.7]])
    backdrop = Backdrop(torch.tensor([True, False]), colors)
    out = render_volume(
        ball,
        sky,
        cameras,
        9,
        torch.Generator().manual_seed(0),
        samples_per_ray=512,
        backdrop=backdrop,
    )
    assert torch.allclose(out.images[0, 0, 0], colors[0]), "the picked view: its solid colour"
    assert torch.allclose(out.images[1, 0, 0], torch.full((3,), 0.5)), "the other: the map"
    plain = render_volume(
        ball, sky, cameras, 9, torch.Generator().manual_seed(0), samples_per_ray=512
    )
    assert torch.equal(out.images[1], plain.images[1]) and torch.equal(out.opacity, plain.opacity)
    # Behind the ball (opaque at the centre) the backdrop barely shows; the map learns only
    # from the views it is seen in.
    assert torch.allclose(out.images[0, 4, 4], torch.tensor([0.8, 0.2, 0.1]), atol=1e-3)
    out.images[0].sum().backward()
    assert sky.level.grad is None or sky.level.grad == 0
    assert Backdrop.draw(4, 0.0, torch.Generator()) is None
    drawn = Backdrop.draw(4000, 0.5, torch.Generator().manual_seed(1))
    assert 0.45 < drawn.chosen.float().mean() < 0.55 and drawn.colors.shape == (4000, 3)
