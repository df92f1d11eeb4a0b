"""What a batch leaves to look at: `results.jsonl` for machines, `index.html` for people.

`index.html` is one static page with its style and script inline (it works offline and from a
file:// URL, and asks for nothing but the jobs' own files): a card per job with its prompt,
seed, status, scores, time, links to its files and, for a failed job, its error. A card's
turntable (the `m3d render` grid of the job: shaded views above, the same views without
texture below) shows one view at a time, shaded over textureless; dragging it, or the arrow
keys on it, turns the object through the views. A sweep is a table with its first variable's
values as rows and the others' as columns (every value its records name, so a variant without
a record still has its cell), its base beside it. The status filter hides the cards of other
statuses; the sort buttons order the list of jobs outside sweeps by IoU, colour error or time.
Both files are built from the job.json of every job folder (m3d.batch.records: checked, and a
record that is not one is left out and said), so `m3d batch report OUTDIR` rebuilds them from
what is on disk.
"""

import html
import itertools
import json
import math
from pathlib import Path
from urllib.parse import quote

from m3d.batch.records import BadRecord, in_batch, read_record
from m3d.formats.atomic import atomic_write

MAX_CELLS = 100_000  # the most jobs a job file makes (BatchConfig.max_jobs at its highest)
STYLE = """
body { font: 14px system-ui, sans-serif; margin: 1.5em; background: #fafafa; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.1em; margin-top: 1.5em; }
.grid { display: flex; flex-wrap: wrap; gap: 12px; }
.card { background: #fff; border: 1px solid #ddd; border-radius: 6px; padding: 8px;
  width: 384px; display: flex; gap: 10px; box-sizing: border-box; }
.card.failed { border-color: #c33; background: #fff5f5; }
.info { min-width: 0; flex: 1; overflow-wrap: anywhere; }
.turn { position: relative; overflow: hidden; width: 128px; height: 256px; flex: none;
  background: #fff; cursor: grab; touch-action: none; user-select: none; }
.turn:focus { outline: 2px solid #58a; } .turn.dragging { cursor: grabbing; }
.turn img { position: absolute; top: 0; left: 0; height: 100%; pointer-events: none; }
.none { width: 128px; flex: none; color: #888; font-size: 12px; }
.prompt { font-weight: 600; margin: 0 0 2px; } .meta { color: #555; font-size: 12px; }
.error { color: #a00; font-family: monospace; font-size: 12px; white-space: pre-wrap; }
.base { outline: 2px solid #58a; } button { margin-right: 6px; }
.sweep { display: flex; gap: 16px; align-items: flex-start; }
.sweep table { border-collapse: collapse; } .sweep th { font-weight: 600; padding: 4px; }
.sweep td { padding: 4px; vertical-align: top; } .missing { color: #888; }
.hidden { display: none; }
"""

SCRIPT = """
function setFrame(turn, frame) {
  const views = Number(turn.dataset.views) || 1;
  frame = ((frame % views) + views) % views;
  turn.dataset.frame = frame;
  turn.setAttribute('aria-valuenow', frame);
  turn.querySelector('img').style.left = -frame * turn.clientWidth + 'px';
}
function setUp(turn) {
  const image = turn.querySelector('img');
  const ready = () => {  // a turntable grid: views side by side, two rows
    const views = Math.max(1, Math.round(2 * image.naturalWidth / image.naturalHeight));
    turn.dataset.views = views;
    turn.setAttribute('aria-valuemax', views - 1);
    setFrame(turn, 0);
  };
  if (image.complete && image.naturalWidth) ready(); else image.addEventListener('load', ready);
  let start = null;
  turn.addEventListener('pointerdown', (e) => {
    start = { x: e.clientX, frame: Number(turn.dataset.frame) || 0 };
    turn.setPointerCapture(e.pointerId);
    turn.classList.add('dragging');
    turn.focus();
    e.preventDefault();
  });
  turn.addEventListener('pointermove', (e) => {  // across the view: one whole turn
    if (start === null) return;
    const step = turn.clientWidth / (Number(turn.dataset.views) || 1);
    setFrame(turn, start.frame + Math.round((e.clientX - start.x) / step));
  });
  const stop = () => { start = null; turn.classList.remove('dragging'); };
  turn.addEventListener('pointerup', stop);
  turn.addEventListener('pointercancel', stop);
  turn.addEventListener('keydown', (e) => {
    const by = { ArrowRight: 1, ArrowLeft: -1 }[e.key];
    if (by === undefined) return;
    setFrame(turn, (Number(turn.dataset.frame) || 0) + by);
    e.preventDefault();
  });
}
function sortBy(key, ascending) {
  for (const grid of document.querySelectorAll('.grid')) {
    const cards = [...grid.children];
    const value = (c) => { const v = parseFloat(c.dataset[key]);
      return isNaN(v) ? (ascending ? Infinity : -Infinity) : v; };
    cards.sort((a, b) => ascending ? value(a) - value(b) : value(b) - value(a));
    cards.forEach((c) => grid.appendChild(c));
  }
}
function showStatus(status) {
  for (const card of document.querySelectorAll('.card')) {
    card.classList.toggle('hidden', status !== '' && card.dataset.status !== status);
  }
}
document.querySelectorAll('.turn').forEach(setUp);
"""


def records(outdir: Path) -> tuple[list[dict], list[str]]:
    """The record in the job.json of every job folder in OUTDIR, in the folders' order, and a
    line for each job.json left out (what is wrong with it, where)."""
    found, left_out = [], []
    for path in sorted(outdir.glob("*/job.json")):
        try:
            found.append(read_record(path))
        except OSError as error:
            left_out.append(f"{path}: cannot be read ({error.strerror or error}); left out")
        except BadRecord as error:
            left_out.append(
                f"{path}: not a job record m3d wrote ({error}); left out of the report: fix "
                "it, or delete it and run the batch again"
            )
    return found, left_out


def write_report(outdir: Path, jobs_order: list[str] | None = None) -> tuple[Path, Path, list]:
    """Write OUTDIR/results.jsonl and OUTDIR/index.html; `jobs_order`: job ids in the job
    file's order (else the folders' order). Returns the two paths and a line for each record
    left out."""
    found, left_out = records(outdir)
    if jobs_order is not None:
        rank = {job_id: i for i, job_id in enumerate(jobs_order)}
        found.sort(key=lambda r: rank.get(r["id"], len(rank)))
    lines = "".join(json.dumps(_result(r), sort_keys=True) + "\n" for r in found)
    atomic_write(outdir / "results.jsonl", lines.encode(), overwrite=True)
    atomic_write(outdir / "index.html", page(found).encode(), overwrite=True)
    return outdir / "results.jsonl", outdir / "index.html", left_out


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
        "variables",
        "source",
        "scores",
        "seconds",
        "total_s",
        "files",
        "turntable",
        "viewed",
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
        if sweep is None:
            cards = "\n".join(_card(r) for r in members)
            sections.append(f"<h2>Jobs</h2>\n<div class=grid>\n{cards}\n</div>")
        else:
            sections.append(f"<h2>Sweep {html.escape(sweep)}</h2>\n{_sweep(members)}")
    statuses = sorted({r["status"] for r in found})
    options = "".join(f"<option>{html.escape(s)}</option>" for s in statuses)
    controls = (
        f"<label>show <select id=status onchange='showStatus(this.value)'><option value=''>"
        f"every status</option>{options}</select></label> sort the jobs: "
        "<button onclick=\"sortBy('iou', false)\">IoU, best first</button>"
        "<button onclick=\"sortBy('color', true)\">colour error, best first</button>"
        "<button onclick=\"sortBy('time', true)\">time, fastest first</button>"
    )
    return (
        "<!doctype html>\n<html lang=en>\n<head><meta charset=utf-8>"
        f"<title>m3d batch: {done} of {len(found)} done</title>\n<style>{STYLE}</style>\n"
        f"</head>\n<body>\n<h1>m3d batch: {done} of {len(found)} jobs done</h1>\n"
        f"<p>{controls} <a href=results.jsonl>results.jsonl</a></p>\n"
        + "\n".join(sections)
        + f"\n<script>{SCRIPT}</script>\n</body>\n</html>\n"
    )


def _sweep(members: list[dict]) -> str:
    """A sweep's table: the first variable's values as rows, the others' as columns (one
    variable: a single row), a cell for each variant; the base (the job without values) beside
    it. The values are those the records' `variables` name (and any a variant has beyond
    them), so a variant whose record is missing still has its cell, saying so; where two
    records share a cell, the first (the job file's) is shown."""
    bases = [r for r in members if not r.get("values")]
    variants = [r for r in members if r.get("values")]
    variables = _variables(members)
    if math.prod(len(v) for v in variables.values()) > MAX_CELLS:  # not as m3d wrote it
        variables = _variables(variants, recorded=False)
    names = list(variables)
    across, down = (names, []) if len(names) == 1 else (names[1:], names[:1])

    def key(values: dict, among: list[str]) -> str:
        return " · ".join(str(values.get(v, "")) for v in among)

    def keys(among: list[str]) -> list[str]:
        combinations = itertools.product(*(variables[v] for v in among))
        return list(
            dict.fromkeys(key(dict(zip(among, c, strict=True)), among) for c in combinations)
        )

    rows, columns = keys(down), keys(across)
    cells: dict[tuple[str, str], dict] = {}
    for r in variants:
        cells.setdefault((key(r["values"], down), key(r["values"], across)), r)
    corner = " · ".join(across) if not down else f"{down[0]} ↓ {' · '.join(across)} →"
    head = "".join(f"<th scope=col>{html.escape(c)}</th>" for c in columns)
    body = []
    for row in rows:
        tds = []
        for column in columns:
            record = cells.get((row, column))
            tds.append(f"<td>{_card(record)}</td>" if record else "<td class=missing>no job</td>")
        label = f"<th scope=row>{html.escape(row)}</th>" if down else "<th></th>"
        body.append(f"<tr>{label}{''.join(tds)}</tr>")
    table = (
        f"<table class=sweep-grid data-rows={len(rows)} data-columns={len(columns)}>"
        f"<thead><tr><th>{html.escape(corner)}</th>{head}</tr></thead>"
        f"<tbody>{''.join(body)}</tbody></table>"
    )
    base = "".join(f"<div class=sweep-base>{_card(r, base=True)}</div>" for r in bases)
    return f"<div class=sweep>{base}{table}</div>"


def _variables(members: list[dict], recorded: bool = True) -> dict[str, list]:
    """A sweep's variables and their values, in order: those its records' `variables` name
    (unless not `recorded`), then any value a variant has that they do not."""
    variables: dict[str, list] = {}
    for record in members if recorded else []:
        for name, values in (record.get("variables") or {}).items():
            variables.setdefault(name, [])
            variables[name] += [v for v in values if v not in variables[name]]
    for record in members:
        for name, value in (record.get("values") or {}).items():
            variables.setdefault(name, [])
            if value not in variables[name]:
                variables[name].append(value)
    return variables


def _card(record: dict, base: bool = False) -> str:
    scores = record.get("scores") or {}
    iou, color = scores.get("iou"), scores.get("color_error")
    against = scores.get("iou_against")
    status = record["status"]
    classes = "card" + (" failed" if status != "done" else "") + (" base" if base else "")
    total = _number(record.get("total_s"))
    data = {"status": status, "iou": _number(iou), "color": _number(color), "time": total}
    attributes = " ".join(f"data-{k}='{html.escape(v)}'" for k, v in data.items())
    parts = [f"<div class='{classes}' {attributes}>"]
    prompt = html.escape(record["prompt"])
    if record.get("turntable"):
        parts.append(
            f"<div class=turn tabindex=0 role=slider aria-label='turn {prompt}' "
            f"aria-valuemin=0 aria-valuenow=0 data-frame=0><img draggable=false "
            f"src='{_href(record['turntable'])}' alt='turntable of {prompt}'></div>"
        )
    else:
        parts.append("<div class=none>no turntable</div>")
    parts.append(f"<div class=info><div class=prompt>{prompt}</div>")
    seed = "" if record.get("seed") is None else f"seed {record['seed']}"
    meta = [seed, status, f"{record.get('total_s') or 0:.0f} s"]
    if iou is not None:
        meta.append(f"IoU {iou:.3f}")
    if color is not None:
        meta.append(f"colour error {color:.1f}")
    if against is not None:
        meta.append(f"IoU with base {against:.3f}")
    if base:
        meta.append("base")
    parts.append(f"<div class=meta>{html.escape(' · '.join(m for m in meta if m))}</div>")
    if record.get("error"):
        parts.append(f"<div class=error>{html.escape(record['error'])}</div>")
    files = record.get("files") or []
    links = [f"<a href='{_href(f)}'>{html.escape(f.rsplit('/', 1)[-1])}</a>" for f in files]
    links.append(f"<a href='{_href(in_batch(record['id'], 'log.txt'))}'>log</a>")
    parts.append(f"<div class=meta>{' '.join(links)}</div></div></div>")
    return "".join(parts)


def _href(path: str) -> str:
    """A link to the file at `path` in the batch folder (the page's own folder)."""
    return html.escape(quote(path))


def _number(value) -> str:
    return "" if value is None else f"{float(value):.6g}"
