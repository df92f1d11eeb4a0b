"""A field that collapses is a failure where it happens: coarse and edit end with one line and
write nothing, unless asked to keep it; later stages refuse a field kept collapsed; a batch
records the job as failed with the stage's message."""

import json
from dataclasses import replace

import pytest
from builders import (
    loaded,
    small_coarse_config,
    sphere_field_checkpoint,
    tiny_latent_prior,
    tiny_pixel_prior,
)
from test_coarse import tiny_prior_file  # noqa: F401 (fixture)

from m3d.batch.jobs import read_jobs
from m3d.batch.pipeline import run_job
from m3d.errors import CollapsedError, InputError
from m3d.formats.checkpoint import Checkpoint, checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.manifest import StageRecord
from m3d.stages import coarse, collapse, edit, export, extract, refine
from m3d.stages.config import PRESETS, ExportConfig, ExtractConfig
from m3d.stages.request import Given
from m3d.stages.runner import Saving

CFG = small_coarse_config()
NEVER_HEALTHY = {"collapse_volume": (1e5, 1e6)}  # every field has "emptied"


def _coarse(cfg, prior=None, seed=0, saving=None):
    prior = loaded(prior or tiny_pixel_prior())
    return coarse.run(
        coarse.resolve(Given("a red cube", seed=seed, config=cfg, prior=prior)), saving=saving
    )


@pytest.fixture(scope="module")
def kept():
    """A field kept though it ended collapsed (no restarts)."""
    cfg = replace(CFG, **NEVER_HEALTHY, restarts=0, keep_collapsed=True)
    return _coarse(cfg)


def test_a_field_that_still_collapses_after_its_restarts_fails_at_that_check():
    cfg = replace(CFG, **NEVER_HEALTHY, restarts=1)
    saves = []
    with pytest.raises(CollapsedError) as failure:
        _coarse(cfg, saving=Saving(saves.append, 1))
    message = str(failure.value)
    assert message.startswith("the field emptied (occupied volume ")
    assert (
        "below 100000) at iteration 1 after 1 restart; try another --seed or more --restarts"
        in message
    )
    assert "\n" not in message
    # the attempt that failed stopped at its first check: iteration 1 of 4
    assert max(c.manifest.lineage[-1].iterations for c in saves) == 1


def test_a_field_kept_collapsed_runs_to_the_end_and_says_so_in_its_lineage(kept):
    lineage = kept.manifest.lineage
    assert [r.stage for r in lineage] == ["coarse", collapse.RECORD]
    assert lineage[0].iterations == CFG.iters and lineage[0].config["keep_collapsed"] is True
    verdict = lineage[1].config
    assert verdict["stage"] == "coarse" and verdict["collapse"] == "emptied"
    assert verdict["volume"] == pytest.approx(collapse.occupied_volume(_geometry(kept), CFG))
    again = checkpoint_from_bytes(checkpoint_to_bytes(kept), "x.m3d")  # the format takes it
    assert again.manifest.lineage[1] == lineage[1]


def _geometry(checkpoint):
    from m3d.stages.surfaces import field_modules

    return field_modules(checkpoint, "x.m3d")[1]


def test_a_healthy_field_is_checked_at_its_end_too():
    healthy = _coarse(replace(CFG, restarts=0))
    assert [r.stage for r in healthy.manifest.lineage] == ["coarse"]
    late = replace(CFG, collapse_checks=(0.0, 0.0), **NEVER_HEALTHY, restarts=0)
    with pytest.raises(CollapsedError, match=r"at iteration 4;"):
        _coarse(late)  # the only check left is the end's


def test_every_later_stage_refuses_a_field_kept_collapsed(kept, tmp_path):
    with pytest.raises(InputError, match="its field collapsed in coarse .emptied. and was kept"):
        extract.run(kept, ExtractConfig(grid=8, threshold="auto"), source="x.m3d")
    with pytest.raises(InputError, match="export refuses it: make the field again"):
        export.run(kept, ExportConfig(), target=str(tmp_path / "x.glb"), source="x.m3d")
    latent = loaded(tiny_latent_prior())
    for stage, given in [
        (refine, Given(input=kept, prior=latent)),
        (edit, Given("a blue cube", input=kept, prior=latent)),
        (coarse, Given(resume=kept, prior=loaded(tiny_pixel_prior()))),
    ]:
        with pytest.raises(InputError, match="collapsed in coarse"):
            stage.resolve(given)


def test_the_command_exits_1_with_one_line_and_leaves_nothing(
    m3d,
    tmp_path,
    tiny_prior_file,  # noqa: F811 (the fixture)
):
    cfg = replace(CFG, **NEVER_HEALTHY, restarts=0, iters=6)
    run = coarse.start_run("a red cube", cfg, seed=0, prior_ref=None)
    started = tmp_path / "run.m3d"
    started.write_bytes(checkpoint_to_bytes(run.checkpoint(with_optimizer=True)))
    out = tmp_path / "out.m3d"
    args = ("--resume", str(started), "--prior", tiny_prior_file, "-o", str(out))
    result = m3d("coarse", *args, "--save-every", "1", "-q")
    stderr = result.stderr.decode()
    assert result.returncode == 1, stderr
    assert (
        stderr.startswith("m3d coarse: error: the field emptied") and len(stderr.splitlines()) == 1
    )
    assert "--keep-collapsed writes it anyway" in stderr
    assert not out.exists(), "its saves are gone too"


def test_the_command_refuses_a_kept_field_in_one_line(m3d, kept, tmp_path):
    path = tmp_path / "kept.m3d"
    path.write_bytes(checkpoint_to_bytes(kept))
    for command in (["refine"], ["extract"], ["edit", "--prompt", "a blue cube"]):
        result = m3d(*command, str(path), "-o", str(tmp_path / "x.m3d"))
        stderr = result.stderr.decode()
        assert result.returncode == 2 and len(stderr.splitlines()) == 1, stderr
        assert "collapsed in coarse (emptied) and was kept with --keep-collapsed" in stderr
    result = m3d("export", str(path), "-o", str(tmp_path / "x.glb"))
    assert result.returncode == 2 and "collapsed in coarse" in result.stderr.decode()
    assert m3d("info", str(path)).returncode == 0  # still readable


def _never_healthy_field() -> Checkpoint:
    """The test sphere, whose coarse record says that every volume is a collapse."""
    field = sphere_field_checkpoint()
    first = field.manifest.lineage[0]
    config = first.config | {"collapse_volume": list(NEVER_HEALTHY["collapse_volume"])}
    lineage = (StageRecord(first.stage, config, first.iterations, first.seconds),)
    return Checkpoint(replace(field.manifest, lineage=lineage), field.tensors)


def test_an_edit_that_collapses_fails_and_one_kept_is_recorded():
    cfg = replace(PRESETS["cpu"].edit, iters=4, batch=1, resolution=16, pixel_weight=0.0)
    given = Given("a blue sphere", config=cfg, prior=loaded(tiny_latent_prior()))
    given = replace(given, input=_never_healthy_field())
    with pytest.raises(CollapsedError, match="^the field emptied .* at iteration 1; try another"):
        edit.run(edit.resolve(given))
    kept = edit.run(edit.resolve(replace(given, config=replace(cfg, keep_collapsed=True))))
    assert [r.stage for r in kept.manifest.lineage] == ["coarse", "edit", collapse.RECORD]
    assert kept.manifest.lineage[-1].config["stage"] == "edit"
    appearance = replace(given, config=replace(cfg, keep_geometry=True))
    assert edit.run(edit.resolve(appearance)).manifest.lineage[-1].stage == "edit"


def test_a_batch_records_a_collapsed_job_as_failed_with_the_stage_message(
    tmp_path,
    tiny_prior_file,  # noqa: F811 (the fixture)
):
    settings = {"iters": 4, "batch": 1, "resolution": 16, "restarts": 0}
    settings |= {"samples_per_ray": 64, "occupancy_resolution": 16}
    job = {"prompt": "a red cube", "coarse": settings, "refine": False, "prior": tiny_prior_file}
    path = tmp_path / "jobs.jsonl"
    path.write_text(json.dumps(job))
    (job,) = read_jobs(path)  # a job file cannot give a range: the job is changed here
    job = replace(job, coarse=job.coarse | NEVER_HEALTHY)
    # the save of an interrupted try, which the batch resumes
    cfg = replace(PRESETS["cpu"].coarse, **settings, **NEVER_HEALTHY)
    saved = coarse.start_run("a red cube", cfg, seed=0, prior_ref=None)
    (tmp_path / "job").mkdir()
    (tmp_path / "job" / "field.m3d").write_bytes(checkpoint_to_bytes(saved.checkpoint()))
    record = run_job(job, tmp_path / "job", None, "cpu")
    assert record["status"] == "failed"
    assert record["error"].startswith("coarse: the field emptied (occupied volume ")
    assert "at iteration 1; try another --seed" in record["error"]
    assert json.loads((tmp_path / "job" / "job.json").read_text())["error"] == record["error"]
    assert "resumed from" in (tmp_path / "job" / "log.txt").read_text()
    assert not (tmp_path / "job" / "field.m3d").exists(), "its save is gone: a retry starts afresh"
