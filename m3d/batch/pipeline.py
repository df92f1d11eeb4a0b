"""One job of a batch, stage by stage, in a folder of its own: the stages' own functions, called
in the worker that runs the job (a process of `m3d batch`, or a Ray task).

    field.m3d      coarse of PROMPT (or an edit of BASE/field.m3d towards PROMPT)
    mesh.m3d       refine of field.m3d (unless the job skips refine)
    NAME.FORMAT    export, for each format, with the files beside it that its format names
                   after itself (NAME.mtl and NAME_obj_albedo.png, NAME.bin, ...)
    NAME.turntable.png  a turntable of the job's viewed file: the first exported file that
                   m3d render and m3d eval read (.glb, .gltf, .obj, .ply; not USD), else the
                   checkpoint the files were exported from
    scores.json    m3d eval's scores of the viewed file, when the prompt is a builtin-world
                   caption (and, for an edit, the voxel IoU with its base's viewed file:
                   `iou_against`)
    log.txt        a line per stage, its progress and its warnings
    job.json       the record: status (done or failed), the failing stage's own one-line error,
                   seconds by stage, scores, files and where it ran (`ran_on`); written last
                   and atomically, so a job is finished only when job.json says done

A record names files by their path in the batch folder (m3d.batch.records: `JOB-ID/NAME.glb`),
its files (side files included), turntable, viewed file and the scores' `input` and `against`
alike, wherever the job ran (a Ray worker's temporary folder included).

Each stage takes the job's settings as its command would (m3d.stages.request.Given: the same
resolution, defaults and checks). Optimizing stages save every `SAVE_EVERY` iterations and on
Ctrl-C or SIGTERM; `stages.json` lists the stages that finished. A job run again skips those
stages and resumes an unfinished one from its last save (with the settings it recorded).
"""

import json
import logging
import socket
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from m3d.batch.jobs import Job, stage_options
from m3d.batch.records import BadRecord, in_batch, job_file, read_record
from m3d.errors import CollapsedError, InputError, M3dError
from m3d.formats.atomic import atomic_write, atomic_write_set
from m3d.formats.checkpoint import checkpoint_to_bytes
from m3d.formats.mesh_export import slug
from m3d.stages import coarse, edit, export, refine, scores, views
from m3d.stages.config import BATCH_EVAL, BATCH_TURNTABLE
from m3d.stages.progress import ProgressReporter
from m3d.stages.request import Given, new_config, read_path
from m3d.stages.runner import Saving
from m3d.world.captions import parse

SAVE_EVERY = 50


def run_job(job: Job, folder: Path, base: Path | None, device: str, ran_on: dict | None = None):
    """Make the job's files in `folder` (`base`: the folder of the job it edits) on `device` and
    return its record, also written as folder/job.json; a failure is recorded too, an
    interruption not (it is raised). The record's `ran_on` says where the job ran: this
    machine's host name, and whatever `ran_on` adds (a Ray worker's node id)."""
    folder.mkdir(parents=True, exist_ok=True)
    began = time.monotonic()
    stages_file = folder / "stages.json"
    finished = json.loads(stages_file.read_text()) if stages_file.is_file() else {}
    where = {"host": socket.gethostname(), **(ran_on or {})}
    record = {**job.record(), "status": "running", "error": None, "files": [], "ran_on": where}
    with JobLog(folder / "log.txt") as log:

        def stage(name: str, work: Callable[[], None], what: str) -> None:
            """Run a stage unless it finished before; its failure names it."""
            if name in finished:
                return
            log.line(f"$ {name}: {what}")
            start = time.monotonic()
            try:
                work()
            except M3dError as error:
                raise JobFailed(f"{name}: {error}") from None
            finished[name] = round(time.monotonic() - start, 1)
            atomic_write(stages_file, json.dumps(finished).encode(), overwrite=True)

        try:
            files, viewed = _make(job, folder, base, device, stage, log)
            record["scores"] = _scores(job, viewed, base, stage, folder)
            record.update(
                status="done",
                files=[in_batch(job.id, name) for name in files],
                turntable=in_batch(job.id, _turntable_name(job)),
                viewed=in_batch(job.id, viewed.name),
            )
        except JobFailed as error:
            record.update(status="failed", error=str(error))
    record["seconds"] = dict(finished)
    record["total_s"] = round(sum(v for v in finished.values()), 1)
    record["wall_s"] = round(time.monotonic() - began, 1)
    atomic_write(folder / "job.json", json.dumps(record, indent=1).encode(), overwrite=True)
    return record


class JobFailed(Exception):
    """A stage of the job failed; the message is its one-line error, named by the stage."""


def _make(job: Job, folder: Path, base: Path | None, device: str, stage, log):
    """The job's checkpoints, exported files and turntable; the names of the exported files
    (each format's main file, then the files beside it) and the viewed file."""
    field, mesh = folder / "field.m3d", folder / "mesh.m3d"
    targets = [folder / f"{slug(job.name)}.{fmt}" for fmt in job.formats]
    files = [name for target in targets for name in _export_names(job, target, device)]
    if len(set(files)) < len(files):  # the formats name their side files apart
        raise JobFailed(f"export: two formats would write one file: {sorted(files)}")
    common = {"negative_prompt": job.negative_prompt or None, "preset": job.preset}
    common |= {"device": device, "style": job.style, "references": job.reference}
    if job.source is not None:
        if base is None or not (base / "field.m3d").is_file():
            raise JobFailed(f"its base job {job.source!r} has no field")
        settings = stage_options("edit", job.edit)
        edited = Given(job.prompt, seed=job.seed, prior=job.prior, options=settings, **common)
        edited = replace(edited, input=str(base / "field.m3d"))
        what = f"{edited.input} towards {job.prompt!r}"
        stage("edit", lambda: _optimize(edit, edited, field, log), what)
    else:
        settings = stage_options("coarse", job.coarse)
        made = Given(job.prompt, seed=job.seed, prior=job.prior, options=settings, **common)
        stage("coarse", lambda: _optimize(coarse, made, field, log), job.prompt)
    source = field
    if job.refine is not None:  # seeded as its input
        source, settings = mesh, stage_options("refine", job.refine)
        refined = Given(prior=job.refine_prior, options=settings, input=str(field), **common)
        stage("refine", lambda: _optimize(refine, refined, mesh, log), str(field))
    for target in targets:
        what = target.name
        stage(f"export.{target.suffix[1:]}", lambda t=target: _export(job, source, t, device), what)
    readable = [target for target in targets if views.is_mesh_file(str(target))]
    viewed = readable[0] if readable else source
    turntable = folder / _turntable_name(job)
    stage("render", lambda: _turntable(viewed, turntable), turntable.name)
    return files, viewed


def _turntable_name(job: Job) -> str:
    return f"{slug(job.name)}.turntable.png"  # beside, not over, any format's files


def _optimize(stage, given: Given, output: Path, log) -> None:
    """A coarse, edit or refine run of `given` that saves as it goes into `output`, resumed
    from its save if there is one (a resumed run keeps the settings it recorded: the same
    options, no preset, seed, negative prompt or input). A run that ends collapsed leaves no
    save."""
    if output.is_file():  # an interrupted run: continue it
        log.line(f"  resumed from {output}")
        resumed = {"prior": given.prior, "options": given.options, "device": given.device}
        resumed |= {"style": given.style, "references": given.references}
        given = Given(resume=str(output), **resumed)
    name = stage.__name__.rsplit(".", 1)[-1]
    saving = Saving(lambda c: _write(output, c), SAVE_EVERY)
    try:
        with log.progress(name) as progress:
            result = stage.run(stage.resolve(given), progress=progress, saving=saving)
    except CollapsedError:  # its saves are not a run to resume: the next try starts afresh
        output.unlink(missing_ok=True)
        raise
    _write(output, result)


def _write(path: Path, checkpoint) -> None:
    atomic_write(path, checkpoint_to_bytes(checkpoint), overwrite=True)


def _export_config(job: Job, device: str):
    given = Given(preset=job.preset, options=stage_options("export", job.export), device=device)
    return new_config("export", given)


def _export_names(job: Job, target: Path, device: str) -> list[str]:
    """The names of the files the export to `target` writes, the main one first."""
    try:
        return export.file_names(_export_config(job, device), str(target))
    except M3dError as error:
        raise JobFailed(f"export.{target.suffix.lstrip('.')}: {error}") from None


def _export(job: Job, source: Path, target: Path, device: str) -> None:
    """The job's export of `source` to `target` (and the files beside it), as m3d export."""
    cfg = _export_config(job, device)
    names = export.file_names(cfg, str(target))
    checkpoint = read_path(str(source), ("field", "dmtet"), "export")
    files, _ = export.run(checkpoint, cfg, target=str(target), source=str(source))
    order = [*names[1:], names[0]]  # the main file last: once it exists, all do
    atomic_write_set({target.with_name(n): files[n] for n in order}, overwrite=True)


def _turntable(viewed: Path, target: Path) -> None:
    """A turntable of the job's viewed file (a mesh file, or a checkpoint)."""
    mesh_file = views.is_mesh_file(str(viewed))
    suffix = views.check_turntable(str(target), BATCH_TURNTABLE, mesh_file, str(viewed))
    checkpoint = None if mesh_file else read_path(str(viewed), ("field", "dmtet"), "render")
    shown = views.viewable(str(viewed), checkpoint, BATCH_TURNTABLE)
    atomic_write(target, views.turntable_bytes(shown, suffix, BATCH_TURNTABLE), overwrite=True)


def _scores(job: Job, viewed: Path, base: Path | None, stage, folder: Path) -> dict | None:
    """m3d eval's scores of the job's viewed file, for a builtin-world caption (and, for an
    edit, the IoU with its base's viewed file), kept in scores.json; the files named by their
    paths in the batch folder."""
    try:
        parse(job.prompt)
    except InputError:
        return None
    against = _base_viewed(base) if job.source is not None else None
    keep = folder / "scores.json"

    def score() -> None:
        surface = scores.file_surface(str(viewed))
        other = None if against is None else str(job_file(base, against))
        report = scores.report(surface, str(viewed), job.prompt, other, BATCH_EVAL)
        report["input"] = in_batch(job.id, viewed.name)
        if against is not None:
            report["against"] = against
        text = json.dumps(report, indent=2, sort_keys=True, allow_nan=False) + "\n"
        atomic_write(keep, text.encode(), overwrite=True)

    stage("eval", score, viewed.name)
    return json.loads(keep.read_text())


def _base_viewed(base: Path | None) -> str | None:
    """The viewed file of the job in `base` (its path in the batch folder), if it has one."""
    if base is None:
        return None
    try:
        viewed = read_record(base / "job.json").get("viewed")
    except (OSError, BadRecord):
        return None
    return viewed if viewed is not None and job_file(base, viewed).is_file() else None


class JobLog:
    """The job's log.txt: a line per stage, the stages' progress lines and m3d's warnings."""

    def __init__(self, path: Path) -> None:
        self.stream = open(path, "a")  # noqa: SIM115 (closed on exit)
        self.handler = logging.StreamHandler(self.stream)
        self.handler.setFormatter(logging.Formatter("m3d: %(message)s"))

    def __enter__(self) -> "JobLog":
        logging.getLogger("m3d").addHandler(self.handler)
        return self

    def __exit__(self, *exc: object) -> None:
        logging.getLogger("m3d").removeHandler(self.handler)
        self.stream.close()

    def line(self, text: str) -> None:
        self.stream.write(text + "\n")
        self.stream.flush()

    def progress(self, label: str) -> ProgressReporter:
        return ProgressReporter(label, stream=self.stream)
