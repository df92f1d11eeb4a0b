"""The one validator every command reads checkpoints through: tensor byte ranges, NaN and
infinity, optimizer state against its parameters, recorded config sizes; each refused with one
line and exit code 2, by `m3d info` as by the commands that use the tensors."""

import json
import struct
import time

import pytest
import torch
from builders import tiny_checkpoint, tiny_tensors
from safetensors.torch import save
from test_checkpoint import A, resumable_checkpoint, with_manifest

from m3d.errors import CheckpointError, M3dError
from m3d.formats.checkpoint import Checkpoint, checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.manifest import METADATA_KEY, manifest_to_json


def split(data: bytes) -> tuple[dict, bytes]:
    (length,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + length]), data[8 + length :]


def joined(header: dict, body: bytes) -> bytes:
    raw = json.dumps(header).encode()
    return struct.pack("<Q", len(raw)) + raw + body


def overlapping(data: bytes) -> bytes:
    """Two tensors of equal size whose records point at the same bytes (the later one's own
    bytes are then no tensor's: the overlap comes first)."""
    header, body = split(data)
    first, second = "geometry.normal.out.bias", "background.out.bias"
    low, high = sorted((first, second), key=lambda n: header[n]["data_offsets"][0])
    header[high]["data_offsets"] = header[low]["data_offsets"]
    return joined(header, body)


def gapped(data: bytes) -> bytes:
    """Four bytes that belong to no tensor before the first one."""
    header, body = split(data)
    for name, spec in header.items():
        if name != "__metadata__":
            spec["data_offsets"] = [o + 4 for o in spec["data_offsets"]]
    return joined(header, b"\0\0\0\0" + body)


def raw(kind: str, tensors: dict, manifest=None) -> bytes:
    """Bytes the writer would refuse (it checks values too), as a buggy tool might write them."""
    manifest = manifest or tiny_checkpoint(kind).manifest
    return save(tensors, metadata={METADATA_KEY: manifest_to_json(manifest)})


def with_tensor(data: bytes, name: str, value: torch.Tensor) -> bytes:
    """`data` with one tensor replaced, its manifest kept."""
    loaded = checkpoint_from_bytes(data, "mem")
    return raw(loaded.kind, {**loaded.tensors, name: value}, loaded.manifest)


def with_optimizer(data: bytes, change) -> bytes:
    header, _ = split(data)
    manifest = json.loads(header["__metadata__"][METADATA_KEY])
    change(manifest["optimizer"])
    return with_manifest(data, optimizer=manifest["optimizer"])


def with_manifest_text(data: bytes, change) -> bytes:
    header, body = split(data)
    text = header["__metadata__"][METADATA_KEY]
    header["__metadata__"][METADATA_KEY] = changed = change(text)
    assert changed != text
    return joined(header, body)


FIELD = checkpoint_to_bytes(tiny_checkpoint("field"))
RESUMABLE = resumable_checkpoint()
NAN = torch.tensor([1.0, float("nan"), 2.0])

BAD = {
    "overlap": (overlapping(FIELD), "the bytes of tensors"),
    "gap": (gapped(FIELD), "data bytes 0..4 belong to no tensor"),
    "nan-field": (
        raw(
            "field", {**tiny_tensors("field"), "geometry.encoding": torch.full((64, 2), torch.nan)}
        ),
        "tensor 'geometry.encoding' holds 128 NaN or infinite values (of 128)",
    ),
    "nan-material": (
        raw("dmtet", {**tiny_tensors("dmtet"), "material.albedo.out.bias": NAN}),
        "tensor 'material.albedo.out.bias' holds 1 NaN or infinite value (of 3)",
    ),
    "inf-box": (
        raw("dmtet", {**tiny_tensors("dmtet"), "box": torch.tensor([[-1.0] * 3, [torch.inf] * 3])}),
        "tensor 'box' holds 3 NaN or infinite values",
    ),
    "half-inf": (
        raw("prior", {"denoiser.w": torch.tensor([1.0, -torch.inf], dtype=torch.float16)}),
        "tensor 'denoiser.w' holds 1 NaN or infinite value",
    ),
    "bf16-nan": (
        raw("prior", {"denoiser.w": torch.tensor([torch.nan, 1.0], dtype=torch.bfloat16)}),
        "tensor 'denoiser.w' holds 1 NaN or infinite value",
    ),
    "nan-moment": (
        with_tensor(RESUMABLE, f"optim.{A}.exp_avg_sq", NAN),
        f"tensor 'optim.{A}.exp_avg_sq' holds 1 NaN",
    ),
    "reshaped-moment": (
        with_tensor(RESUMABLE, f"optim.{A}.exp_avg", torch.zeros(1, 2)),
        f"tensor 'optim.{A}.exp_avg' has shape [1, 2], which does not fit '{A}' [3]",
    ),
    "moment-of-nothing": (
        with_tensor(RESUMABLE, "optim.geometry.encoding.exp_avg", torch.zeros(64, 2)),
        "tensor 'optim.geometry.encoding.exp_avg' is for no parameter it optimizes",
    ),
    "unknown-parameter": (
        with_optimizer(RESUMABLE, lambda o: o["params"].append("geometry.nothing")),
        "it optimizes 'geometry.nothing', which is not a tensor here",
    ),
    "ungrouped-parameter": (
        with_optimizer(RESUMABLE, lambda o: o["param_groups"][0]["params"].clear()),
        "its param_groups do not list each parameter once",
    ),
    "string-lr": (
        with_optimizer(RESUMABLE, lambda o: o["param_groups"][0].update(lr="0.1")),
        'param_groups[0].lr must be a number >= 0, got "0.1"',
    ),
    "bad-betas": (
        with_optimizer(RESUMABLE, lambda o: o["param_groups"][1].update(betas=[0.9, 2])),
        "param_groups[1].betas must be a list of two numbers in [0, 1)",
    ),
    "moments-without-record": (
        with_manifest(RESUMABLE, optimizer=None),
        f"tensor 'optim.{A}.exp_avg' but no manifest 'optimizer'",
    ),
    "nan-in-manifest": (
        with_manifest_text(FIELD, lambda text: text.replace('"seconds": 0.5', '"seconds": NaN')),
        "its m3d manifest is not valid JSON",
    ),
}


def test_valid_files_pass():
    assert checkpoint_from_bytes(RESUMABLE, "in.m3d").manifest.optimizer is not None
    assert checkpoint_from_bytes(FIELD, "in.m3d").kind == "field"


@pytest.mark.parametrize("name", sorted(BAD))
def test_the_reader_refuses_with_one_line(name):
    data, message = BAD[name]
    with pytest.raises(CheckpointError) as caught:
        checkpoint_from_bytes(data, "in.m3d")
    assert str(caught.value).startswith("in.m3d: damaged")
    assert message in str(caught.value)
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize("name", sorted(BAD))
def test_m3d_info_refuses_what_the_reader_refuses(name, m3d):
    data, message = BAD[name]
    result = m3d("info", "-", input=data)
    assert result.returncode == 2, result.stderr
    assert result.stdout == b""
    lines = result.stderr.decode().splitlines()
    assert len(lines) == 1 and message in lines[0]


@pytest.mark.parametrize(
    ("name", "command"),
    [
        ("overlap", ["extract"]),
        ("nan-field", ["extract"]),
        ("nan-field", ["eval", "--prompt", "a red cube"]),
        ("nan-material", ["export", "-o", "x.glb"]),
        ("inf-box", ["refine", "--iters", "1"]),
        ("nan-moment", ["coarse", "--resume", "-", "--iters", "4"]),
    ],
)
def test_commands_refuse_before_any_work(name, command, m3d, tmp_path):
    data, message = BAD[name]
    result = m3d(*command, input=data, cwd=tmp_path)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.decode().splitlines()
    assert len(lines) == 1 and message in lines[0], lines
    assert list(tmp_path.iterdir()) == []


def test_the_writer_refuses_nan_as_a_runtime_error():
    tensors = {**tiny_tensors("dmtet"), "sdf": torch.full((125,), torch.nan)}
    with pytest.raises(M3dError, match="tensor 'sdf' holds NaN") as caught:
        checkpoint_to_bytes(Checkpoint(tiny_checkpoint("dmtet").manifest, tensors))
    assert caught.value.exit_code == 1


def test_eval_reads_a_checkpoint_from_stdin_and_prints_strict_json(m3d):
    from builders import sphere_dmtet_checkpoint

    data = checkpoint_to_bytes(sphere_dmtet_checkpoint(grid=8))
    args = ["--prompt", "a red sphere", "--resolution", "16", "--samples", "200"]
    for command in (["eval", *args], ["eval", "-", *args]):
        result = m3d(*command, input=data)
        assert result.returncode == 0, result.stderr
        report = json.loads(result.stdout, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
        assert report["input"] == "<stdin>" and report["iou"] > 0.3


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (FIELD[:-5], "truncated: tensor data ends at byte"),
        (with_manifest(FIELD, schema_version=2), "written by a newer m3d"),
        (None, "no such file"),
        (BAD["nan-field"][0], "tensor 'geometry.encoding' holds 128 NaN"),
    ],
)
def test_eval_keeps_the_checkpoint_readers_messages(data, message, m3d, tmp_path):
    path = tmp_path / "in.m3d"
    if data is not None:
        path.write_bytes(data)
    result = m3d("eval", str(path), "--prompt", "a red cube")
    lines = result.stderr.decode().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and message in lines[0], lines


def test_a_run_whose_step_goes_nan_stops_with_one_line_and_saves_no_nan():
    from dataclasses import replace

    from builders import loaded, tiny_pixel_prior

    from m3d.stages import coarse
    from m3d.stages.config import PRESETS
    from m3d.stages.request import Given
    from m3d.stages.runner import Saving

    cfg = replace(
        PRESETS["cpu"].coarse,
        iters=6,
        batch=1,
        resolution=16,
        samples_per_ray=64,
        occupancy_resolution=16,
    )
    prior = tiny_pixel_prior()
    predict, calls = prior.predict_noise, []

    def diverging(*args):  # the prior's prediction goes NaN from the third step on
        calls.append(1)
        out = predict(*args)
        return out if len(calls) < 3 else out * torch.nan

    prior.predict_noise = diverging
    saved = []
    with pytest.raises(M3dError) as caught:
        request = coarse.resolve(Given("a red cube", config=cfg, prior=loaded(prior)))
        coarse.run(request, saving=Saving(saved.append, 1))
    assert caught.value.exit_code == 1
    assert str(caught.value) == (
        "coarse: the SDS gradient is not finite at iteration 3; lower --guidance-scale or the "
        "learning rate, or resume from an earlier save"
    )
    assert [c.manifest.lineage[-1].iterations for c in saved] == [1, 2]
    for checkpoint in saved:  # what was saved before is whole and finite
        checkpoint_from_bytes(checkpoint_to_bytes(checkpoint), "saved.m3d")


def _with_coarse_config(checkpoint, **changes) -> bytes:
    from dataclasses import replace

    records = list(checkpoint.manifest.lineage)
    index = next(i for i, r in enumerate(records) if r.stage == "coarse")
    records[index] = replace(records[index], config={**records[index].config, **changes})
    return checkpoint_to_bytes(
        Checkpoint(replace(checkpoint.manifest, lineage=tuple(records)), checkpoint.tensors)
    )


@pytest.mark.parametrize(
    "command",
    [["extract"], ["export", "-o", "x.glb"], ["refine", "--iters", "1"], ["info"]],
)
def test_huge_recorded_sizes_are_refused_before_allocation(command, m3d, tmp_path):
    from builders import sphere_field_checkpoint

    data = _with_coarse_config(sphere_field_checkpoint(), hash_log2_size=40)
    began = time.monotonic()
    result = m3d(*command, input=data, cwd=tmp_path)
    lines = result.stderr.decode().splitlines()
    assert result.returncode == 2 and len(lines) == 1, lines
    assert "'hash_log2_size' must be at most 24, got 40" in lines[0]
    assert time.monotonic() - began < 10


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"widths": [32, 64, 1 << 30]}, "'widths' must be at most 2048"),
        ({"image_size": 1 << 20}, "'image_size' must be at most 1024"),
        ({"text_layers": 0}, "'text_layers' must be at least 1"),
    ],
)
def test_huge_builtin_prior_configs_are_refused(changes, message):
    from dataclasses import asdict, replace

    from m3d.formats.manifest import StageRecord
    from m3d.priors.builtin.model import PIXEL_RECIPE, BuiltinConfig, load_builtin_prior

    config = {**asdict(BuiltinConfig()), **changes}
    ckpt = tiny_checkpoint("prior")
    record = StageRecord(PIXEL_RECIPE, {"prior": config})
    ckpt = Checkpoint(replace(ckpt.manifest, lineage=(record,)), ckpt.tensors)
    with pytest.raises(CheckpointError, match=message):
        load_builtin_prior(ckpt, "p.prior")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["coarse", "a red cube", "--seed", str(2**64)], "--seed"),
        (["refine", "--seed", str(-(2**63) - 1)], "--seed"),
        (["cameras", "--seed", str(2**63)], "--seed"),
        (["prior", "sample", "a red cube", "-o", "x.png", "--seed", str(2**70)], "--seed"),
        (["eval", "--prompt", "a red cube", "--seed", str(2**63)], "--seed"),
        (["coarse", "a red cube", "--batch", "100000"], "4096"),
    ],
)
def test_numbers_out_of_range_are_usage_errors(args, message, m3d, tmp_path):
    result = m3d(*args, input=FIELD, cwd=tmp_path)
    lines = result.stderr.decode().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and message in lines[0], lines
    assert "internal error" not in lines[0]


def test_a_huge_prompt_gives_a_short_error_line(m3d, tmp_path):
    from m3d.errors import quoted

    assert quoted("a red cube") == "'a red cube'"
    assert quoted("x" * 100) == repr("x" * 80) + "…"
    prompt = "a red dragon " * 8000
    result = m3d("coarse", prompt, cwd=tmp_path)
    lines = result.stderr.decode().splitlines()
    assert result.returncode == 2 and len(lines) == 1, lines
    assert "not in the builtin" in lines[0] and len(lines[0]) < 1000
