"""Camera and light sampling (paper appendix), view labels, rays and clip-space matrices."""

import json
import math

import pytest
import torch

from m3d.render.cameras import (
    CLOSEUP_CAMERAS,
    COARSE_CAMERAS,
    Cameras,
    camera_records,
    orbit_cameras,
    sample_cameras,
    view_label,
)


def sample(n=4000, distribution=COARSE_CAMERAS, seed=0) -> Cameras:
    return sample_cameras(n, distribution, torch.Generator().manual_seed(seed))


def _uniform_ok(values: torch.Tensor, low: float, high: float) -> None:
    """In range, and mean and spread of U(low, high) within sampling error (4000 draws)."""
    assert values.min() >= low and values.max() <= high
    width = high - low
    assert abs(values.mean().item() - (low + high) / 2) < 0.03 * width
    assert abs(values.std().item() - width / math.sqrt(12)) < 0.03 * width


def test_camera_parameters_follow_the_paper_distributions():
    cams = sample()
    _uniform_ok(cams.elevation, -10.0, 90.0)
    _uniform_ok(cams.azimuth, -180.0, 180.0)
    _uniform_ok(cams.distance, 1.5, 2.0)
    _uniform_ok(cams.focal, 0.7, 1.35)
    _uniform_ok(sample(distribution=CLOSEUP_CAMERAS).focal, 1.2, 1.8)
    assert torch.allclose(cams.position.norm(dim=-1), cams.distance, atol=1e-5)


def test_light_angle_to_camera_and_distance():
    cams = sample()
    cosine = torch.nn.functional.cosine_similarity(cams.light_position, cams.position, dim=-1)
    angle = torch.rad2deg(torch.acos(cosine.clamp(-1, 1)))
    _uniform_ok(angle, 0.0, 60.0 + 1e-3)
    _uniform_ok(cams.light_position.norm(dim=-1), 0.8, 1.5 + 1e-5)
    # The light turns around the camera direction in every direction, not only in one plane.
    up_component = (
        cams.light_position[:, 2] / cams.light_position.norm(dim=-1)
        - cams.position[:, 2] / cams.distance
    )
    assert (up_component > 0.05).float().mean() > 0.2 and (
        up_component < -0.05
    ).float().mean() > 0.2


@pytest.mark.parametrize(
    ("azimuth", "elevation", "label"),
    [
        (0, 0, "front"),
        (44.9, 30, "front"),
        (-44.9, 0, "front"),
        (45, 0, "side"),
        (-90, 0, "side"),
        (135, 0, "side"),
        (135.1, 0, "back"),
        (180, 0, "back"),
        (-179, 0, "back"),
        (360, 0, "front"),
        (0, 60, "front"),
        (0, 60.1, "overhead"),
        (180, 89, "overhead"),
    ],
)
def test_view_labels(azimuth, elevation, label):
    assert view_label(float(azimuth), float(elevation)) == label


def test_sampled_view_labels_cover_all_views_in_dreamfusion_proportions():
    cams = sample()
    labels = cams.view_labels()
    overhead = (cams.elevation > 60).sum().item() / len(cams)
    assert labels.count("overhead") == (cams.elevation > 60).sum().item()
    assert abs(overhead - 0.3) < 0.03  # 30 of the 100 degrees of elevation
    front = labels.count("front") / len(labels)
    assert abs(front - 0.7 * 0.25) < 0.03  # a quarter of the azimuths, below 60 degrees


def test_same_seed_same_cameras_other_seed_other_cameras():
    a, b, c = sample(16, seed=7), sample(16, seed=7), sample(16, seed=8)
    for name in Cameras.__dataclass_fields__:
        assert torch.equal(getattr(a, name), getattr(b, name))
        assert not torch.equal(getattr(a, name), getattr(c, name))


def test_cameras_look_at_the_origin_with_z_up_and_orthonormal_axes():
    cams = Cameras(
        *(
            torch.cat([getattr(sample(64), n), getattr(orbit_cameras(4, elevation=90.0), n)])
            for n in Cameras.__dataclass_fields__
        )
    )
    c2w = cams.camera_to_world()
    rotation = c2w[:, :3, :3]
    assert torch.allclose(
        rotation.transpose(1, 2) @ rotation, torch.eye(3).expand(len(cams), 3, 3), atol=1e-5
    )
    assert torch.allclose(torch.linalg.det(rotation), torch.ones(len(cams)), atol=1e-5)
    forward = -rotation[:, :, 2]
    assert torch.allclose(forward, -cams.position / cams.distance[:, None], atol=1e-5)
    not_overhead = cams.elevation < 89.0
    assert (rotation[not_overhead, 2, 1] > 0).all(), "camera up has a positive world-Z component"
    assert torch.allclose(
        c2w @ cams.world_to_camera(), torch.eye(4).expand(len(cams), 4, 4), atol=1e-5
    )


def test_front_camera_sits_on_plus_x():
    front = orbit_cameras(1, elevation=0.0, distance=2.0)
    assert torch.allclose(front.position, torch.tensor([[2.0, 0.0, 0.0]]), atol=1e-6)


@pytest.mark.parametrize(("height", "width"), [(5, 7), (8, 8), (3, 12)])
def test_rays_through_pixel_centres_project_back_onto_their_pixels(height, width):
    cams = sample(6, seed=2)
    rays = cams.rays(height, width)
    assert torch.allclose(rays.directions.norm(dim=-1), torch.ones(6, height, width), atol=1e-5)
    assert torch.allclose(rays.origins, cams.position[:, None, None, :].expand_as(rays.origins))
    depth = torch.rand(6, height, width, 1, generator=torch.Generator().manual_seed(0)) * 2.5 + 0.3
    points = rays.origins + depth * rays.directions
    homogeneous = torch.cat([points, torch.ones_like(depth)], dim=-1)
    clip = torch.einsum("bij,bhwj->bhwi", cams.mvp(height, width), homogeneous)
    ndc = clip[..., :3] / clip[..., 3:]
    u, v = (ndc[..., 0] + 1) / 2 * width, (1 - ndc[..., 1]) / 2 * height
    rows, cols = torch.meshgrid(
        torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij"
    )
    assert torch.allclose(u, cols.expand_as(u), atol=1e-3)
    assert torch.allclose(v, rows.expand_as(v), atol=1e-3)
    assert ((ndc[..., 2] > -1) & (ndc[..., 2] < 1)).all(), (
        "points in front of the camera lie inside the depth range"
    )


def test_focal_multiplier_is_in_units_of_the_image_width():
    cams = orbit_cameras(1, focal=1.25)
    rays = cams.rays(1, 100)  # one row of 100 pixels
    w2c = cams.world_to_camera()[0, :3, :3]
    local = rays.directions[0, 0] @ w2c.T  # camera-space directions
    slope = local[:, 0] / -local[:, 2]
    expected = (torch.arange(100) + 0.5 - 50) / (1.25 * 100)
    assert torch.allclose(slope, expected, atol=1e-5)


def test_orbit_starts_at_the_front_and_is_evenly_spaced():
    cams = orbit_cameras(8, elevation=20.0)
    assert cams.view_labels() == ["front", "side", "side", "side", "back", "side", "side", "side"]
    step = cams.azimuth.diff() % 360.0
    assert torch.allclose(step, torch.full((7,), 45.0))
    assert torch.allclose(cams.light_position, cams.position)


@pytest.mark.gpu
def test_cameras_on_cuda_match_cpu():
    cams = sample(4, seed=1)
    cpu, gpu = cams.rays(6, 6), cams.to("cuda").rays(6, 6)
    assert torch.allclose(cpu.directions, gpu.directions.cpu(), atol=1e-5)
    assert torch.allclose(cams.mvp(6, 6), cams.to("cuda").mvp(6, 6).cpu(), atol=1e-5)


def test_camera_records_are_json_ready_rows_of_the_batch():
    cams = sample(3, seed=4)
    records = camera_records(cams, 64)
    assert [r["index"] for r in records] == [0, 1, 2]
    assert [r["view"] for r in records] == cams.view_labels()
    assert records[1]["resolution"] == 64 and records[1]["azimuth"] == cams.azimuth[1].item()
    assert records[2]["mvp"] == cams.mvp(64, 64)[2].tolist()
    assert json.loads(json.dumps(records)) == records
