"""The extract stage: a density field to a DMTet surface with its colour and environment."""

import pytest
import torch
from builders import sphere_field_checkpoint

from m3d.errors import InputError
from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.stages.config import ExtractConfig


def _level_radius(level: float) -> float:
    inverse_softplus = float(torch.log(torch.expm1(torch.tensor(level))))
    return 0.5 * (1 - inverse_softplus / 10)


def test_extract_of_a_known_field_gives_its_sphere_and_keeps_colour_and_environment():
    from m3d.stages import extract
    from m3d.stages.surfaces import dmtet_model

    field = sphere_field_checkpoint()
    out = extract.run(field, source="f.m3d", cfg=ExtractConfig(grid=32, threshold="2"))
    loaded = checkpoint_from_bytes(checkpoint_to_bytes(out), "d.m3d")
    assert loaded.manifest.kind == "dmtet" and loaded.manifest.prompt == "a red sphere"
    assert [r.stage for r in loaded.manifest.lineage] == ["coarse", "extract"]
    assert loaded.manifest.lineage[-1].config == {"grid": 32, "threshold": "2"}
    model = dmtet_model(loaded, "d.m3d")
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
    from m3d.stages import extract

    out = extract.run(sphere_field_checkpoint(), source="f.m3d", cfg=ExtractConfig(grid=16))
    assert float(out.manifest.lineage[-1].config["threshold"]) == pytest.approx(auto_threshold(64))


@pytest.mark.parametrize("threshold", ["1000", "-1"])  # empty, all full
def test_extract_refuses_a_level_without_surface(threshold):
    from m3d.stages import extract

    with pytest.raises(InputError, match="--threshold"):
        extract.run(
            sphere_field_checkpoint(),
            source="f.m3d",
            cfg=ExtractConfig(grid=16, threshold=threshold),
        )


def test_extracted_sdf_is_the_distance_to_its_surface():
    from m3d.stages import extract
    from m3d.stages.surfaces import dmtet_model

    out = extract.run(sphere_field_checkpoint(), source="f.m3d", cfg=ExtractConfig(grid=32))
    dmtet = dmtet_model(out, "d.m3d").dmtet
    radius = float(dmtet.surface().vertices.detach().norm(dim=-1).mean())
    level = float(out.manifest.lineage[-1].config["threshold"])
    assert radius == pytest.approx(_level_radius(level), rel=0.02)
    points, sdf = dmtet.positions().detach(), dmtet.sdf.detach()
    cell = float((dmtet.high - dmtet.low).max()) / 32
    exact = points.norm(dim=-1) - radius  # a sphere's signed distance
    near = exact.abs() < 2.5 * cell  # within the band; beyond it, clamped
    assert (sdf - exact)[near].abs().max() < 0.25 * cell
    assert sdf.abs().max() <= 3 * cell + 1e-6
