"""Coarse to fine on the builtin world: what `m3d refine` adds, and how long it takes.

For each prompt and seed: a coarse field (`m3d coarse PROMPT --seed S`, or the one already in
the `--keep` folder), then `m3d refine` of it (timed as a whole process) and `m3d export` of
the refined mesh to .glb, with the `cpu` preset and the builtin priors; field, mesh and .glb are
each scored by `m3d eval`. Two sets:

- patterned: stripes, dots and checks on a cube, a sphere and a cylinder, seed 0. Goal: the
  .glb's pattern score at least 0.7 in at least 6 of 9, its IoU no more than 0.05 below the
  field's, and the fields' pattern scores at most 0.6 (the 32² coarse stage cannot see them);
- plain: 5 primitives × `--seeds` seeds. Goal: every colour error under the colour-word
  threshold after refine, mean Chamfer distance at least 15% below the fields', mean IoU at
  least 0.03 above, no run's IoU more than 0.01 below its field's, every cube's IoU at least
  0.8 after refine;
- cubes: the red cube at `--seeds` seeds (seed 0 is `make demo`'s) and the yellow cube at
  seed 0. Goal: every IoU at least 0.8 after refine;

and at most 5 minutes per refine run on the 2-core CPU. A chain whose coarse stage ends collapsed
(exit code 1, no field) is a failed run: named in its set's summary (`failed`), left out of the
means. One JSON line per run, then one summary
per set and the refine times. `--jobs 2` runs two chains at a time, each with one thread.

`--levers`: instead of the chains, each field refined with each of LEVERS (the `cpu` preset's
refine config with one setting changed: what holds the surface still), one JSON line per
refine with the field's and the mesh's scores.

    .venv/bin/python bench/refine.py [--set patterned|plain|cubes] [--seeds 3] [--jobs 1]
        [--keep DIR] [--only PROMPT] [--levers] [-- REFINE ARGS]
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import COLLAPSED, COLOR_WORDS_APART, M3D, emit, made_field  # noqa: E402
from common import m3d_eval as scores  # noqa: E402

PATTERNED = [
    "a red cube with white stripes",
    "a blue cube with yellow dots",
    "a green cube with white checks",
    "a blue sphere with white stripes",
    "a red sphere with yellow dots",
    "a purple sphere with white checks",
    "a green cylinder with yellow stripes",
    "a black cylinder with white dots",
    "a red cylinder with white checks",
]
PLAIN = ["a red cube", "a blue sphere", "a green cylinder", "a purple torus", "a yellow cone"]
CUBES = [("a red cube", None), ("a yellow cube", 1)]  # (prompt, seeds: None for --seeds)
CUBE_IOU = 0.8
KEYS = ("iou", "chamfer", "color_error", "pattern_score", "roughness")
STAGES = ("coarse", "refined", "exported")


def main() -> None:
    parser = argparse.ArgumentParser()
    sets = ("patterned", "plain", "cubes")
    parser.add_argument("--set", choices=sets, action="append", default=None)
    parser.add_argument("--seeds", type=int, default=3, help="Seeds of each plain prompt.")
    parser.add_argument("--jobs", type=int, default=1, help="Chains at a time (one thread each).")
    parser.add_argument("--only", action="append", default=None, help="Just this prompt.")
    parser.add_argument("--keep", default=None, help="Folder for the fields and meshes.")
    parser.add_argument("--levers", action="store_true", help="Each of LEVERS, not an export.")
    parser.add_argument(
        "--lever", nargs=3, metavar=("NAME", "FIELD", "MESH"), help=argparse.SUPPRESS
    )
    parser.add_argument("refine_args", nargs="*", help="Extra `m3d refine` options (after --).")
    args = parser.parse_args()
    if args.lever:
        return lever(*args.lever)
    if args.jobs > 1:
        os.environ["OMP_NUM_THREADS"] = "1"
    folder = Path(args.keep or tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    chosen = {
        "patterned": [(p, 1) for p in PATTERNED],
        "plain": [(p, args.seeds) for p in PLAIN],
        "cubes": [(p, n or args.seeds) for p, n in CUBES],
    }
    chains = [
        (kind, prompt, seed)
        for kind in args.set or sets[:2]
        for prompt, seeds in chosen[kind]
        if not args.only or prompt in args.only
        for seed in range(seeds)
    ]

    if args.levers:
        return levers(folder, chains, args.jobs)

    def chain(job) -> dict:
        kind, prompt, seed = job
        run = refined(folder, prompt, seed, args.refine_args)
        emit(bench="refine_run", set=kind, **run)
        return run | {"set": kind}

    with ThreadPoolExecutor(args.jobs) as pool:
        ended = list(pool.map(chain, chains))
    runs = [r for r in ended if "failed" not in r]
    for kind in sets:
        if these := [r for r in runs if r["set"] == kind]:
            failed = [
                f"{r['prompt']} {r['seed']}" for r in ended if r["set"] == kind and "failed" in r
            ]
            emit(**summary(kind, these), failed=failed)
    if runs:
        emit(
            bench="refine_time",
            runs=len(runs),
            median_seconds=statistics.median(r["seconds"] for r in runs),
            max_seconds=max(r["seconds"] for r in runs),
        )


LEVERS = {
    "preset": {},
    "lr 1e-2": {"lr": 1e-2},
    "lr 1e-2, normal consistency 1000": {"lr": 1e-2, "normal_consistency_weight": 1000.0},
    "lr 1e-2, close-ups": {"lr": 1e-2, "focal_range": (1.2, 1.8)},
    "lr 1e-2, latent prior alone": {"lr": 1e-2, "pixel_weight": 0.0},
}
"""What may hold the fine stage's surface still: the `cpu` preset's refine config with one
setting changed (the geometry's learning rate, the normal-consistency weight, the paper's
close-up framing, the pixel prior beside the latent one)."""


def levers(folder: Path, chains: list, jobs: int) -> None:
    """`--levers`: each chain's field refined with each of LEVERS (in a process of its own,
    one thread each with --jobs 2), the refined mesh scored against the field."""
    runs = [(prompt, seed, name) for _, prompt, seed in chains for name in LEVERS]

    def one(run) -> None:
        prompt, seed, name = run
        field = coarse_field(folder, prompt, seed)
        if field is None:
            emit(bench="refine_lever", prompt=prompt, seed=seed, lever=name, failed=COLLAPSED)
            return
        mesh = folder / f"{field.name.split('.')[0]}-{slug(name)}.mesh.m3d"
        command = [sys.executable, __file__, "--lever", name, str(field), str(mesh)]
        began = time.perf_counter()
        subprocess.run(command, check=True)
        before, after = scores(field, prompt), scores(mesh, prompt)
        line = {"prompt": prompt, "seed": seed, "lever": name}
        line["seconds"] = time.perf_counter() - began
        line |= {f"coarse_{k}": before[k] for k in KEYS} | {f"refined_{k}": after[k] for k in KEYS}
        emit(bench="refine_lever", **line)

    with ThreadPoolExecutor(jobs) as pool:
        list(pool.map(one, runs))


def lever(name: str, field: str, mesh: str) -> None:
    """One refine of `field` with the lever `name`, written to `mesh` (the stage's API: the
    settings are not all options of `m3d refine`)."""
    from dataclasses import replace

    from m3d.formats.atomic import atomic_write
    from m3d.formats.checkpoint import checkpoint_to_bytes
    from m3d.stages import refine
    from m3d.stages.config import PRESETS
    from m3d.stages.request import Given

    cfg = replace(PRESETS["cpu"].refine, **LEVERS[name])
    result = refine.run(refine.resolve(Given(input=field, config=cfg)))
    atomic_write(mesh, checkpoint_to_bytes(result), overwrite=True)


def slug(text: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in text).strip("-")


def coarse_field(folder: Path, prompt: str, seed: int) -> Path | None:
    """The coarse field of `prompt` at `seed` in `folder` (bench/coarse.py's name), made unless
    it is there; None when the coarse stage ends collapsed (its exit code 1: no field)."""
    field = folder / f"{prompt.replace(' ', '-')}-{seed}.field.m3d"
    command = [M3D, "-q", "coarse", prompt, "--seed", str(seed), "-o", str(field)]
    return field if field.exists() or made_field(command) else None


def refined(folder: Path, prompt: str, seed: int, refine_args: list[str]) -> dict:
    """One coarse → refine → export run, with its scores at each step."""
    name = f"{prompt.replace(' ', '-')}-{seed}"
    mesh, glb = (folder / f"{name}.{ext}" for ext in ("mesh.m3d", "glb"))
    field = coarse_field(folder, prompt, seed)
    if field is None:
        return {"prompt": prompt, "seed": seed, "failed": COLLAPSED}
    command = [M3D, "-q", "refine", str(field), "-o", str(mesh), "--overwrite", *refine_args]
    began = time.perf_counter()
    subprocess.run(command, check=True)
    seconds = time.perf_counter() - began
    subprocess.run([M3D, "-q", "export", str(mesh), "-o", str(glb), "--overwrite"], check=True)
    run = {"prompt": prompt, "seed": seed, "seconds": seconds}
    for stage, path in zip(STAGES, (field, mesh, glb), strict=True):
        measured = scores(path, prompt)
        run |= {f"{stage}_{key}": measured[key] for key in KEYS}
    return run


def summary(kind: str, runs: list[dict]) -> dict:
    """Means over a set's runs, and the counts its goals ask for."""
    line = {"bench": "refine_summary", "set": kind, "runs": len(runs)}
    for key in KEYS:
        for stage in STAGES:
            values = [r[f"{stage}_{key}"] for r in runs if r[f"{stage}_{key}"] is not None]
            line[f"{stage}_{key}"] = statistics.mean(values) if values else None
    line["worst_iou_change"] = min(r["exported_iou"] - r["coarse_iou"] for r in runs)
    if kind == "patterned":
        line["patterns_shown"] = sum(r["exported_pattern_score"] >= 0.7 for r in runs)
        line["coarse_pattern_max"] = max(r["coarse_pattern_score"] for r in runs)
    else:
        line["colour_misses"] = sum(r["exported_color_error"] >= COLOR_WORDS_APART for r in runs)
        line["chamfer_change"] = line["exported_chamfer"] / line["coarse_chamfer"] - 1
    cubes = [r for r in runs if r["prompt"].endswith("cube")]
    if cubes:
        line["cube_ious"] = {f"{r['prompt']} {r['seed']}": r["exported_iou"] for r in cubes}
        line["cubes_at_0_8"] = sum(r["exported_iou"] >= CUBE_IOU for r in cubes)
    return line


if __name__ == "__main__":
    main()
