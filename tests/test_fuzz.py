"""Damaged files, made by flipping and cutting bytes of valid ones (seeded): a command either
refuses one with one line (exit 2) or accepts it (exit 0), never with a runtime failure or a
traceback; and an accepted file must be one that reads validly.

- Checkpoints to `m3d info` and `m3d export`: exit 0 passes only if the damaged bytes are a
  checkpoint the stages load (the safetensors library decodes the same tensors, the stage's
  modules are built from its lineage) and the output equals that of the same checkpoint
  written afresh (`m3d info`'s report; the exported file, byte for byte).
- Mesh files (.glb, .obj, .ply) to `m3d render` and `m3d eval`: exit 0 passes only if the file
  reads as a mesh (every face names a vertex, every vertex is finite), the scores are numbers
  or null and the turntable is an image of the size asked for.
"""

import json
import math
import random

import numpy as np
import pytest
import torch
from builders import sphere_dmtet_checkpoint, tiny_checkpoint
from helpers import invoke
from safetensors.torch import load

from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes

CASES = 400
EXPORTED = 24  # export is slower: a subset of the cases
MESH_CASES = 30  # per mesh format
EXPORT = ["--texture-size", "16", "--faces", "0"]
EVAL = ["--prompt", "a red sphere", "--resolution", "16", "--samples", "100"]


def damaged(data: bytes, rng: random.Random, header_end: int) -> bytes:
    """One to four byte flips, or a cut, or both; often before `header_end`, where a flip
    matters most."""
    out = bytearray(data)
    for _ in range(rng.randint(0, 4)):
        where = rng.randrange(header_end) if rng.random() < 0.7 else rng.randrange(len(out))
        out[where] ^= 1 << rng.randrange(8)
    if rng.random() < 0.3:
        del out[rng.randrange(len(out)) :]
    if out == bytearray(data):
        out[rng.randrange(len(out))] ^= 0xFF
    return bytes(out)


def _assert_clean(result, args):
    err = result.stderr.decode(errors="replace")
    assert result.returncode in (0, 2), (args, err)
    assert "Traceback" not in err and "internal error" not in err, (args, err)
    if result.returncode == 2:
        assert len(err.splitlines()) == 1, (args, err)


# 1. checkpoints


@pytest.fixture(scope="module")
def originals():
    return {
        "field": checkpoint_to_bytes(tiny_checkpoint("field")),
        "dmtet": checkpoint_to_bytes(sphere_dmtet_checkpoint(grid=6)),
    }


def read_validly(data: bytes):
    """The checkpoint `data` holds, read as the library reads it and built as the stages build
    it; an assertion error if any of that fails."""
    from m3d.fields.state import load_field
    from m3d.stages.config import CoarseConfig
    from m3d.stages.lineage import stage_config
    from m3d.stages.surfaces import dmtet_model

    checkpoint = checkpoint_from_bytes(data, "damaged")
    plain = load(data)  # the safetensors library's own reading
    assert plain.keys() == checkpoint.tensors.keys()
    assert all(torch.equal(plain[name], t) for name, t in checkpoint.tensors.items())
    if checkpoint.kind == "field":
        coarse = stage_config(checkpoint.manifest, "coarse", CoarseConfig, "damaged")
        load_field(coarse, checkpoint.tensors, "damaged")
    elif checkpoint.kind == "dmtet":
        dmtet_model(checkpoint, "damaged")
    return checkpoint


def _report(stdout: bytes) -> dict:
    report = json.loads(stdout)
    del report["bytes"]  # a fresh file may be laid out otherwise; what it holds is the same
    return report


def test_damaged_checkpoints_are_refused_or_read_validly(originals, tmp_path):
    rng = random.Random(20240613)
    exported = accepted = 0
    for case in range(CASES):
        kind = "dmtet" if case % 2 else "field"
        original = originals[kind]
        data = damaged(original, rng, 8 + int.from_bytes(original[:8], "little"))
        result = invoke(["info"], input=data)
        _assert_clean(result, ("info", case))
        if result.returncode == 0:
            accepted += 1
            fresh = checkpoint_to_bytes(read_validly(data))
            again = invoke(["info"], input=fresh)
            assert again.returncode == 0, ("info", case, again.stderr.decode())
            assert _report(result.stdout) == _report(again.stdout), ("info", case)
        if kind == "dmtet" and exported < EXPORTED:
            exported += 1
            out = tmp_path / f"{case}.glb"
            result = invoke(["export", "-o", str(out), *EXPORT], input=data)
            _assert_clean(result, ("export", case))
            if result.returncode == 0:
                fresh = checkpoint_to_bytes(read_validly(data))
                again = tmp_path / f"{case}.fresh.glb"
                assert invoke(["export", "-o", str(again), *EXPORT], input=fresh).returncode == 0
                assert out.read_bytes() == again.read_bytes(), ("export", case)
    assert 0 < accepted < CASES  # both branches were taken


# 2. mesh files


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """The sphere exported as .glb (textured), .obj (geometry only) and .ply (vertex colours)."""
    folder = tmp_path_factory.mktemp("meshes")
    source = folder / "d.m3d"
    source.write_bytes(checkpoint_to_bytes(sphere_dmtet_checkpoint(grid=6)))
    files = {}
    for suffix, extra in ((".glb", []), (".obj", ["--no-texture"]), (".ply", [])):
        path = folder / f"sphere{suffix}"
        result = invoke(["export", str(source), "-o", str(path), *EXPORT, *extra, "-q"])
        assert result.returncode == 0, result.stderr.decode()
        files[suffix] = path.read_bytes()
    return files


def _header_end(data: bytes, suffix: str) -> int:
    """Where the part of a mesh file that describes the rest ends: a .glb's JSON chunk, a
    .ply's header; all of an .obj, which is text."""
    if suffix == ".glb":
        return 20 + int.from_bytes(data[12:16], "little")
    if suffix == ".ply":
        return data.index(b"end_header") + len(b"end_header\n")
    return len(data)


@pytest.mark.parametrize("suffix", [".glb", ".obj", ".ply"])
def test_damaged_mesh_files_are_refused_or_read_validly(meshes, tmp_path, suffix):
    from m3d.formats.images import read_image
    from m3d.formats.meshes import read_mesh

    rng = random.Random(f"meshes{suffix}")
    original = meshes[suffix]
    accepted = 0
    for case in range(MESH_CASES):
        path = tmp_path / f"{case}{suffix}"
        path.write_bytes(damaged(original, rng, _header_end(original, suffix)))
        scored = invoke(["eval", str(path), *EVAL])
        _assert_clean(scored, ("eval", suffix, case))
        image = tmp_path / f"{case}.png"
        drawn = invoke(["render", str(path), "-o", str(image), "--views", "1", "--size", "16"])
        _assert_clean(drawn, ("render", suffix, case))
        assert (scored.returncode == 0) == (drawn.returncode == 0), (suffix, case)
        if scored.returncode == 0:
            accepted += 1
            mesh = read_mesh(path)  # the reading both commands made
            assert np.isfinite(mesh.vertices).all() and mesh.faces.max() < len(mesh.vertices)
            scores = json.loads(scored.stdout)
            numbers = [v for k, v in scores.items() if k not in ("input", "prompt")]
            assert all(v is None or math.isfinite(v) for v in numbers), (suffix, case, scores)
            assert read_image(image).shape[:2] == (32, 16), (suffix, case)
    assert 0 < accepted < MESH_CASES, (suffix, accepted)


# 3. job files

JOB_CASES = 150  # per form, half of them bytes damaged, half values swapped
JOBS = [
    {"prompt": "a red cube", "seed": 3, "coarse": {"iters": 10}, "formats": ["glb", "obj"]},
    {
        "name": "s",
        "prompt": "a {colour} cube",
        "base": "a red cube",
        "vars": {"colour": ["blue", "green"]},
        "seed": [0, 1],
        "edit": {"keep_geometry": True},
    },
    {"name": "e", "prompt": "a blue torus", "from": "s-base", "refine": False, "preset": "cpu"},
]
ODD_VALUES = [
    None,
    True,
    -1,
    2**70,
    1e308,
    0.5,
    "",
    " ",
    "x" * 5000,
    "a {colour} cube",
    "{",
    "}{",
    "a\nb",
    [],
    [[]],
    ["glb", "glb"],
    [None],
    {},
    {"iters": "ten"},
    {"colour": []},
    {"colour": ["red"], "x y": [1]},
    {"": [1]},
    "diffusers:/",
    "builtin:latent",
    "s-base",
    "e",
    7,  # and values that are right somewhere
    False,
    "a pink mug",
    "paper",
    ["obj"],
    {"iters": 5},
    {"colour": ["red", "white"]},
]


def _job_file(form: str, jobs: list[dict]) -> str:
    """`jobs` written in one of the three forms (prompt lines keep the prompts alone)."""
    import tomli_w

    if form == ".jsonl":
        return "".join(json.dumps(job) + "\n" for job in jobs)
    if form == ".toml":
        return tomli_w.dumps({"job": _no_nulls(jobs)})
    prompts = [job.get("prompt") for job in jobs if "vars" not in job]
    return "".join(f"{prompt}\n# a comment\n\n" for prompt in [*prompts, "a pink mug"])


def _no_nulls(value):
    """`value` without its nulls, which TOML does not have."""
    if isinstance(value, dict):
        return {k: _no_nulls(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_no_nulls(v) for v in value if v is not None]
    return value


def _swapped(rng: random.Random) -> list[dict]:
    """The valid jobs with one to three values (or keys) swapped for odd ones."""
    jobs = json.loads(json.dumps(JOBS))
    for _ in range(rng.randint(1, 3)):
        job = rng.choice(jobs)
        where = job
        key = rng.choice([*job, "vars", "coarse", "refine", "colour", "extra"])
        if isinstance(job.get(key), dict) and rng.random() < 0.5:  # inside a table
            where, key = job[key], rng.choice([*job[key], "iters", "colour", "nope"])
        where[key] = rng.choice(ODD_VALUES)
    return jobs


def _check_jobs(jobs) -> None:
    """What a job file read without complaint must be: unique names and ids, every edit after
    the job it edits, and each job's record one that m3d.batch.records accepts."""
    from m3d.batch.records import check_record

    assert len({j.name for j in jobs}) == len({j.id for j in jobs}) == len(jobs)
    seen = set()
    for job in jobs:
        assert job.source is None or job.source in seen, (job.name, job.source)
        seen.add(job.name)
        check_record({**job.record(), "status": "failed", "files": [], "seconds": {}})


@pytest.mark.parametrize("form", [".jsonl", ".toml", ".txt"])
def test_damaged_job_files_are_refused_in_a_line_or_read_validly(tmp_path, form):
    """Through `m3d batch JOBS --dry-run`: exit 2 with one line, or exit 0 saying how many
    jobs the file makes, which are then the jobs the library reads, valid each; never an
    internal error."""
    pytest.importorskip("tomli_w")
    from m3d.batch.jobs import read_jobs

    rng = random.Random(f"jobs{form}")
    original = _job_file(form, JOBS).encode()
    accepted = 0
    for case in range(JOB_CASES):
        if case % 2 or form == ".txt":
            data = damaged(original, rng, len(original))
        else:
            data = _job_file(form, _swapped(rng)).encode()
        path = tmp_path / f"{case}{form}"
        path.write_bytes(data)
        out = tmp_path / f"out{case}"
        result = invoke(["batch", str(path), "-o", str(out), "--dry-run"])
        _assert_clean(result, ("batch", form, case, data[:200]))
        assert len(result.stderr) < 1000, ("a short line", form, case, result.stderr)
        assert not out.exists(), "a dry run writes nothing"
        if result.returncode == 0:
            accepted += 1
            jobs = read_jobs(path)
            _check_jobs(jobs)
            count = f"{len(jobs)} job{'s' if len(jobs) != 1 else ''}"
            said = f"batch: {path}: {count}, 0 done before in {out}, {len(jobs)} to run\n"
            assert result.stderr.decode() == said, (form, case)
    assert 0 < accepted < JOB_CASES, (form, accepted)
