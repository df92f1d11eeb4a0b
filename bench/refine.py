"""Coarse to fine on the builtin world: what `m3d refine` changes, and how long it takes.

For each prompt and seed: a coarse field (`m3d coarse PROMPT --seed S`, or the one already in
the `--keep` folder under bench/coarse.py's name), then `m3d refine` of it with the `cpu` preset
and the builtin latent prior, timed as a whole process; both are scored by `m3d eval`. Prompts:
patterned primitives (whose pattern score refine should raise, without losing more than 0.05
IoU) and plain ones (whose IoU and colour error should not get worse); and at most 5
minutes per refine run on the 2-core CPU.

    .venv/bin/python bench/refine.py [--seeds 3] [--keep DIR] [--only PROMPT] [-- REFINE ARGS]
"""

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import M3D, emit  # noqa: E402
from common import m3d_eval as scores  # noqa: E402

PATTERNED = [
    "a red cube with white stripes",
    "a blue sphere with yellow dots",
    "a green cylinder with white checks",
]
PLAIN = ["a red cube", "a blue sphere", "a purple torus"]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--only", action="append", default=None, help="Just this prompt.")
    parser.add_argument("--keep", default=None, help="Folder for the fields and meshes.")
    parser.add_argument("refine_args", nargs="*", help="Extra `m3d refine` options (after --).")
    args = parser.parse_args()
    folder = Path(args.keep or tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    runs = []
    for prompt in args.only or PATTERNED + PLAIN:
        for seed in range(args.seeds):
            name = f"{prompt.replace(' ', '-')}-{seed}"
            field, mesh = folder / f"{name}.field.m3d", folder / f"{name}.mesh.m3d"
            if not field.exists():
                subprocess.run([M3D, "-q", "coarse", prompt, "--seed", str(seed), "-o",
                                str(field)], check=True)  # fmt: skip
            command = [M3D, "-q", "refine", str(field), "-o", str(mesh), "--overwrite"]
            began = time.perf_counter()
            subprocess.run(command + args.refine_args, check=True)
            seconds = time.perf_counter() - began
            before, after = scores(field, prompt), scores(mesh, prompt)
            run = {"prompt": prompt, "seed": seed, "seconds": seconds}
            for key in ("iou", "color_error", "pattern_score"):
                run[f"coarse_{key}"], run[f"refined_{key}"] = before[key], after[key]
            runs.append(run)
            emit(bench="refine_run", **run)
    for kind, prompts in (("patterned", PATTERNED), ("plain", PLAIN)):
        chosen = [r for r in runs if r["prompt"] in prompts]
        if not chosen:
            continue
        summary = {"bench": "refine_summary", "prompts": kind, "runs": len(chosen)}
        for key in ("iou", "color_error", "pattern_score"):
            for stage in ("coarse", "refined"):
                values = [r[f"{stage}_{key}"] for r in chosen if r[f"{stage}_{key}"] is not None]
                summary[f"{stage}_{key}"] = statistics.mean(values) if values else None
        emit(**summary)
    emit(
        bench="refine_time",
        runs=len(runs),
        median_seconds=statistics.median(r["seconds"] for r in runs),
        max_seconds=max(r["seconds"] for r in runs),
    )


if __name__ == "__main__":
    main()
