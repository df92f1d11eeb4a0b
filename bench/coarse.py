"""The coarse stage end to end on the builtin world: wall time of `m3d coarse` and its scores.

For each prompt (the five primitives in five colours) and seed: `m3d coarse PROMPT --seed S`
with the `cpu` preset and the builtin pixel prior, timed as a whole process, then `m3d eval` of
the field against the prompt's ground truth. The goals: mean IoU >= 0.6, colour error
below 8.1 (half the CIEDE2000 distance of the closest two colour words, blue and purple), and
at most 5 minutes per run on the 2-core CPU.

    .venv/bin/python bench/coarse.py [--seeds 3] [--prompts 5] [--iters N] [--guidance-scale G]
        [--only "a green cylinder"] [--keep DIR]
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

PROMPTS = ["a red cube", "a blue sphere", "a green cylinder", "a yellow cone", "a purple torus"]
M3D = str(Path(sys.executable).parent / "m3d")
COLOR_WORDS_APART = 8.1


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--prompts", type=int, default=len(PROMPTS))
    parser.add_argument("--iters", type=int, default=None)
    parser.add_argument("--guidance-scale", type=float, default=None)
    parser.add_argument("--only", action="append", default=None, help="Just this prompt.")
    parser.add_argument("--keep", default=None, help="Folder to keep the fields and previews in.")
    args = parser.parse_args()
    folder = Path(args.keep or tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    runs = []
    for prompt in args.only or PROMPTS[: args.prompts]:
        for seed in range(args.seeds):
            out = folder / f"{prompt.replace(' ', '-')}-{seed}.field.m3d"
            command = [M3D, "coarse", prompt, "--seed", str(seed), "-q", "-o", str(out)]
            command += ["--overwrite"] + (["--iters", str(args.iters)] if args.iters else [])
            if args.guidance_scale is not None:
                command += ["--guidance-scale", str(args.guidance_scale)]
            began = time.perf_counter()
            subprocess.run(command, check=True)
            seconds = time.perf_counter() - began
            scores = json.loads(
                subprocess.run(
                    [M3D, "eval", str(out), "--prompt", prompt], check=True, capture_output=True
                ).stdout
            )
            run = {"prompt": prompt, "seed": seed, "seconds": seconds, **scores}
            runs.append(run)
            emit(bench="coarse_run", **{k: run[k] for k in ("prompt", "seed", "seconds")},
                 iou=scores["iou"], color_error=scores["color_error"])  # fmt: skip
    emit(
        bench="coarse_summary",
        guidance_scale=args.guidance_scale,
        runs=len(runs),
        mean_iou=statistics.mean(r["iou"] for r in runs),
        mean_color_error=statistics.mean(r["color_error"] for r in runs),
        color_ok=sum(r["color_error"] < COLOR_WORDS_APART for r in runs) / len(runs),
        median_seconds=statistics.median(r["seconds"] for r in runs),
        max_seconds=max(r["seconds"] for r in runs),
    )


if __name__ == "__main__":
    main()
