"""A training run's resume point, small enough to commit: its state rounded once.

`compact` keeps everything of a training run's `prior` checkpoint (manifest, optimizer record,
every tensor) with its floating-point tensors in half the bytes: weights and their moving
average in float16 (what the shipped priors are stored in), Adam's moments in bfloat16 (whose
range holds the squared gradients that float16 would flush to zero). `expand` turns it back into
a float32 checkpoint that training.run.from_checkpoint resumes like any other.
"""

from dataclasses import replace

import torch

from m3d.formats.checkpoint import Checkpoint
from m3d.formats.optim import PREFIX


def compact(checkpoint: Checkpoint) -> Checkpoint:
    """The checkpoint with weights in float16 and optimizer moments in bfloat16."""

    def rounded(name: str, value: torch.Tensor) -> torch.Tensor:
        if not value.is_floating_point() or (name.startswith(PREFIX) and name.endswith(".step")):
            return value
        return value.to(torch.bfloat16 if name.startswith(PREFIX) else torch.float16)

    tensors = {name: rounded(name, value) for name, value in checkpoint.tensors.items()}
    return replace(checkpoint, tensors=tensors)


def expand(checkpoint: Checkpoint) -> Checkpoint:
    """A compacted checkpoint's floating-point tensors back in float32."""
    tensors = {
        name: value.float() if value.is_floating_point() else value
        for name, value in checkpoint.tensors.items()
    }
    return replace(checkpoint, tensors=tensors)
