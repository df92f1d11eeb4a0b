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


def test_a_sweep_variant_without_a_record_still_has_its_cell(tmp_path, turntable):
    """The grid comes from the sweep's variables, which every record carries: with the folder
    of cubes-green-torus gone, the table is still 2 x 2, that cell saying so."""
    out = batch_folder(tmp_path, JOBS, turntable, failed={"broken"})
    (gone,) = [p for p in out.iterdir() if p.name.startswith("cubes-green-torus-")]
    shutil.rmtree(gone)
    write_report(out)
    page = (out / "index.html").read_text()
    assert "<table class=sweep-grid data-rows=2 data-columns=2>" in page
    assert page.count("<td class=missing>no job</td>") == 1
    table = page.split("<table class=sweep-grid")[1].split("</table>")[0]
    rows = table.split("<tr>")[2:]  # after the head's row
    assert [row.count("<td class=missing>") for row in rows] == [0, 1], "green, torus"
    assert rows[1].startswith("<th scope=row>green</th>") and "a green cube" in rows[1]


def _edited(out: Path, name: str, change) -> Path:
    """The job.json of the job `name` in OUTDIR, rewritten by `change` (record -> text or
    bytes)."""
    (path,) = [p / "job.json" for p in out.iterdir() if p.name.startswith(f"{name}-")]
    text = change(json.loads(path.read_text()))
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


EDITS = {
    "seed a word": (lambda r: json.dumps({**r, "seed": "zero"}), "seed: 'zero' is not an integer"),
    "time a word": (lambda r: json.dumps({**r, "total_s": "abc"}), "total_s: 'abc' is not a"),
    "no prompt": (
        lambda r: json.dumps({k: v for k, v in r.items() if k != "prompt"}),
        "no 'prompt'",
    ),
    "status": (lambda r: json.dumps({**r, "status": "great"}), "status: 'great'; a record says"),
    "file outside": (
        lambda r: json.dumps({**r, "files": ["../../x.glb"]}),
        "files: ['../../x.glb']",
    ),
    "link": (lambda r: json.dumps({**r, "turntable": "javascript:alert(1)"}), "turntable: 'javas"),
    "score a word": (lambda r: json.dumps({**r, "scores": {"iou": "high"}}), "scores: {'iou': 'h"),
    "values a list": (lambda r: json.dumps({**r, "values": ["red"]}), "values: ['red'] is not"),
    "a list": (lambda r: json.dumps([r]), "not a JSON object"),
    "cut short": (lambda r: json.dumps(r)[:40], "not JSON"),
    "nested": (lambda r: "[" * 100_000 + "]" * 100_000, "not JSON (nested deeper than 64"),
    "infinite": (lambda r: json.dumps(r)[:-1] + ', "total_s": 1e400}', "not JSON (1e400 is too"),
    "not text": (lambda r: b'{"id": "\xff"}', "not UTF-8 text"),
}


@pytest.mark.parametrize("edit", list(EDITS))
def test_batch_report_over_a_hand_edited_record_names_it_and_reports_the_rest(
    m3d, tmp_path, turntable, edit
):
    change, problem = EDITS[edit]
    out = batch_folder(tmp_path, JOBS[:2] + JOBS[3:], turntable, failed={"broken"})
    path = _edited(out, "a-red-cube", change)
    result = m3d("batch", "report", str(out))
    lines = result.stderr.decode().splitlines()
    assert result.returncode == 2 and len(lines) == 2, lines
    assert lines[0] == f"batch: 2 jobs in {out / 'index.html'} and {out / 'results.jsonl'}"
    assert lines[1].startswith(f"m3d batch: error: {path}: not a job record m3d wrote (")
    assert problem in lines[1] and lines[1].endswith(
        "left out of the report: fix it, or delete it and run the batch again"
    )
    results = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(r["name"] for r in results) == ["a-white-torus", "broken"]  # folder order
    assert "a red cube" not in (out / "index.html").read_text()


def test_a_hand_edited_record_is_not_taken_for_done(tmp_path, turntable):
    """A batch run again over a record that is not one runs its job again."""
    from m3d.batch.executors import Batch
    from m3d.batch.jobs import read_jobs

    out = batch_folder(tmp_path, JOBS[:1] + JOBS[3:], turntable)
    _edited(out, "a-red-cube", lambda r: json.dumps({**r, "files": "a-red-cube.glb"}))
    events = []
    batch = Batch(read_jobs(tmp_path / "jobs.jsonl"), out, False, lambda *e: events.append(e))
    assert [job.name for job in batch.waiting] == ["a-red-cube"]
    assert [(what, job.name) for what, job, _ in events] == [("skipped", "a-white-torus")]
