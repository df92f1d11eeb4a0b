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
