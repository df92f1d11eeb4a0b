"""A campaign run's history: its log thinned for the repository, and its curves as one figure.

A run's log (STATE/NAME/log.jsonl, training.campaign) holds a progress line every few dozen
steps, a line for each save, and the quick checks every `accept_every` steps. Its `history` is
what a fresh clone needs to draw the curves again: the checks and the events that changed the
run (began, grown, retuned, stopped, finished) kept whole, progress one line per `every` steps,
saves and pool renders dropped. `snapshot` writes it beside the resume point.
"""

import json
from pathlib import Path

EVERY = 250
"""Steps between the progress lines a history keeps."""
MARKED = ("grown", "retuned")
"""Events drawn on the curves: where the run's recipe or branches changed."""
DROPPED = ("saved", "pool")
USES = ("prompt_use", "view_use", "camera_use", "reference_use")
RIGHT = ("color_right", "pattern_shown")


def history(entries: list[dict], every: int = EVERY) -> list[dict]:
    """The log entries worth keeping: every event but saves, checks, and progress thinned to
    the first line at or after each multiple of `every` steps (and the last line)."""
    kept, next_step = [], 0
    progress = [i for i, e in enumerate(entries) if _progress(e)]
    last = progress[-1] if progress else None
    for index, entry in enumerate(entries):
        if entry.get("event") in DROPPED:
            continue
        if _progress(entry):
            if entry["step"] < next_step and index != last:
                continue
            next_step = (entry["step"] // every + 1) * every
        kept.append(entry)
    return kept


def write_history(entries: list[dict], path: Path) -> None:
    from m3d.formats.atomic import atomic_write

    lines = "".join(json.dumps(e, sort_keys=True) + "\n" for e in history(entries))
    atomic_write(path, lines.encode(), overwrite=True)


def read_entries(path: Path) -> list[dict]:
    lines = path.read_text().splitlines()
    return [json.loads(line) for line in lines if line.strip()]


def _progress(entry: dict) -> bool:
    return "loss" in entry and "step" in entry and "event" not in entry


def plot(runs: dict[str, list[dict]], path: Path) -> None:
    """One column per run: the training loss's denoising part and an image-conditioned run's
    encoder `fit` (the rest of it), the checks' held-out loss, their uses and their share of
    samples right; a dotted line where the run grew a branch or was retuned."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(4, len(runs), figsize=(5.2 * len(runs), 10), squeeze=False)
    for column, (name, entries) in enumerate(runs.items()):
        progress = [e for e in entries if _progress(e)]
        checks = [e for e in entries if "checks" in e]
        top, loss, uses, right = axes[:, column]
        top.set_title(name)
        steps = [e["step"] for e in progress]
        top.plot(steps, [e["loss"] - e.get("fit", 0.0) for e in progress], label="denoising")
        fitted = [e for e in progress if "fit" in e]
        if fitted:
            top.plot([e["step"] for e in fitted], [e["fit"] for e in fitted], label="fit")
        top.set_yscale("log")
        top.set_ylabel("training (moving mean)")
        _series(loss, checks, ("loss",), "held-out loss")
        _series(uses, checks, USES, "gain from the condition")
        uses.axhline(0.0, color="grey", linewidth=0.5)
        _series(right, checks, RIGHT, "share right")
        right.set_xlabel("step")
        for axis in axes[:, column]:
            for event in (e for e in entries if e.get("event") in MARKED):
                axis.axvline(event["step"], color="grey", linestyle=":", linewidth=0.8)
            if axis.get_legend_handles_labels()[0]:
                axis.legend(fontsize=7, loc="best")
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)


def _series(axis, checks: list[dict], keys, label: str) -> None:
    for key in keys:
        points = [(e["step"], e["checks"][key]) for e in checks if key in e["checks"]]
        if points:
            axis.plot(*zip(*points, strict=True), marker=".", label=key)
    axis.set_ylabel(label)
