"""Extract: a coarse field's density as an SDF on a deformable tetrahedral grid (Magic3D §4.2).

A first pass over the field's bounding cube finds the iso-level (automatic, or given) and the
tight box that holds the density above it; a grid of `grid`³ cells is fitted to the box and each
vertex gets SDF = clamp(level − density, −1, 1) (negative inside: the known-good
initialization), then the signed distance to that SDF's surface (m3d.geometry.dmtet
.distance_sdf: the same surface, with values a refine's learning rate moves by world units
rather than across a clamp). The coarse colour branch becomes the volume texture and the
environment map is kept. A level that gives no surface is an input error that suggests --threshold.

`resolve` reads what a caller gives (the input, a preset, --grid and --threshold); `run` is the
stage: what `m3d extract` (and `m3d refine` given a field) calls.
"""

from dataclasses import dataclass

import torch

from m3d.errors import InputError
from m3d.fields.dmtet_state import MeshModel, mesh_tensors
from m3d.fields.field import Background, Material
from m3d.fields.state import load_field
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import Manifest, StageRecord
from m3d.geometry.dmtet import DMTet, distance_sdf
from m3d.geometry.isosurface import auto_threshold, tight_box
from m3d.stages import request as inputs
from m3d.stages.collapse import refuse_collapsed
from m3d.stages.config import CoarseConfig, ExtractConfig, check, config_to_dict
from m3d.stages.lineage import stage_config


@dataclass(frozen=True)
class Extraction:
    """An extraction to run: the field checkpoint, the settings, the input's name."""

    input: Checkpoint
    cfg: ExtractConfig
    source: str


def resolve(given: inputs.Given) -> Extraction:
    """The extraction `given` asks for: its input (a field checkpoint) with the preset's
    settings and the options given."""
    cfg = inputs.new_config("extract", given)
    at = inputs.opened(given, "extract", ("field",), ("field",))
    return Extraction(at.input, cfg, at.source)


@torch.no_grad()
def run(checkpoint: Checkpoint, cfg: ExtractConfig, *, source: str = "<stdin>") -> Checkpoint:
    """The `dmtet` checkpoint of a `field` checkpoint (`source` names it in messages)."""
    if checkpoint.manifest.kind != "field":
        raise InputError(
            f"{source}: is a {checkpoint.manifest.kind} checkpoint; extract takes a field "
            "checkpoint (from m3d coarse)"
        )
    check(cfg)
    refuse_collapsed(checkpoint, source, "extract")
    coarse = stage_config(checkpoint.manifest, "coarse", CoarseConfig, source)
    geometry, background, _ = load_field(coarse, checkpoint.tensors, source)
    geometry.eval()
    threshold = cfg.threshold if cfg.threshold == "auto" else float(cfg.threshold)
    level, low, high = tight_box(
        geometry.density,
        coarse.bound_radius,
        threshold,
        auto_level=auto_threshold(coarse.samples_per_ray),
    )
    dmtet = DMTet(cfg.grid, low, high)
    density = torch.cat([geometry.density(p) for p in dmtet.rest_positions.split(2**16)])
    dmtet.sdf.copy_((level - density).clamp(-1, 1))
    faces = len(dmtet.surface().faces)
    if faces == 0:
        raise InputError(
            f"{source}: the density level {level:g} gives no surface on a {cfg.grid}-cell grid; "
            "pass --threshold with a lower value (or a finer --grid)"
        )
    dmtet.sdf.copy_(distance_sdf(dmtet))  # the same surface; the refine's steps in world units
    kept = Background(background.hidden.out_features)
    kept.load_state_dict(background.state_dict())
    model = MeshModel(dmtet, Material.of_geometry(geometry), kept)
    manifest = checkpoint.manifest
    resolved = config_to_dict(cfg) | {"threshold": f"{level:.6g}"}
    lineage = (*manifest.lineage, StageRecord("extract", resolved))
    return Checkpoint(
        Manifest(
            kind="dmtet",
            prompt=manifest.prompt,
            negative_prompt=manifest.negative_prompt,
            prior=manifest.prior,
            seed=manifest.seed,
            lineage=lineage,
        ),
        mesh_tensors(model),
    )
