"""Checkpoint write/read speed at the paper's coarse settings, against bare safetensors and memcpy.

A resumable paper-preset field checkpoint holds the hash grid (16 levels x 2^19 entries x 4
features, float32) and its two Adam moments: about 400 MiB. m3d's validation should cost little
next to the safetensors work it wraps; the copy of the same bytes is the memory-bandwidth floor.

    .venv/bin/python bench/checkpoint_io.py [--repeats 5]
"""

import argparse
import sys
from pathlib import Path

import torch
from safetensors.torch import load, save

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))

from builders import tiny_checkpoint  # noqa: E402
from common import emit, median_seconds  # noqa: E402

from m3d.formats.checkpoint import (  # noqa: E402
    Checkpoint,
    checkpoint_from_bytes,
    checkpoint_to_bytes,
    read_manifest,
)


def paper_sized() -> Checkpoint:
    small = tiny_checkpoint("field")
    tensors = dict(small.tensors)
    grid = torch.randn(16 * 2**19, 4)
    tensors["geometry.encoding"] = grid
    tensors["optim.geometry.encoding.exp_avg"] = torch.randn_like(grid)
    tensors["optim.geometry.encoding.exp_avg_sq"] = torch.rand_like(grid)
    tensors["occupancy.density"] = torch.rand(256, 256, 256)
    return Checkpoint(small.manifest, tensors)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    repeats = parser.parse_args().repeats
    checkpoint = paper_sized()
    data = checkpoint_to_bytes(checkpoint)
    tensors = {k: v.contiguous() for k, v in checkpoint.tensors.items()}
    metadata = {"m3d.manifest": "{}"}
    mib = len(data) / 2**20

    copy = median_seconds(lambda: bytearray(data), repeats)
    results = {
        "write": (
            median_seconds(lambda: checkpoint_to_bytes(checkpoint), repeats),
            median_seconds(lambda: save(tensors, metadata=metadata), repeats),
        ),
        "read": (
            median_seconds(lambda: checkpoint_from_bytes(data, "bench"), repeats),
            median_seconds(lambda: load(data), repeats),
        ),
        "info": (
            median_seconds(lambda: read_manifest(data, "bench"), repeats),
            median_seconds(lambda: load(data), repeats),
        ),
    }
    for name, (ours, baseline) in results.items():
        emit(
            bench="checkpoint_io",
            op=name,
            mib=round(mib, 1),
            seconds=round(ours, 4),
            baseline="safetensors" if name != "info" else "safetensors full load",
            baseline_seconds=round(baseline, 4),
            ratio=round(ours / baseline, 3),
            vs_memcpy=round(ours / copy, 2),
            memcpy_seconds=round(copy, 4),
            repeats=repeats,
        )


if __name__ == "__main__":
    main()
