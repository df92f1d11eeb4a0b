"""The safetensors container under every checkpoint, read with `json` and `struct` only.

Layout (little-endian): ``u64 N`` | ``N`` bytes of UTF-8 JSON header | tensor data.
The header maps tensor names to ``{"dtype", "shape", "data_offsets": [begin, end]}`` (offsets
relative to the start of the data) plus ``"__metadata__"``, a str -> str map. Parsing it here,
before the safetensors library sees the bytes, lets every damaged input get a precise message.
"""

import json
import math
import struct
from dataclasses import dataclass

from m3d.errors import CheckpointError, NotACheckpointError

MAX_HEADER_BYTES = 100_000_000  # the safetensors library's own limit

DTYPE_SIZES = {
    "BOOL": 1,
    "U8": 1,
    "I8": 1,
    "F8_E4M3": 1,
    "F8_E5M2": 1,
    "I16": 2,
    "U16": 2,
    "F16": 2,
    "BF16": 2,
    "I32": 4,
    "U32": 4,
    "F32": 4,
    "I64": 8,
    "U64": 8,
    "F64": 8,
}

# Leading bytes of files people pipe in by mistake, and what to call them.
_MAGIC = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"GIF8", "a GIF image"),
    (b"glTF", "a binary glTF (.glb) mesh"),
    (b"ply\n", "a PLY mesh"),
    (b"PK\x03\x04", "a zip archive (a PyTorch .pt/.pth file is one; m3d never loads pickles)"),
    (b"\x1f\x8b", "gzip-compressed data"),
    (b"{", "JSON text (the output of `m3d info`?)"),
)


@dataclass(frozen=True)
class TensorEntry:
    """One tensor as the header describes it."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    begin: int
    end: int


@dataclass(frozen=True)
class Container:
    """A parsed, structurally valid header: metadata and tensor entries, data not yet decoded."""

    metadata: dict[str, str]
    tensors: dict[str, TensorEntry]
    data_start: int


def describe_foreign(data: bytes) -> str | None:
    """Name the kind of file `data` is when it is recognisably not a checkpoint."""
    for magic, name in _MAGIC:
        if data.startswith(magic):
            return name
    if data[:1] == b"\x80" and data[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
        return "a Python pickle (m3d never loads pickles)"
    sample = data[:512]
    if sample and all(32 <= b < 127 or b in (9, 10, 13) for b in sample):
        return "a text file"
    return None


def parse_container(data: bytes, source: str) -> Container:
    """Check the container structure of `data`; raise CheckpointError naming `source` if broken."""
    # 1. Size and header length.
    if len(data) == 0:
        raise CheckpointError(
            f"{source}: input is empty (0 bytes), expected an m3d checkpoint; "
            "if it came from a pipe, the command before it probably failed"
        )
    header_len = struct.unpack("<Q", data[:8])[0] if len(data) >= 8 else None
    looks_like_header = data[8:9] == b"{" and header_len is not None and header_len >= 2
    if not looks_like_header or header_len > MAX_HEADER_BYTES:
        raise NotACheckpointError(f"{source}: {_not_a_checkpoint(data)}")
    if 8 + header_len > len(data):
        raise CheckpointError(
            f"{source}: truncated: its header says {header_len} bytes but only {len(data) - 8} "
            "follow; the file was cut short (interrupted copy or download?)"
        )
    # 2. The JSON header.
    try:
        header = json.loads(data[8 : 8 + header_len].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise NotACheckpointError(f"{source}: {_not_a_checkpoint(data)}") from None
    if not isinstance(header, dict):
        raise NotACheckpointError(
            f"{source}: not an m3d checkpoint (its header is not a JSON object)"
        )
    metadata = header.pop("__metadata__", None) or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise CheckpointError(f"{source}: damaged: '__metadata__' must map strings to strings")
    # 3. Tensor entries and the extent of the data.
    tensors = {name: _entry(name, spec, source) for name, spec in header.items()}
    data_start = 8 + header_len
    available = len(data) - data_start
    needed = max((t.end for t in tensors.values()), default=0)
    if needed > available:
        raise CheckpointError(
            f"{source}: truncated: tensor data ends at byte {data_start + needed} but the input "
            f"has only {len(data)} bytes (interrupted copy or download?)"
        )
    _check_layout(tensors, source)
    if available > needed:
        raise CheckpointError(
            f"{source}: damaged: {available - needed} unexpected bytes follow the tensor data "
            "(were two files concatenated?)"
        )
    return Container(metadata=metadata, tensors=tensors, data_start=data_start)


def _check_layout(tensors: dict[str, TensorEntry], source: str) -> None:
    """The tensors' byte ranges tile the data: back to back from byte 0, no overlap, no gap."""
    position, previous = 0, None
    for entry in sorted(tensors.values(), key=lambda e: (e.begin, e.end, e.name)):
        if entry.begin < position:
            raise CheckpointError(
                f"{source}: damaged: the bytes of tensors '{previous}' and '{entry.name}' overlap "
                f"(data bytes {entry.begin}..{min(position, entry.end)})"
            )
        if entry.begin > position:
            raise CheckpointError(
                f"{source}: damaged: data bytes {position}..{entry.begin} belong to no tensor "
                f"(before tensor '{entry.name}')"
            )
        position, previous = entry.end, entry.name


# Float dtypes and the bits of their exponent: all set means NaN or infinity (for F8_E4M3,
# which has no infinity, the bits of its one NaN pattern but for the sign).
_NONFINITE_MASKS = {
    "F64": ("<u8", 0x7FF0_0000_0000_0000),
    "F32": ("<u4", 0x7F80_0000),
    "F16": ("<u2", 0x7C00),
    "BF16": ("<u2", 0x7F80),
    "F8_E5M2": ("u1", 0x7C),
    "F8_E4M3": ("u1", 0x7F),
}
_CHUNK = 1 << 22  # elements checked at a time, to bound the temporary memory


def nonfinite_count(data: bytes, container: Container, entry: TensorEntry) -> int:
    """How many NaN or infinite values the tensor `entry` holds (0 for integer dtypes); read
    from the raw bytes, without decoding the tensor."""
    import numpy as np

    if entry.dtype not in _NONFINITE_MASKS:
        return 0
    layout, mask = _NONFINITE_MASKS[entry.dtype]
    bits = np.frombuffer(
        data,
        dtype=np.dtype(layout),
        count=math.prod(entry.shape),
        offset=container.data_start + entry.begin,
    )
    mask = bits.dtype.type(mask)
    return sum(
        int(np.count_nonzero((bits[i : i + _CHUNK] & mask) == mask))
        for i in range(0, len(bits), _CHUNK)
    )


def _not_a_checkpoint(data: bytes) -> str:
    what = describe_foreign(data)
    prefix = f"is {what}, " if what else ""
    return f"{prefix}not an m3d checkpoint (m3d checkpoints are safetensors files with a manifest)"


def _entry(name: str, spec: object, source: str) -> TensorEntry:
    where = f"{source}: damaged: tensor '{name}'"
    if not isinstance(spec, dict):
        raise CheckpointError(f"{where} has no dtype/shape/data_offsets record")
    dtype, shape, offsets = spec.get("dtype"), spec.get("shape"), spec.get("data_offsets")
    if dtype not in DTYPE_SIZES:
        raise CheckpointError(f"{where} has unknown dtype {dtype!r}")
    if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise CheckpointError(f"{where} has an invalid shape {shape!r}")
    if (
        not isinstance(offsets, list)
        or len(offsets) != 2
        or not all(isinstance(o, int) for o in offsets)
        or not 0 <= offsets[0] <= offsets[1]
    ):
        raise CheckpointError(f"{where} has invalid data_offsets {offsets!r}")
    size = math.prod(shape) * DTYPE_SIZES[dtype]
    if offsets[1] - offsets[0] != size:
        raise CheckpointError(
            f"{where} spans {offsets[1] - offsets[0]} bytes but {dtype}{list(shape)} needs {size}"
        )
    return TensorEntry(name, dtype, tuple(shape), offsets[0], offsets[1])
