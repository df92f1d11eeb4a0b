"""Cache entries: one safetensors file of named tensors, written atomically (m3d.formats.atomic),
read back as it was or not at all (a missing or damaged entry is None: it is made again)."""

from pathlib import Path

from safetensors import SafetensorError
from safetensors.torch import load_file, save

from m3d.formats.atomic import atomic_write


def read_cached(file: Path):  # -> dict[str, torch.Tensor] | None
    """The tensors of a cache entry, or None when it is missing or damaged."""
    try:
        return load_file(file) if file.is_file() else None
    except (SafetensorError, OSError):
        return None


def write_cached(file: Path, tensors: dict) -> None:
    """Write a cache entry (its folder made if needed), replacing any entry there."""
    file.parent.mkdir(parents=True, exist_ok=True)
    contiguous = {name: tensor.contiguous() for name, tensor in tensors.items()}
    atomic_write(file, save(contiguous), overwrite=True)
