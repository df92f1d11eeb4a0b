"""The fine stage's geometry at its own budget with a perfect teacher: how far can it move?

For a coarse field and its prompt: the field extracted as `m3d refine` extracts it, then the
`cpu` preset's refine (its iterations, views, resolution, cameras, shading modes, learning
rates and normal-consistency weight) with its score replaced by the squared difference between
each view and the same view of the world's true object (posed as `m3d eval` poses it, rendered
with the mesh's own texture and environment), images and coverage alike. What this teacher
cannot reach within the budget no prior reaches: the score's share of what holds the surface
still is the rest. One JSON line per setting with the field's mesh scores and the fitted mesh's.

    .venv/bin/python bench/refine_ceiling.py FIELD PROMPT [--iters N] [--set FIELD=VALUE ...]
"""

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

SCALE = 1000.0  # the image term's weight beside the normal-consistency term's


def main() -> None:
    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.geometry.mesh import Mesh
    from m3d.geometry.mesh_ops import normal_consistency
    from m3d.render.cameras import sample_cameras
    from m3d.render.raster import edge_topology
    from m3d.render.surface import render_surface
    from m3d.stages import extract, refine
    from m3d.stages.config import config_from_dict, config_to_dict, preset_config
    from m3d.stages.sds_loop import shading
    from m3d.world.captions import parse
    from m3d.world.evaluate import evaluate, ground_truth, pose, rotated

    parser = argparse.ArgumentParser()
    parser.add_argument("field")
    parser.add_argument("prompt")
    parser.add_argument("--iters", type=int, default=None)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = preset_config("cpu", "refine")
    for item in args.set:
        key, value = item.split("=", 1)
        cfg = config_from_dict(type(cfg), config_to_dict(cfg) | {key: float(value)}, "--set")
    if args.iters:
        cfg = replace(cfg, iters=args.iters)
    field = read_checkpoint_file(args.field, ("field",))
    dmtet = extract.run(field, preset_config("cpu", "extract"), source=args.field)
    run = refine.start_run(dmtet, args.field, cfg, 0, None)
    model, description = run.model, parse(args.prompt)

    def mesh() -> Mesh:
        with torch.no_grad():
            surface = model.dmtet.surface()
        return Mesh(surface.vertices.double(), surface.faces)

    truth = ground_truth(description)
    start = mesh()
    true_vertices = rotated(truth.vertices, -pose(start, description)).float()  # the mesh's frame
    true_topology = edge_topology(truth.faces)
    before = evaluate(start, description)
    began = time.perf_counter()
    for k in range(cfg.iters):
        generator = torch.Generator().manual_seed(k)
        cameras = sample_cameras(cfg.batch, cfg, generator)
        modes, mix = shading(cfg, generator)
        surface = model.dmtet.surface()
        topology = edge_topology(surface.faces)
        views = (cameras, cfg.resolution, modes, mix)
        out = render_surface(
            surface.vertices, surface.faces, model.material, model.background, *views, topology
        )
        with torch.no_grad():
            teacher = render_surface(
                true_vertices, truth.faces, model.material, model.background, *views, true_topology
            )
        image_loss = (out.images - teacher.images).square().mean()
        image_loss = image_loss + (out.masks - teacher.masks).square().mean()
        smooth = normal_consistency(surface.vertices, surface.faces, topology)
        run.optimizer.zero_grad(set_to_none=True)
        (SCALE * image_loss + cfg.normal_consistency_weight * smooth).backward()
        run.optimizer.step()
    after = evaluate(mesh(), description)
    emit(
        bench="refine_ceiling",
        prompt=args.prompt,
        field=Path(args.field).name,
        set=args.set,
        iters=cfg.iters,
        iou=[round(before.iou, 4), round(after.iou, 4)],
        chamfer=[round(before.chamfer, 4), round(after.chamfer, 4)],
        roughness=[round(before.roughness, 3), round(after.roughness, 3)],
        seconds=round(time.perf_counter() - began, 1),
    )


if __name__ == "__main__":
    main()
