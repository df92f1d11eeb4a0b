"""Checkpoints: one safetensors file whose metadata holds the JSON manifest.

`checkpoint_to_bytes` and `checkpoint_from_bytes` are the only way m3d writes or reads one. Reading
checks, in order: the container (empty, foreign, truncated, damaged), the manifest (format, schema
version, keys), the kind the caller expects, the tensors of that kind, the optimizer state and the
tensors' values (no NaN, no infinity); only then are tensor bytes decoded, by the safetensors
library, which executes no code.
"""

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from m3d.errors import CheckpointError, InputError, M3dError, NotACheckpointError
from m3d.formats.container import nonfinite_count, parse_container, read_container
from m3d.formats.manifest import METADATA_KEY, Manifest, manifest_from_json, manifest_to_json
from m3d.formats.optim import check_optimizer
from m3d.formats.schema import check_tensors

if TYPE_CHECKING:
    import torch

KIND_ARTICLES = {"field": "a field", "dmtet": "a dmtet", "prior": "a prior"}


@dataclass(frozen=True)
class Checkpoint:
    """A manifest and named tensors (CPU, contiguous)."""

    manifest: Manifest
    tensors: Mapping[str, "torch.Tensor"] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.manifest.kind


def checkpoint_to_bytes(checkpoint: Checkpoint) -> bytes:
    """Serialize; the tensors must match the schema of the checkpoint's kind."""
    from safetensors.torch import save

    tensors = {name: t.detach().cpu().contiguous() for name, t in checkpoint.tensors.items()}
    try:
        entries = {name: (dtype_name(t), tuple(t.shape)) for name, t in tensors.items()}
        check_tensors(checkpoint.kind, entries, "internal error, refusing to write")
        check_optimizer(checkpoint.manifest.optimizer, entries, "internal error, refusing to write")
    except CheckpointError as error:  # a bug in the producer, not in the user's input
        raise M3dError(str(error)) from None
    for name, tensor in sorted(tensors.items()):
        if tensor.is_floating_point() and not bool(tensor.isfinite().all()):
            raise M3dError(
                f"refusing to write a checkpoint whose tensor '{name}' holds NaN or infinite values"
            )
    return save(tensors, metadata={METADATA_KEY: manifest_to_json(checkpoint.manifest)})


def read_manifest(
    data: bytes, source: str, *, kinds: tuple[str, ...] | None = None, needed_by: str = ""
) -> tuple[Manifest, dict[str, tuple[str, tuple[int, ...]]]]:
    """Validate `data` as a checkpoint without decoding its tensors into torch; `kinds` are the
    kinds the caller accepts (None: any).

    Checks, in order: the container (empty, foreign, truncated, damaged, overlapping or gapped
    tensor bytes), the manifest, the kind, the tensors of that kind, the optimizer state against
    the parameters it claims, and that no float tensor holds NaN or infinity. Every command reads
    checkpoints through this one validator. Returns the manifest and each tensor's
    (dtype, shape), as `m3d info` shows them.
    """
    # 1. The container and its manifest.
    container = parse_container(data, source)
    text = container.metadata.get(METADATA_KEY)
    if text is None:
        raise NotACheckpointError(
            f"{source}: a safetensors file but not an m3d checkpoint (no '{METADATA_KEY}' metadata)"
        )
    manifest = manifest_from_json(text, source)
    # 2. The kind the caller needs, then the tensors of that kind.
    if kinds is not None and manifest.kind not in kinds:
        wanted = " or ".join(KIND_ARTICLES[k] for k in kinds)
        by = f"{needed_by} needs" if needed_by else "expected"
        raise CheckpointError(
            f"{source}: is {KIND_ARTICLES[manifest.kind]} checkpoint, but {by} {wanted} checkpoint"
        )
    entries = {name: (e.dtype, e.shape) for name, e in container.tensors.items()}
    check_tensors(manifest.kind, entries, source)
    # 3. The optimizer state against the parameters it names.
    check_optimizer(manifest.optimizer, entries, source)
    # 4. Values: a NaN or infinity anywhere would spread through every later stage.
    for name, entry in sorted(container.tensors.items()):
        bad = nonfinite_count(data, container, entry)
        if bad:
            raise CheckpointError(
                f"{source}: damaged: tensor '{name}' holds {bad} NaN or infinite value"
                f"{'s' if bad > 1 else ''} (of {math.prod(entry.shape)}); the run that wrote it "
                "diverged: use an earlier save, or rerun with a lower learning rate"
            )
    return manifest, entries


def checkpoint_from_bytes(
    data: bytes, source: str, *, kinds: tuple[str, ...] | None = None, needed_by: str = ""
) -> Checkpoint:
    """Parse and validate a checkpoint (`read_manifest`), then decode its tensors; `kinds` are
    the kinds the caller accepts."""
    from safetensors.torch import load

    manifest, _ = read_manifest(data, source, kinds=kinds, needed_by=needed_by)
    return Checkpoint(manifest=manifest, tensors=load(data))


def read_checkpoint_file(
    path: str | Path, kinds: tuple[str, ...] | None = None, needed_by: str = ""
) -> Checkpoint:
    """Read and validate the checkpoint file at `path` (see `checkpoint_from_bytes`)."""
    return checkpoint_from_bytes(read_file(path), str(path), kinds=kinds, needed_by=needed_by)


def read_file(path: str | Path) -> bytes:
    """The bytes of the checkpoint file at `path`, read no further than its header says they
    go (`read_container`: /dev/zero is no endless read); a missing, directory or unreadable
    path is an InputError."""
    try:
        with open(path, "rb") as file:
            return read_container(file, str(path))
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a checkpoint file") from None
    except PermissionError:
        raise InputError(f"{path}: permission denied") from None


def dtype_name(tensor: "torch.Tensor") -> str:
    """The safetensors dtype name of a torch tensor (``F32``, ``I64``, ...)."""
    import torch

    names = {
        torch.float32: "F32",
        torch.float16: "F16",
        torch.bfloat16: "BF16",
        torch.float64: "F64",
        torch.int64: "I64",
        torch.int32: "I32",
        torch.int16: "I16",
        torch.int8: "I8",
        torch.uint8: "U8",
        torch.bool: "BOOL",
    }
    if tensor.dtype not in names:
        raise CheckpointError(f"cannot store a tensor of dtype {tensor.dtype} in a checkpoint")
    return names[tensor.dtype]
