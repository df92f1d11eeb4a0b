"""What a batch leaves to look at: `results.jsonl` for machines, `index.html` for people.

`index.html` is one static page with its style and script inline (it works offline and from a
file:// URL): a card per job with its turntable, prompt, seed, status, scores, time and links to
its files; the jobs of a sweep in a grid of their own, the base first; buttons that sort the
cards by IoU, colour error or time. Both are built from the job.json of every job folder, so
`m3d batch report OUTDIR` rebuilds them from what is on disk.
"""

import html
import json
from pathlib import Path

from m3d.formats.atomic import atomic_write

STYLE = """
body { font: 14px system-ui, sans-serif; margin: 1.5em; background: #fafafa; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.1em; margin-top: 1.5em; }
.grid { display: flex; flex-wrap: wrap; gap: 12px; }
.card { background: #fff; border: 1px solid #ddd; border-radius: 6px; padding: 8px; width: 384px; }
.card.failed { border-color: #c33; background: #fff5f5; }
.card img { width: 384px; height: 128px; object-fit: contain; background: #fff; display: block; }
.prompt { font-weight: 600; margin: 6px 0 2px; } .meta { color: #555; font-size: 12px; }
.error { color: #a00; font-family: monospace; font-size: 12px; white-space: pre-wrap; }
.base { outline: 2px solid #58a; } button { margin-right: 6px; }
"""

SCRIPT = """
function sortBy(key, ascending) {
  for (const grid of document.querySelectorAll('.grid')) {
    const cards = [...grid.children];
    const value = (c) => { const v = parseFloat(c.dataset[key]);
      return isNaN(v) ? (ascending ? Infinity : -Infinity) : v; };
    cards.sort((a, b) => ascending ? value(a) - value(b) : value(b) - value(a));
    cards.forEach((c) => grid.appendChild(c));
  }
}
"""


def records(outdir: Path) -> list[dict]:
    """The job.json of every job folder in OUTDIR, oldest first."""
    found = []
    for path in sorted(outdir.glob("*/job.json")):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(record, dict) and "id" in record:
            found.append(record)
    return found


def write_report(outdir: Path, jobs_order: list[str] | None = None) -> tuple[Path, Path]:
    """Write OUTDIR/results.jsonl and OUTDIR/index.html; `jobs_order`: job ids in the job
    file's order (else the folders' order)."""
    found = records(outdir)
    if jobs_order is not None:
        rank = {job_id: i for i, job_id in enumerate(jobs_order)}
        found.sort(key=lambda r: rank.get(r["id"], len(rank)))
    lines = "".join(json.dumps(_result(r), sort_keys=True) + "\n" for r in found)
    atomic_write(outdir / "results.jsonl", lines.encode(), overwrite=True)
    atomic_write(outdir / "index.html", page(found).encode(), overwrite=True)
    return outdir / "results.jsonl", outdir / "index.html"


def _result(record: dict) -> dict:
    keys = (
        "id",
        "name",
        "prompt",
        "seed",
        "status",
        "error",
        "sweep",
        "values",
        "source",
        "scores",
        "seconds",
        "total_s",
        "files",
        "turntable",
        "ran_on",
    )
    return {key: record.get(key) for key in keys}


def page(found: list[dict]) -> str:
    """The report's HTML."""
    done = sum(r["status"] == "done" for r in found)
    groups: dict[str | None, list[dict]] = {}
    for record in found:
        groups.setdefault(record.get("sweep"), []).append(record)
    sections = []
    for sweep, members in groups.items():
        members.sort(key=lambda r: r["name"] != f"{sweep}-base")  # the base first
        title = "Jobs" if sweep is None else f"Sweep {html.escape(sweep)}"
        cards = "\n".join(
            _card(r, base=sweep is not None and r["name"] == f"{sweep}-base") for r in members
        )
        sections.append(f"<h2>{title}</h2>\n<div class=grid>\n{cards}\n</div>")
    buttons = (
        "<button onclick=\"sortBy('iou', false)\">IoU, best first</button>"
        "<button onclick=\"sortBy('color', true)\">colour error, best first</button>"
        "<button onclick=\"sortBy('time', true)\">time, fastest first</button>"
    )
    return (
        "<!doctype html>\n<html lang=en>\n<head><meta charset=utf-8>"
        f"<title>m3d batch: {done} of {len(found)} done</title>\n<style>{STYLE}</style>\n"
        f"<script>{SCRIPT}</script></head>\n<body>\n<h1>m3d batch: {done} of {len(found)} "
        f"jobs done</h1>\n<p>{buttons} <a href=results.jsonl>results.jsonl</a></p>\n"
        + "\n".join(sections)
        + "\n</body>\n</html>\n"
    )


def _card(record: dict, base: bool) -> str:
    scores = record.get("scores") or {}
    iou, color = scores.get("iou"), scores.get("color_error")
    against = scores.get("iou_against")
    job = html.escape(record["id"])
    parts = [
        f"<div class='card{' failed' if record['status'] != 'done' else ''}"
        f"{' base' if base else ''}' data-iou='{_number(iou)}' data-color='{_number(color)}' "
        f"data-time='{_number(record.get('total_s'))}'>"
    ]
    if record.get("turntable"):
        parts.append(
            f"<img src='{job}/{html.escape(record['turntable'])}' "
            f"alt='turntable of {html.escape(record['prompt'])}'>"
        )
    parts.append(f"<div class=prompt>{html.escape(record['prompt'])}</div>")
    meta = [f"seed {record['seed']}", record["status"], f"{record.get('total_s', 0):.0f} s"]
    if iou is not None:
        meta.append(f"IoU {iou:.3f}")
    if color is not None:
        meta.append(f"colour error {color:.1f}")
    if against is not None:
        meta.append(f"IoU with base {against:.3f}")
    if base:
        meta.append("base")
    parts.append(f"<div class=meta>{html.escape(' · '.join(meta))}</div>")
    if record.get("error"):
        parts.append(f"<div class=error>{html.escape(record['error'])}</div>")
    links = [f"<a href='{job}/{html.escape(f)}'>{html.escape(f)}</a>" for f in record["files"]]
    links.append(f"<a href='{job}/log.txt'>log</a>")
    parts.append(f"<div class=meta>{' '.join(links)}</div></div>")
    return "".join(parts)


def _number(value) -> str:
    return "" if value is None else f"{float(value):.6g}"
