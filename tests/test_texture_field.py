"""The volume texture (hash grid and MLP) that the refine stage optimises."""

import pytest
import torch

from m3d.stages.config import PRESETS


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
    from m3d.geometry.mesh import Mesh
    from m3d.world.appearance import COLORS, pattern_mask
    from m3d.world.captions import parse
    from m3d.world.evaluate import evaluate, ground_truth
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
    fitted = Mesh(truth_mesh.vertices, truth_mesh.faces, albedo=lambda p: texture(p.float()))
    with torch.no_grad():
        scores = evaluate(fitted, description, samples=4000)
    assert scores.pattern_score > 0.85, scores
