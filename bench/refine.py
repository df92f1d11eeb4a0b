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
  least 0.03 above, no run's IoU more than 0.01 below its field's;

and at most 5 minutes per refine run on the 2-core CPU. One JSON line per run, then one summary
per set and the refine times.

    .venv/bin/python bench/refine.py [--set patterned|plain] [--seeds 3] [--keep DIR]
        [--only PROMPT] [-- REFINE ARGS]
"""

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import COLOR_WORDS_APART, M3D, emit  # noqa: E402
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
KEYS = ("iou", "chamfer", "color_error", "pattern_score", "roughness")
STAGES = ("coarse", "refined", "exported")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--set", choices=("patterned", "plain"), action="append", default=None)
    parser.add_argument("--seeds", type=int, default=3, help="Seeds of each plain prompt.")
    parser.add_argument("--only", action="append", default=None, help="Just this prompt.")
    parser.add_argument("--keep", default=None, help="Folder for the fields and meshes.")
    parser.add_argument("refine_args", nargs="*", help="Extra `m3d refine` options (after --).")
    args = parser.parse_args()
    folder = Path(args.keep or tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    sets = {"patterned": (PATTERNED, 1), "plain": (PLAIN, args.seeds)}
    runs = []
    for kind in args.set or list(sets):
        prompts, seeds = sets[kind]
        for prompt in [p for p in prompts if not args.only or p in args.only]:
            for seed in range(seeds):
                run = refined(folder, prompt, seed, args.refine_args)
                runs.append(run | {"set": kind})
                emit(bench="refine_run", set=kind, **run)
    for kind in sets:
        if chosen := [r for r in runs if r["set"] == kind]:
            emit(**summary(kind, chosen))
    if runs:
        emit(
            bench="refine_time",
            runs=len(runs),
            median_seconds=statistics.median(r["seconds"] for r in runs),
            max_seconds=max(r["seconds"] for r in runs),
        )


def refined(folder: Path, prompt: str, seed: int, refine_args: list[str]) -> dict:
    """One coarse → refine → export run, with its scores at each step."""
    name = f"{prompt.replace(' ', '-')}-{seed}"
    field, mesh, glb = (folder / f"{name}.{ext}" for ext in ("field.m3d", "mesh.m3d", "glb"))
    if not field.exists():
        subprocess.run(
            [M3D, "-q", "coarse", prompt, "--seed", str(seed), "-o", str(field)], check=True
        )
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
    return line


if __name__ == "__main__":
    main()
