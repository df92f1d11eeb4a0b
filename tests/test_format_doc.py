"""A reader written from docs/checkpoint-format.md alone, with `json` and `struct`."""

import json
import math
import struct
from pathlib import Path

from builders import tiny_checkpoint

from m3d.formats.checkpoint import checkpoint_to_bytes

SIZES = {
    "F32": 4,
    "F16": 2,
    "BF16": 2,
    "F64": 8,
    "I64": 8,
    "I32": 4,
    "I16": 2,
    "I8": 1,
    "U8": 1,
    "BOOL": 1,
}
FORMATS = {
    "F32": "f",
    "F64": "d",
    "I64": "q",
    "I32": "i",
    "I16": "h",
    "I8": "b",
    "U8": "B",
    "BOOL": "?",
}
DOC = Path(__file__).parents[1] / "docs" / "checkpoint-format.md"


def read_by_the_document(path: Path) -> tuple[dict, dict[str, tuple[list[int], list]]]:
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n].decode("utf-8"))
    manifest = json.loads(header.pop("__metadata__")["m3d.manifest"])
    start = 8 + n
    tensors = {}
    for name, record in header.items():
        begin, end = record["data_offsets"]
        count = math.prod(record["shape"])
        assert end - begin == count * SIZES[record["dtype"]]
        values = struct.unpack(
            f"<{count}{FORMATS[record['dtype']]}", data[start + begin : start + end]
        )
        tensors[name] = (record["shape"], list(values))
    assert start + max(r["data_offsets"][1] for r in header.values()) == len(data)
    return manifest, tensors


def test_document_describes_every_manifest_key_and_tensor():
    text = DOC.read_text()
    checkpoint = tiny_checkpoint("field")
    manifest = json.loads(json.dumps(checkpoint.manifest, default=vars))
    for key in manifest:
        assert f"| `{key}` |" in text, key
    for key in manifest["lineage"][0]:
        assert f"| `{key}` |" in text, key
    for name in checkpoint.tensors:
        documented = name if f"`{name}`" in text else name.rsplit(".", 2)[0] + ".*"
        assert f"`{documented}`" in text, name


def test_a_json_and_struct_reader_gets_the_same_checkpoint(tmp_path):
    checkpoint = tiny_checkpoint("dmtet", seed=5)
    path = tmp_path / "x.m3d"
    path.write_bytes(checkpoint_to_bytes(checkpoint))
    manifest, tensors = read_by_the_document(path)
    assert manifest["format"] == "m3d-checkpoint" and manifest["schema_version"] == 1
    assert manifest["kind"] == "dmtet" and manifest["prompt"] == checkpoint.manifest.prompt
    assert manifest["lineage"][0]["config"] == checkpoint.manifest.lineage[0].config
    assert tensors.keys() == checkpoint.tensors.keys()
    for name, tensor in checkpoint.tensors.items():
        shape, values = tensors[name]
        assert shape == list(tensor.shape)
        assert values == tensor.flatten().tolist(), name
