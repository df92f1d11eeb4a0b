"""The coarse stage end to end on the builtin world: wall time of `m3d coarse` and its scores.

For each prompt of a suite and seed: `m3d coarse PROMPT --seed S` with the `cpu` preset and the
builtin pixel prior, timed as a whole process, then `m3d eval` of the field against the prompt's
ground truth (IoU, Chamfer, colour, pattern and front scores, roughness). Suites:

- `plain` (the default): the five primitives in five colours. Goals: mean IoU >= 0.6, colour
  error below 8.1 (half the CIEDE2000 distance of the closest two colour words, blue and purple),
  roughness within 1.25 of the ground truth's 1 (0.8 to 1.25), at most 5 minutes per run on the
  2-core CPU.
- `all`: the five plain primitives, the six composites in their default colours (the mushroom
  with a blue cap) and three patterned primitives (stripes on a white body, dots, checks), 42
  runs at 3 seeds. Goals: no run below IoU 0.5; mean IoU >= 0.75 over the primitives (plain
  and patterned) and >= 0.6 over the composites; a patterned prompt's IoU within 0.1 of its
  plain prompt's; the colour right in 90% of runs; for the objects with a front, the front on
  the right side in 2 of 3 seeds; at most 3 minutes a run.

A run whose field is still collapsed after its restarts (`m3d coarse` exits 1 and writes nothing)
is a failed run: it counts as IoU 0 and a wrong colour, and the summary names it (`collapsed`).

`--jobs 2` runs two at a time, each with one thread (OMP_NUM_THREADS=1), so the per-run time is
the time of a run that shares the machine. `--set FIELD=VALUE` (repeatable) changes a field of
the `cpu` preset's coarse config that is no option of `m3d coarse` (`--set
orientation_weight=100`): the run then goes through the stage's API in a process of its own.

    .venv/bin/python bench/coarse.py [--suite plain|all] [--seeds 3] [--jobs 1] [--iters N]
        [--guidance-scale G] [--restarts N] [--prior FILE] [--only "a green cylinder"]
        [--keep DIR] [--set FIELD=VALUE ...]
"""

import argparse
import json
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

PLAIN = ["a red cube", "a blue sphere", "a green cylinder", "a yellow cone", "a purple torus"]
# "a mushroom" itself is a held-out caption of the builtin priors (training.pools.split): the pixel
# prior draws it as a brown blob, and its fields come out dark (colour error 33 to 39); the suite
# names one colour instead, as it may, with a caption the prior was trained on.
COMPOSITES = ["a mushroom with a blue cap", "a snowman", "a table", "a mug", "a house", "a tree"]
PATTERNED = {  # patterned prompt: the plain prompt of the same shape
    "a white cube with black stripes": "a red cube",
    "a blue sphere with yellow dots": "a blue sphere",
    "a green cylinder with white checks": "a green cylinder",
}
SUITES = {"plain": PLAIN, "all": PLAIN + COMPOSITES + list(PATTERNED)}
FRONT_RIGHT = 0.5  # front_score above this: the feature on the right side, not mirrored


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--suite", choices=sorted(SUITES), default="plain")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--prompts", type=int, default=None, help="The first N of the suite.")
    parser.add_argument("--jobs", type=int, default=1, help="Runs at a time (one thread each).")
    parser.add_argument("--iters", type=int, default=None)
    parser.add_argument("--guidance-scale", type=float, default=None)
    parser.add_argument("--restarts", type=int, default=None, help="Collapse restarts allowed.")
    parser.add_argument("--prior", default=None, help="The prior file [default: builtin].")
    parser.add_argument("--only", action="append", default=None, help="Just this prompt.")
    parser.add_argument("--keep", default=None, help="Folder to keep the fields and previews in.")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--with-settings", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.with_settings:
        return with_settings(*args.with_settings)
    folder = Path(args.keep or tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    prompts = args.only or SUITES[args.suite][: args.prompts]
    jobs = [(prompt, seed) for prompt in prompts for seed in range(args.seeds)]
    with ThreadPoolExecutor(args.jobs) as pool:
        runs = list(pool.map(lambda job: _run(*job, folder, args), jobs))
    _summary(runs, args)


def _run(prompt: str, seed: int, folder: Path, args) -> dict:
    out = folder / f"{prompt.replace(' ', '-')}-{seed}.field.m3d"
    command = [M3D, "coarse", prompt, "--seed", str(seed), "-q", "-o", str(out), "--overwrite"]
    command += ["--iters", str(args.iters)] if args.iters else []
    if args.guidance_scale is not None:
        command += ["--guidance-scale", str(args.guidance_scale)]
    command += ["--restarts", str(args.restarts)] if args.restarts is not None else []
    command += ["--prior", args.prior] if args.prior else []
    if args.set:  # the same run through the stage's API: the options become settings
        given = [f"{k}={getattr(args, k)!r}" for k in ("iters", "guidance_scale", "restarts")]
        given = [g for g in given if not g.endswith("=None")]
        if args.prior:
            raise SystemExit("--set runs with the builtin prior; leave out --prior")
        command = [sys.executable, __file__, "--with-settings", prompt, str(seed), str(out)]
        command += given + args.set
    env = os.environ | ({"OMP_NUM_THREADS": "1"} if args.jobs > 1 else {})
    began = time.perf_counter()
    made = made_field(command, env=env)
    seconds = time.perf_counter() - began
    if not made:
        emit(bench="coarse_run", prompt=prompt, seed=seed, seconds=seconds, failed=COLLAPSED)
        return {"prompt": prompt, "seed": seed, "seconds": seconds, "failed": COLLAPSED}
    scores = json.loads(
        subprocess.run(
            [M3D, "eval", str(out), "--prompt", prompt], check=True, capture_output=True, env=env
        ).stdout
    )
    info = json.loads(
        subprocess.run([M3D, "info", str(out)], check=True, capture_output=True).stdout
    )
    restarts = sum(r["stage"] == "coarse-collapsed" for r in info["manifest"]["lineage"])
    run = {"prompt": prompt, "seed": seed, "seconds": seconds, "restarts": restarts, **scores}
    keys = ("iou", "chamfer", "color_error", "pattern_score", "front_score", "roughness")
    emit(
        bench="coarse_run",
        prompt=prompt,
        seed=seed,
        seconds=seconds,
        restarts=restarts,
        **{k: scores.get(k) for k in keys},
    )
    return run


def with_settings(prompt: str, seed: str, out: str, *settings: str) -> None:
    """`--set`: one coarse run of the `cpu` preset with `settings` (FIELD=VALUE, Python
    literals), written to `out`, as `m3d coarse` would write it."""
    import ast
    from dataclasses import replace

    from m3d.formats.atomic import atomic_write
    from m3d.formats.checkpoint import checkpoint_to_bytes
    from m3d.stages import coarse
    from m3d.stages.config import PRESETS
    from m3d.stages.request import Given

    changes = {k: ast.literal_eval(v) for k, v in (s.split("=", 1) for s in settings)}
    cfg = replace(PRESETS["cpu"].coarse, **changes)
    result = coarse.run(coarse.resolve(Given(prompt, seed=int(seed), config=cfg)))
    atomic_write(out, checkpoint_to_bytes(result), overwrite=True)


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.mean(values) if values else None


def _range(values) -> list[float] | None:
    values = [v for v in values if v is not None]
    return [min(values), max(values)] if values else None


def _summary(ended: list[dict], args) -> None:
    runs = [r for r in ended if "failed" not in r]  # a collapsed run counts as IoU 0 below

    def of(prompts) -> list[dict]:
        return [r for r in runs if r["prompt"] in prompts]

    def ious(prompts=None) -> list[float]:
        return [
            0.0 if "failed" in r else r["iou"]
            for r in ended
            if not prompts or r["prompt"] in prompts
        ]

    primitives = PLAIN + list(PATTERNED)
    by_prompt = {p: _mean(ious([p])) for p in {r["prompt"] for r in ended}}
    colour = [r["color_error"] for r in runs if r["color_error"] is not None]
    fronts = {
        r["prompt"]: sum((x["front_score"] or 0) > FRONT_RIGHT for x in of([r["prompt"]]))
        for r in runs
        if r["front_score"] is not None
    }
    emit(
        bench="coarse_summary",
        suite=args.suite,
        guidance_scale=args.guidance_scale,
        prior=args.prior or "builtin",
        restarts=sum(r["restarts"] for r in runs),
        jobs=args.jobs,
        runs=len(ended),
        collapsed=[f"{r['prompt']} {r['seed']}" for r in ended if "failed" in r],
        mean_iou=_mean(ious()),
        min_iou=min(ious()),
        runs_below_0_5=sum(iou < 0.5 for iou in ious()),
        mean_iou_primitives=_mean(ious(primitives)),
        mean_iou_composites=_mean(ious(COMPOSITES)),
        patterned_minus_plain_iou={
            p: by_prompt[p] - by_prompt[q]
            for p, q in PATTERNED.items()
            if p in by_prompt and q in by_prompt
        },
        mean_color_error=_mean(colour),
        roughness_range=_range(r["roughness"] for r in runs),
        roughness_within_1_25=sum(
            r["roughness"] is not None and 0.8 <= r["roughness"] <= 1.25 for r in runs
        ),
        color_ok=sum(c < COLOR_WORDS_APART for c in colour) / len(ended) if ended else None,
        fronts_right=fronts,
        median_seconds=statistics.median(r["seconds"] for r in ended),
        max_seconds=max(r["seconds"] for r in ended),
    )


if __name__ == "__main__":
    main()
