"""The safetensors container under every checkpoint, read with `json` and `struct` only.

Layout (little-endian): ``u64 N`` | ``N`` bytes of UTF-8 JSON header | tensor data.
The header maps tensor names to ``{"dtype", "shape", "data_offsets": [begin, end]}`` (offsets
relative to the start of the data) plus ``"__metadata__"``, a str -> str map. Parsing it here,
before the safetensors library sees the bytes, lets every damaged input get a precise message.
"""

import json
import math
import os
import stat
import struct
from dataclasses import dataclass
from io import BufferedIOBase

from m3d.errors import CheckpointError, M3dError, NotACheckpointError
from m3d.formats import json_text

MAX_HEADER_BYTES = 100_000_000  # the safetensors library's own limit
SNIFF_BYTES = 512  # what is read to say what a file that is no checkpoint is
TRAILING_BYTES = 1 << 20  # how much of what follows the tensor data is read to count it
_READ_CHUNK = 1 << 26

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
    header_len = _header_length(data)
    if header_len is None:
        raise NotACheckpointError(f"{source}: {_not_a_checkpoint(data)}")
    if 8 + header_len > len(data):
        raise CheckpointError(
            f"{source}: truncated: its header says {header_len} bytes but only {len(data) - 8} "
            "follow; the file was cut short (interrupted copy or download?)"
        )
    # 2. The JSON header, then its tensor entries.
    metadata, tensors = _header(data, header_len, source)
    # 3. The extent of the data.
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
        raise CheckpointError(_trailing(source, str(available - needed)))
    return Container(metadata=metadata, tensors=tensors, data_start=data_start)


def read_container(file: BufferedIOBase, source: str) -> bytes:
    """The bytes of the checkpoint in `file`, read no further than its header says they go.

    What is no checkpoint is recognised in its first bytes (so `/dev/zero` or `/dev/urandom`
    is refused after 520 bytes); a header over MAX_HEADER_BYTES is never read; after the tensor
    data the header declares, at most TRAILING_BYTES more are read (a longer tail is refused
    here, a shorter one by `parse_container`, which says how long it is). `parse_container`
    then checks the bytes returned as it checks any."""
    size = _regular_size(file)
    head = _read(file, 8 + SNIFF_BYTES, source)
    header_len = _header_length(head)
    if header_len is None:
        return head
    data = head + _read(file, 8 + header_len - len(head), source)
    if len(data) < 8 + header_len:
        return data  # cut short inside the header
    try:
        _, tensors = _header(data, header_len, source)
    except CheckpointError:
        return data  # parse_container says what is wrong with the header
    total = 8 + header_len + max((t.end for t in tensors.values()), default=0)
    if size is not None:  # a file: read again from its start, in one piece up to its end
        if size > total + TRAILING_BYTES:
            raise CheckpointError(_trailing(source, f"{size - total}"))
        file.seek(-len(data), os.SEEK_CUR)
        try:
            return file.read(size)
        except MemoryError:
            raise M3dError(f"{source}: not enough memory to read its {size} bytes") from None
    data += _read(file, total + TRAILING_BYTES - len(data), source)
    if len(data) == total + TRAILING_BYTES and _read(file, 1, source):
        raise CheckpointError(_trailing(source, f"more than {TRAILING_BYTES}"))
    return data


def _header_length(data: bytes) -> int | None:
    """The header length the first 8 bytes give, if what follows them starts like a header."""
    if len(data) < 9 or data[8:9] != b"{":
        return None
    length = struct.unpack("<Q", data[:8])[0]
    return length if 2 <= length <= MAX_HEADER_BYTES else None


def _header(data: bytes, header_len: int, source: str):
    """The metadata and tensor entries of the JSON header in `data`."""
    try:
        header = json_text.loads(data[8 : 8 + header_len].decode("utf-8"))
    except json_text.TooDeep:
        raise CheckpointError(
            f"{source}: damaged: its header nests JSON deeper than {json_text.MAX_DEPTH} levels"
        ) from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise NotACheckpointError(f"{source}: {_not_a_checkpoint(data)}") from None
    if not isinstance(header, dict):
        raise NotACheckpointError(
            f"{source}: not an m3d checkpoint (its header is not a JSON object)"
        )
    metadata = header.pop("__metadata__", None) or {}
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise CheckpointError(f"{source}: damaged: '__metadata__' must map strings to strings")
    return metadata, {name: _entry(name, spec, source) for name, spec in header.items()}


def _trailing(source: str, count: str) -> str:
    return (
        f"{source}: damaged: {count} unexpected bytes follow the tensor data "
        "(were two files concatenated?)"
    )


def _regular_size(file: BufferedIOBase) -> int | None:
    """What is left to read of `file` if it is a regular file, else None (a pipe, a device,
    an in-memory stream)."""
    try:
        info = os.fstat(file.fileno())
        return info.st_size - file.tell() if stat.S_ISREG(info.st_mode) else None
    except (AttributeError, OSError, ValueError):
        return None


def _read(file: BufferedIOBase, count: int, source: str) -> bytes:
    """Up to `count` bytes of `file` (fewer at its end), read in pieces: a count a header
    declares is not allocated before the bytes are there."""
    chunks, left = [], count
    try:
        while left > 0:
            chunk = file.read(min(left, _READ_CHUNK))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
        return chunks[0] if len(chunks) == 1 else b"".join(chunks)
    except MemoryError:
        raise M3dError(f"{source}: not enough memory to read it ({count} bytes declared)") from None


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
