"""`m3d batch` executors: the same jobs one at a time, two at a time, and as local Ray tasks.

Six jobs of the `cpu` preset (six builtin-world prompts, the coarse stage at `--iters`
iterations, no refine, a .glb, a turntable and `m3d eval` each) are run by the real command,
into a fresh folder each time: sequentially (`--jobs 1`), `--jobs 2`, and `--ray` on a local Ray
instance with one CPU a job (so two at a time on two cores). Per executor: the wall time of
the whole batch and the sum of the jobs' own stage times; the executor's overhead per job is
the wall time beyond the job time it ran, divided among the jobs and multiplied by the jobs at
a time. A local Ray instance also costs its start and stop once a batch (`ray.init()` and
`ray.shutdown()` in a process of their own, timed here too); Ray's cost per job is its wall
time beyond `--jobs 2`'s, less that, times two jobs at a time, divided among the jobs. Goals:
Ray adds under 3 s a job; `--jobs 2` is no slower than sequential.

    .venv/bin/python bench/batch.py [--iters 20]
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import M3D, emit  # noqa: E402

PROMPTS = [
    "a red cube",
    "a blue sphere",
    "a green cylinder",
    "a yellow cone",
    "a purple torus",
    "a white sphere",
]
EXECUTORS = {
    "sequential": ["--jobs", "1"],
    "jobs-2": ["--jobs", "2"],
    "ray-local": ["--ray", "--cpus", "1"],
}
AT_A_TIME = {"sequential": 1, "jobs-2": 2, "ray-local": 2}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iters", type=int, default=20)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        jobs = Path(folder) / "jobs.jsonl"
        jobs.write_text(
            "".join(
                json.dumps(
                    {"prompt": p, "preset": "cpu", "coarse": {"iters": args.iters}, "refine": False}
                )
                + "\n"
                for p in PROMPTS
            )
        )
        rows = {}
        for name, options in EXECUTORS.items():
            out = Path(folder) / name
            start = time.perf_counter()
            result = subprocess.run(
                [str(M3D), "batch", str(jobs), "-o", str(out), *options],
                capture_output=True,
                text=True,
            )
            wall = time.perf_counter() - start
            if result.returncode != 0:
                raise SystemExit(result.stderr)
            lines = (out / "results.jsonl").read_text().splitlines()
            records = [json.loads(line) for line in lines]
            job_s = sum(r["total_s"] for r in records)
            overhead = (wall * AT_A_TIME[name] - job_s) / len(records)
            rows[name] = wall
            emit(
                bench="batch",
                executor=name,
                jobs=len(records),
                wall_s=round(wall, 1),
                job_s=round(job_s, 1),
                overhead_per_job_s=round(overhead, 1),
            )
        start = time.perf_counter()
        subprocess.run(
            [sys.executable, "-c", "import ray; ray.init(include_dashboard=False); ray.shutdown()"],
            capture_output=True,
            check=True,
        )
        ray_start = time.perf_counter() - start
        per_job = (rows["ray-local"] - rows["jobs-2"] - ray_start) * 2 / len(PROMPTS)
        emit(
            bench="batch_summary",
            ray_start_stop_s=round(ray_start, 1),
            ray_per_job_s=round(per_job, 1),
            jobs2_over_sequential=round(rows["jobs-2"] / rows["sequential"], 3),
            ray_over_jobs2=round(rows["ray-local"] / rows["jobs-2"], 3),
            ray_extra_per_job_s=round((rows["ray-local"] - rows["jobs-2"]) * 2 / len(PROMPTS), 1),
        )


if __name__ == "__main__":
    main()
