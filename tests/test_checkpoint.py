"""Checkpoint format v1: round trips, optimizer state, and every way a file can be wrong."""

import io
import json
import pickle
import random
import struct

import pytest
import torch
from builders import tiny_checkpoint, tiny_tensors
from safetensors.torch import save

from m3d.errors import CheckpointError, M3dError
from m3d.formats.checkpoint import Checkpoint, checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.manifest import METADATA_KEY, manifest_to_json
from m3d.formats.optim import pack_optimizer, unpack_optimizer


def with_manifest(data: bytes, **changes) -> bytes:
    """`data` with manifest keys changed, re-serialized by hand (header only; data untouched)."""
    (length,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + length])
    manifest = json.loads(header["__metadata__"][METADATA_KEY])
    manifest.update(changes)
    header["__metadata__"][METADATA_KEY] = json.dumps(manifest)
    raw = json.dumps(header).encode()
    return struct.pack("<Q", len(raw)) + raw + data[8 + length :]


def raw_checkpoint(kind: str, tensors: dict) -> bytes:
    """A checkpoint written without the writer's schema check, as a buggy tool might."""
    manifest = tiny_checkpoint(kind).manifest
    return save(tensors, metadata={METADATA_KEY: manifest_to_json(manifest)})


def test_round_trip_keeps_manifest_and_tensors():
    original = tiny_checkpoint("field", seed=3)
    loaded = checkpoint_from_bytes(checkpoint_to_bytes(original), "mem")
    assert loaded.manifest == original.manifest
    assert loaded.tensors.keys() == original.tensors.keys()
    for name, tensor in original.tensors.items():
        assert torch.equal(loaded.tensors[name], tensor), name


@pytest.mark.parametrize("kind", ["field", "dmtet", "prior"])
def test_every_kind_round_trips(kind):
    data = checkpoint_to_bytes(tiny_checkpoint(kind))
    assert checkpoint_from_bytes(data, "mem", kinds=(kind,)).kind == kind


def test_equal_checkpoints_serialize_to_equal_bytes():
    a = tiny_checkpoint()
    reordered = dict(reversed(list(a.tensors.items())))
    assert checkpoint_to_bytes(a) == checkpoint_to_bytes(Checkpoint(a.manifest, reordered))


def test_writer_refuses_an_invalid_checkpoint_as_a_runtime_error():
    tensors = tiny_tensors("field")
    del tensors["occupancy.density"]
    with pytest.raises(M3dError, match="missing tensor.*occupancy.density") as caught:
        checkpoint_to_bytes(Checkpoint(tiny_checkpoint().manifest, tensors))
    assert caught.value.exit_code == 1


A, B = "background.out.bias", "geometry.normal.out.weight"  # two tensors of a field checkpoint


def _adam(params):
    return torch.optim.Adam(
        [
            {"params": [params[A]], "lr": 0.1},
            {"params": [params[B]], "lr": 0.01, "betas": (0.8, 0.9)},
        ]
    )


def _steps(optimizer, params, n):
    for _ in range(n):
        optimizer.zero_grad()
        ((params[A] ** 2).sum() + (params[B] - 1).abs().sum()).backward()
        optimizer.step()


def _trained(steps=3):
    """Two parameters shaped like tensors of a field checkpoint, after `steps` Adam steps."""
    torch.manual_seed(0)
    params = {A: torch.randn(3, requires_grad=True), B: torch.randn(3, 8, requires_grad=True)}
    optimizer = _adam(params)
    _steps(optimizer, params, steps)
    return params, optimizer


def resumable_checkpoint():
    """A field checkpoint whose optimizer state is that of `_trained`, as bytes."""
    params, optimizer = _trained()
    record, tensors = pack_optimizer(optimizer, params)
    ckpt = tiny_checkpoint()
    weights = {**ckpt.tensors, **{k: v.detach() for k, v in params.items()}}
    manifest = type(ckpt.manifest)(**{**vars(ckpt.manifest), "optimizer": record})
    return checkpoint_to_bytes(Checkpoint(manifest, {**weights, **tensors}))


def test_optimizer_state_resumes_exactly():
    params, optimizer = _trained()
    record, tensors = pack_optimizer(optimizer, params)
    snapshot = {k: v.detach().clone().requires_grad_() for k, v in params.items()}
    assert record.step == 3 and record.params == [A, B]
    assert set(tensors) == {
        f"optim.{p}.{k}" for p in (A, B) for k in ("step", "exp_avg", "exp_avg_sq")
    }
    # Through a real checkpoint file: the JSON record and the tensors survive serialization.
    loaded = checkpoint_from_bytes(resumable_checkpoint(), "mem")
    resumed = _adam(snapshot)
    unpack_optimizer(resumed, snapshot, loaded.manifest.optimizer, loaded.tensors, "mem")
    _steps(optimizer, params, 2)
    _steps(resumed, snapshot, 2)
    for name in params:
        assert torch.equal(params[name], snapshot[name]), name


def test_optimizer_state_for_other_parameters_is_refused():
    params, optimizer = _trained(1)
    record, tensors = pack_optimizer(optimizer, params)
    other = {A: torch.zeros(3, requires_grad=True), "c": torch.zeros(1, requires_grad=True)}
    with pytest.raises(CheckpointError, match="does not match this run's parameters"):
        unpack_optimizer(torch.optim.Adam(other.values()), other, record, tensors, "x.m3d")


def _torch_zip() -> bytes:
    buffer = io.BytesIO()
    torch.save({"w": torch.zeros(2)}, buffer)
    return buffer.getvalue()


VALID = checkpoint_to_bytes(tiny_checkpoint("field"))
DMTET = checkpoint_to_bytes(tiny_checkpoint("dmtet"))

BAD_INPUTS = {
    "empty": (b"", "input is empty (0 bytes)"),
    "png": (b"\x89PNG\r\n\x1a\n" + bytes(100), "is a PNG image, not an m3d checkpoint"),
    "pickle": (pickle.dumps({"weights": [1, 2]}), "is a Python pickle (m3d never loads pickles)"),
    "torch-zip": (_torch_zip(), "is a zip archive (a PyTorch .pt/.pth file is one"),
    "random": (random.Random(0).randbytes(4096), "not an m3d checkpoint"),
    "text": (b"hello world\n", "is a text file, not an m3d checkpoint"),
    "truncated-header": (VALID[:40], "truncated: its header says"),
    "truncated-data": (VALID[:-7], "truncated: tensor data ends at byte"),
    "trailing-bytes": (VALID + b"\0\0\0", "3 unexpected bytes follow the tensor data"),
    "plain-safetensors": (
        save({"w": torch.zeros(2)}),
        "a safetensors file but not an m3d checkpoint",
    ),
    "newer-schema": (with_manifest(VALID, schema_version=2), "written by a newer m3d"),
    "wrong-format": (with_manifest(VALID, format="other"), "manifest format is 'other'"),
    "bad-key-type": (with_manifest(VALID, seed="seven"), "manifest key 'seed' must be an integer"),
    "missing-key": (
        with_manifest(VALID, lineage=[{"stage": "coarse"}]),
        "manifest has no key 'lineage[0].config'",
    ),
    "unknown-kind": (with_manifest(VALID, kind="video"), "unknown checkpoint kind 'video'"),
    "missing-tensor": (
        raw_checkpoint(
            "field", {k: v for k, v in tiny_tensors("field").items() if k != "background.out.bias"}
        ),
        "damaged field checkpoint: missing tensor(s) 'background.out.bias'",
    ),
    "unexpected-tensor": (
        raw_checkpoint("field", {**tiny_tensors("field"), "geometry.extra": torch.zeros(1)}),
        "unexpected tensor 'geometry.extra'",
    ),
    "wrong-dtype": (
        raw_checkpoint(
            "dmtet", {**tiny_tensors("dmtet"), "sdf": torch.zeros(10, dtype=torch.int64)}
        ),
        "tensor 'sdf' has dtype I64, expected F32",
    ),
    "wrong-shape": (
        raw_checkpoint("dmtet", {**tiny_tensors("dmtet"), "deformation": torch.zeros(10, 2)}),
        "tensor 'deformation' has shape [10, 2], expected [N, 3]",
    ),
    "inconsistent-size": (
        raw_checkpoint("dmtet", {**tiny_tensors("dmtet"), "deformation": torch.zeros(11, 3)}),
        "tensor 'sdf' has shape [125], expected [N=11] (N as in 'deformation')",
    ),
    "prior-without-weights": (
        raw_checkpoint("prior", {"text_encoder.w": torch.zeros(1)}),
        "missing tensor(s) 'denoiser.* or vae.* or pixel.* or latent.* or lora.*'",
    ),
}


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_input_gets_a_precise_checkpoint_error(name):
    data, message = BAD_INPUTS[name]
    with pytest.raises(CheckpointError) as caught:
        checkpoint_from_bytes(data, "in.m3d")
    assert str(caught.value).startswith("in.m3d: ")
    assert message in str(caught.value)
    assert "\n" not in str(caught.value)
    assert caught.value.exit_code == 2


def test_wrong_kind_names_both_kinds_and_the_command():
    with pytest.raises(
        CheckpointError, match="in.m3d: is a dmtet checkpoint, but m3d x needs a field checkpoint"
    ):
        checkpoint_from_bytes(DMTET, "in.m3d", kinds=("field",), needed_by="m3d x")


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_input_on_the_command_line_exits_2_with_one_line(name, tmp_path, m3d):
    data, message = BAD_INPUTS[name]
    (tmp_path / "in.m3d").write_bytes(data)
    result = m3d("info", str(tmp_path / "in.m3d"))
    assert result.returncode == 2
    assert result.stdout == b""
    lines = result.stderr.decode().splitlines()
    assert len(lines) == 1 and lines[0].startswith("m3d info: error: ") and message in lines[0]


def test_wrong_kind_on_the_command_line_exits_2(tool_process):
    result = tool_process("check", "--kind", "field", "-", input=DMTET)
    assert result.returncode == 2
    assert result.stderr.decode().strip() == (
        "m3d check: error: <stdin>: is a dmtet checkpoint, "
        "but ckpt_tool check needs a field checkpoint"
    )
