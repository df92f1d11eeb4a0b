"""How long `m3d --help` and `m3d info` take to start, against a bare `python -c pass`.

.venv/bin/python bench/cli_startup.py [--repeats 7]
"""

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))

from builders import tiny_checkpoint  # noqa: E402
from common import emit, median_seconds  # noqa: E402

from m3d.formats.checkpoint import checkpoint_to_bytes  # noqa: E402

M3D = str(Path(sys.executable).parent / "m3d")


def timed(args: list[str], repeats: int) -> float:
    return median_seconds(lambda: subprocess.run(args, check=True, capture_output=True), repeats)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=7)
    repeats = parser.parse_args().repeats
    baseline = timed([sys.executable, "-c", "pass"], repeats)
    torch_import = timed([sys.executable, "-c", "import torch"], repeats)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "x.m3d"
        path.write_bytes(checkpoint_to_bytes(tiny_checkpoint()))
        runs = {
            "m3d --help": [M3D, "--help"],
            "m3d info": [M3D, "info", str(path)],
            "m3d cameras -n 8": [M3D, "cameras", "-n", "8"],
        }
        for name, args in runs.items():
            seconds = timed(args, repeats)
            emit(
                bench="cli_startup",
                command=name,
                seconds=round(seconds, 4),
                baseline="python -c pass",
                baseline_seconds=round(baseline, 4),
                ratio=round(seconds / baseline, 2),
                import_torch_seconds=round(torch_import, 4),
                repeats=repeats,
            )


if __name__ == "__main__":
    main()
