"""The batch report (m3d/batch/report.py) of a batch folder as `m3d batch` leaves it (built by
tests/builders.py `batch_folder` from a real job file, with the turntable `m3d render` makes of
a figure red in front and blue behind), read as HTML and in headless Chromium: it loads from
file:// asking for nothing outside its folder, a drag or an arrow key turns the object, a
2 x 2 sweep is a 2 x 2 table beside its base, a failed job shows its message, the status
filter and the sort work."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from builders import batch_folder, figure_mesh

from m3d.batch.report import write_report

CHECK = Path(__file__).parent / "viewers" / "report_check.mjs"
SWEEP = {"colour": ["blue", "green"], "shape": ["cube", "torus"]}
JOBS = [
    {"prompt": "a red cube"},
    {"name": "broken", "prompt": "a blue sphere"},
    {"name": "cubes", "prompt": "a {colour} {shape}", "base": "a white sphere", "vars": SWEEP},
    {"prompt": "a white torus"},
]


@pytest.fixture(scope="module")
def turntable(tmp_path_factory) -> bytes:
    """The turntable grid `m3d render` makes (6 views of 64 pixels) of the figure's .glb."""
    from helpers import invoke

    from m3d.formats.mesh_export import EXPORTERS

    folder = tmp_path_factory.mktemp("figure")
    (folder / "fig.glb").write_bytes(EXPORTERS[".glb"](figure_mesh(), "fig")["fig.glb"])
    args = ["--views", "6", "--size", "64"]
    out = invoke(["render", str(folder / "fig.glb"), "-o", str(folder / "t.png"), *args])
    assert out.returncode == 0, out.stderr.decode()
    return (folder / "t.png").read_bytes()


@pytest.fixture(scope="module")
def report(tmp_path_factory, turntable) -> Path:
    out = batch_folder(tmp_path_factory.mktemp("batch"), JOBS, turntable, failed={"broken"})
    write_report(out)
    return out / "index.html"


def test_the_page_lays_out_a_sweep_by_its_variables_and_escapes_the_error(report):
    page = report.read_text()
    assert "m3d batch: 7 of 8 jobs done" in page and "Sweep cubes" in page
    prompts = ("a white sphere", "a blue cube", "a blue torus", "a green cube", "a green torus")
    order = [page.index(f"<div class=prompt>{p}</div>") for p in prompts]
    assert order == sorted(order), "the base, then the rows (colour) across the columns (shape)"
    assert "colour ↓ shape →" in page
    assert "--threshold &#x27;&lt;999&gt;&#x27; leaves no surface of broken" in page
    assert "<999>" not in page
    head = page.split("<body>")[0]
    assert "http" not in head and "<link" not in head and "src=" not in head, "nothing fetched"


def _browser_check(page: Path, loads: int = 1) -> dict:
    if not shutil.which("chromium") or not (CHECK.parent / "node_modules").is_dir():
        pytest.skip("needs Debian's chromium and `npm ci` in tests/viewers (make test does it)")
    command = ["node", str(CHECK), str(page), str(loads)]
    out = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_in_chromium_the_report_turns_filters_sorts_and_fetches_nothing_from_outside(report):
    seen = _browser_check(report)
    assert seen["errors"] == [] and seen["broken"] == [], seen
    assert seen["outside"] == [] and seen["requests"][0] == report.as_uri(), seen["requests"]
    assert len(seen["requests"]) == 1 + 7 and seen["images"] == 7, "the page and 7 turntables"
    turn = seen["turn"]
    assert turn["before"] == {"frame": 0, "views": 6, "left": "0px"}, turn
    # 128 pixels a view (the turntable's own), 6 views: 21.3 pixels a step; 50 pixels: 2 views
    assert turn["dragged"] == {"frame": 2, "views": 6, "left": "-256px"}, turn
    assert turn["shown_changed"], "the drag changed what the turntable shows"
    assert turn["keyed"]["frame"] == 1, "the left arrow turns it back one view"
    assert seen["sweeps"] == [{"rows": 2, "columns": 2, "cards": [[1, 1], [1, 1]], "bases": 1}]
    assert seen["filter"]["failed"] == ["failed"]
    assert seen["filter"]["done"] == ["done"] * 7 and len(seen["filter"]["every"]) == 8
    ious = [float(v) for v in seen["sorted"] if v]
    assert len(ious) == 2 and ious == sorted(ious, reverse=True), seen["sorted"]
