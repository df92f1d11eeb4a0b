"""Small valid checkpoints of every kind, shared by the tests and the test helper script."""

import torch

from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import Manifest, PriorRef, StageRecord


def _mlp(prefix: str, out: int, hidden: int, inputs: int, g: torch.Generator) -> dict:
    return {
        f"{prefix}.hidden.weight": torch.randn(hidden, inputs, generator=g),
        f"{prefix}.hidden.bias": torch.randn(hidden, generator=g),
        f"{prefix}.out.weight": torch.randn(out, hidden, generator=g),
        f"{prefix}.out.bias": torch.randn(out, generator=g),
    }


def tiny_tensors(kind: str, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    background = _mlp("background", 3, 4, 3, g)
    if kind == "field":
        return {
            "geometry.encoding": torch.randn(64, 2, generator=g),
            **_mlp("geometry.density_albedo", 4, 8, 4, g),
            **_mlp("geometry.normal", 3, 8, 4, g),
            **background,
            "occupancy.density": torch.rand(4, 4, 4, generator=g),
        }
    if kind == "dmtet":
        return {
            "box": torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]),
            "sdf": torch.randn(10, generator=g),
            "deformation": torch.randn(10, 3, generator=g),
            "material.encoding": torch.randn(64, 2, generator=g),
            **_mlp("material.albedo", 3, 8, 4, g),
            **background,
        }
    if kind == "prior":
        return {"denoiser.conv.weight": torch.randn(4, 4, 3, 3, generator=g)}
    raise ValueError(kind)


def tiny_checkpoint(kind: str = "field", seed: int = 0) -> Checkpoint:
    manifest = Manifest(
        kind=kind,
        prompt="a red cube",
        negative_prompt="blurry",
        prior=PriorRef(id="builtin:pixel", sha256="0" * 64),
        seed=seed,
        lineage=(
            StageRecord(
                stage="coarse",
                config={"iters": 2, "t_range": [0.02, 0.98]},
                iterations=2,
                seconds=0.5,
            ),
        ),
    )
    return Checkpoint(manifest=manifest, tensors=tiny_tensors(kind, seed))


def sphere_field_checkpoint(seed: int = 0, rgb_logits=(2.0, -2.0, -2.0)) -> Checkpoint:
    """A fresh coarse field whose MLP outputs are zero: density softplus(10 (1 - |x| / 0.5)),
    albedo sigmoid(`rgb_logits`) everywhere (red by default), i.e. a sphere of known radius at
    any level."""
    from dataclasses import replace

    from m3d.stages.coarse import start_run
    from m3d.stages.config import PRESETS

    cfg = replace(PRESETS["cpu"].coarse, iters=1, batch=1, resolution=16, samples_per_ray=64,
                  occupancy_resolution=16)  # fmt: skip
    run = start_run("a red sphere", cfg, seed=seed, prior_ref=PriorRef("test"))
    with torch.no_grad():
        run.geometry.density_albedo.out.weight.zero_()
        run.geometry.density_albedo.out.bias.copy_(torch.tensor([0.0, *rgb_logits]))
    return run.checkpoint(with_optimizer=False)
