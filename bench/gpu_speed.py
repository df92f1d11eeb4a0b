"""Coarse and refine iterations per second of a preset, measured through the real commands.

Runs `m3d --device D coarse "a red cube" --preset P --iters N -o FIELD` and then
`m3d --device D refine FIELD --preset P --iters N -o MESH` (the builtin priors, the default),
each as a subprocess, and reads their progress lines on stderr
(`coarse: iteration 30/30 (100%), sds_grad2 ..., 7.89 it/s, ETA 0:00:00`). Prints one JSON line
per stage:

- `it_per_s`: the rate of the last progress line, as the command reports it (from the start
  of the command's progress, so it includes the first iteration's set-up);
- `steady_it_per_s`: iterations between the first and the last progress line over the time
  between them, as this script timed their arrival (set-up excluded; null when the run
  printed a single line).

A stage that runs past `--timeout` is sent SIGTERM (coarse then saves what it has, so refine can
still start from it) and reported with `"complete": false` and the rate of its last line.
Baseline in the same run: none on the GPU itself; compare with the `cpu` preset's rates on the
CPU (`--device cpu --preset cpu`, also how this script's parsing is checked without a GPU).

    .venv/bin/python bench/gpu_speed.py [--device cuda] [--preset paper] [--iters 30] [--timeout S]
"""

import argparse
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

M3D = str(Path(sys.executable).parent / "m3d")
LINE = re.compile(r"^(\w+): iteration (\d+)/(\d+) \(\d+%\).*?, ([0-9.]+) it/s, ETA ")


def parse_progress(line: str) -> tuple[str, int, int, float] | None:
    """(stage, step, total, it/s) of a progress line, or None for any other line."""
    match = LINE.match(line.strip())
    if match is None:
        return None
    stage, step, total, rate = match.groups()
    return stage, int(step), int(total), float(rate)


def run_stage(command: list[str], timeout: float) -> dict:
    """Run one m3d command; its progress lines timed as they arrive, stderr echoed to ours."""
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    seen: list[tuple[float, int, int, float]] = []  # (arrival, step, total, it/s)

    def read() -> None:
        for line in process.stderr:
            sys.stderr.write(line)
            parsed = parse_progress(line)
            if parsed is not None:
                seen.append((time.monotonic(), *parsed[1:]))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        returncode = process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.terminate()
        returncode = process.wait(timeout=60)
    reader.join(timeout=10)
    result: dict = {"returncode": returncode, "it_per_s": None, "steady_it_per_s": None}
    if seen:
        last = seen[-1]
        result |= {"iters": last[1], "of": last[2], "it_per_s": last[3]}
        result["complete"] = returncode == 0 and last[1] == last[2]
        if len(seen) > 1 and last[0] > seen[0][0]:
            result["steady_it_per_s"] = (last[1] - seen[0][1]) / (last[0] - seen[0][0])
    else:
        result["complete"] = False
    return result


def device_name(device: str) -> str:
    import torch

    if device == "cuda":
        if not torch.cuda.is_available():
            sys.exit("gpu_speed.py: --device cuda: no CUDA device is available to torch here")
        return torch.cuda.get_device_name()
    return "cpu"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--device", choices=["cuda", "cpu"], default="cuda")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--prompt", default="a red cube")
    parser.add_argument("--timeout", type=float, default=150, help="seconds per stage")
    args = parser.parse_args()
    name = device_name(args.device)
    from m3d.stages.config import PRESETS

    preset = PRESETS[args.preset]
    group = [M3D, "--device", args.device]
    common = ["--preset", args.preset, "--iters", str(args.iters), "--overwrite"]
    failed = False
    with tempfile.TemporaryDirectory() as folder:
        field, mesh = Path(folder) / "x.field.m3d", Path(folder) / "x.mesh.m3d"
        stages = {
            "coarse": (
                [*group, "coarse", args.prompt, *common, "--save-every", str(10**6)],
                field,
                preset.coarse.batch,
            ),
            "refine": ([*group, "refine", str(field), *common], mesh, preset.refine.batch),
        }
        for stage, (command, output, batch) in stages.items():
            if stage == "refine" and not field.exists():
                emit(
                    bench="gpu",
                    stage=stage,
                    preset=args.preset,
                    batch=batch,
                    device=name,
                    it_per_s=None,
                    complete=False,
                    skipped="coarse wrote no field",
                )
                failed = True
                continue
            result = run_stage([*command, "-o", str(output)], args.timeout)
            failed |= result["it_per_s"] is None
            emit(bench="gpu", stage=stage, preset=args.preset, batch=batch, device=name, **result)
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
