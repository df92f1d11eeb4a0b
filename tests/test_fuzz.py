"""Damaged checkpoints, made by flipping and cutting bytes of valid ones (seeded): `m3d info` and
`m3d export` either accept one (exit 0) or refuse it with one line (exit 2), never with a runtime
failure or a traceback."""

import random

import pytest
from builders import sphere_dmtet_checkpoint, tiny_checkpoint
from helpers import invoke

from m3d.formats.checkpoint import checkpoint_to_bytes

CASES = 400
EXPORTED = 24  # export is slower: a subset of the cases


def damaged(data: bytes, rng: random.Random) -> bytes:
    """One to four byte flips, or a cut, or both; often in the header, where a flip matters."""
    out = bytearray(data)
    header_end = 8 + int.from_bytes(data[:8], "little")
    for _ in range(rng.randint(0, 4)):
        where = rng.randrange(header_end) if rng.random() < 0.7 else rng.randrange(len(out))
        out[where] ^= 1 << rng.randrange(8)
    if rng.random() < 0.3:
        del out[rng.randrange(len(out)) :]
    if out == bytearray(data):
        out[rng.randrange(len(out))] ^= 0xFF
    return bytes(out)


@pytest.fixture(scope="module")
def originals():
    return {
        "field": checkpoint_to_bytes(tiny_checkpoint("field")),
        "dmtet": checkpoint_to_bytes(sphere_dmtet_checkpoint(grid=6)),
    }


def _assert_clean(result, args):
    err = result.stderr.decode(errors="replace")
    assert result.returncode in (0, 2), (args, err)
    assert "Traceback" not in err and "internal error" not in err, (args, err)
    if result.returncode == 2:
        assert len(err.splitlines()) == 1, (args, err)


def test_damaged_checkpoints_are_accepted_or_refused_cleanly(originals, tmp_path):
    rng = random.Random(20240613)
    exported = 0
    for case in range(CASES):
        kind = "dmtet" if case % 2 else "field"
        data = damaged(originals[kind], rng)
        _assert_clean(invoke(["info"], input=data), ("info", case))
        if kind == "dmtet" and exported < EXPORTED:
            exported += 1
            out = tmp_path / f"{case}.glb"
            args = ["export", "-o", str(out), "--texture-size", "16", "--faces", "0"]
            _assert_clean(invoke(args, input=data), ("export", case))
