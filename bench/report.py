"""The batch report of 12 jobs: its load time in headless Chromium and its size on disk per job.

The report reads nothing but the jobs' records (job.json) and turntables, so the batch folder
is built without running the jobs (tests/builders.py `batch_folder`): the records that
m3d.batch.pipeline writes for the jobs of a real job file (read by m3d.batch.jobs): 5 plain
jobs, one of them failed, and a 2 x 2 sweep on a shared base with a sweep of one variable
beside it (12 jobs), each with the turntable `m3d render` makes in a batch (6 views of 128
pixels) of MESH (default: the test figure's .glb). The page is written by
m3d.batch.report.write_report, then loaded `--loads` times from file:// by
tests/viewers/report_check.mjs (puppeteer-core, Debian's Chromium): the median time to the
load event, and the sizes of index.html and of what the page loads (the page and every
turntable), per job.

    .venv/bin/python bench/report.py [--mesh cube.glb] [--loads 7]
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
from builders import batch_folder, figure_mesh  # noqa: E402
from common import M3D, emit  # noqa: E402

from m3d.batch.report import write_report  # noqa: E402
from m3d.stages.config import BATCH_TURNTABLE  # noqa: E402

TURNTABLE = ["--views", str(BATCH_TURNTABLE.views), "--size", str(BATCH_TURNTABLE.size)]

CHECK = Path(__file__).parents[1] / "tests" / "viewers" / "report_check.mjs"
SWEEP = {"colour": ["blue", "green"], "shape": ["cube", "torus"]}
JOBS = [
    {"prompt": "a red cube"},
    {"prompt": "a blue sphere"},
    {"prompt": "a green torus"},
    {"prompt": "a white cylinder"},
    {"name": "broken", "prompt": "a red sphere"},
    {"name": "colours", "prompt": "a {colour} {shape}", "base": "a white cube", "vars": SWEEP},
    {"name": "one", "prompt": "a {colour} cone", "vars": {"colour": ["red", "blue"]}},
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", type=Path, default=None, help="The mesh of every turntable.")
    parser.add_argument("--loads", type=int, default=7)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        mesh = args.mesh
        if mesh is None:
            from m3d.formats.mesh_export import EXPORTERS

            mesh = root / "figure.glb"
            mesh.write_bytes(EXPORTERS[".glb"](figure_mesh(), "figure")["figure.glb"])
        turntable = root / "turntable.png"
        command = [M3D, "render", str(mesh), "-o", str(turntable), *TURNTABLE]
        subprocess.run(command, check=True, capture_output=True)
        out = batch_folder(root, JOBS, turntable.read_bytes(), failed={"broken"})
        _, page, _ = write_report(out)
        jobs = len(list(out.glob("*/job.json")))
        check = ["node", str(CHECK), str(page), str(args.loads)]
        check = subprocess.run(check, check=True, capture_output=True, text=True)
        seen = json.loads(check.stdout)
        loaded = [Path(r.removeprefix("file://")) for r in seen["requests"]]
        html_bytes, loaded_bytes = page.stat().st_size, sum(p.stat().st_size for p in loaded)
        emit(
            bench="report",
            jobs=jobs,
            mesh=mesh.name,
            load_ms_median=round(statistics.median(seen["load_ms"]), 1),
            load_ms=[round(t, 1) for t in seen["load_ms"]],
            index_html_bytes=html_bytes,
            index_html_bytes_per_job=round(html_bytes / jobs),
            loaded_bytes_per_job=round(loaded_bytes / jobs),
            turntable_bytes=turntable.stat().st_size,
            requests_outside=len(seen["outside"]),
            sweeps=seen["sweeps"],
        )


if __name__ == "__main__":
    main()
