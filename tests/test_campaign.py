"""The training campaign: detached runs that save, stop on SIGTERM, resume from the repository's
resume point on a new machine, and report one line each."""

import json
import os
import re
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from PIL import Image

from m3d.formats.checkpoint import checkpoint_to_bytes, read_checkpoint_file
from m3d.priors.builtin.model import BuiltinConfig, BuiltinPixelPrior
from training.campaign import load_plan
from training.curves import history
from training.recipes import PixelRecipe, TrainConfig
from training.resume_point import compact, expand
from training.run import from_checkpoint, named_parameters, start, train

ROOT = Path(__file__).resolve().parents[1]
TINY = BuiltinConfig(image_size=16, widths=(16, 32, 64), text_width=32, text_layers=1, heads=2)


def _campaign(plan: Path, state: Path, *args: str) -> subprocess.CompletedProcess:
    env = os.environ | {"M3D_CAMPAIGN": str(state), "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "-m", "training.campaign", "--plan", str(plan), *args]
    return subprocess.run(command, capture_output=True, env=env, cwd=ROOT, timeout=120)


def _tiny_init(path: Path) -> None:
    torch.manual_seed(0)
    run = start(PixelRecipe(BuiltinPixelPrior(TINY), TrainConfig(steps=1, scenes=1, views=1)))
    path.write_bytes(checkpoint_to_bytes(run.checkpoint()))


def _plan(path: Path, init: Path, steps: int) -> None:
    path.write_text(
        f'[tiny]\nkind = "pixel"\ninit = "{init}"\ncamera = true\nsteps = {steps}\n'
        "save_minutes = 10\naccept_every = 0\n"
    )


def _wait_stopped(plan, state, name="tiny", seconds=90) -> str:
    for _ in range(seconds * 4):
        line = _campaign(plan, state, "status", name).stdout.decode()
        if "stopped" in line:
            return line
        time.sleep(0.25)
    raise AssertionError(f"still running: {line}")


def test_a_run_finishes_in_the_background_and_resumes_from_its_resume_point(tmp_path):
    init, plan, state = tmp_path / "init.prior", tmp_path / "plan" / "campaign.toml", tmp_path / "s"
    plan.parent.mkdir()
    _tiny_init(init)
    _plan(plan, init, steps=3)
    started = _campaign(plan, state, "start", "tiny")
    assert started.returncode == 0, started.stderr.decode()
    line = _wait_stopped(plan, state)
    assert line.startswith("tiny: stopped, step 3/3, loss ") and " it/s" in line
    log = [json.loads(x) for x in (state / "tiny" / "log.jsonl").read_text().splitlines()]
    assert log[0]["event"] == "began" and log[0]["origin"] == "new"
    assert log[-1]["event"] == "finished" and log[-1]["step"] == 3

    snap = _campaign(plan, state, "snapshot", "tiny")
    assert snap.returncode == 0, snap.stderr.decode()
    point = read_checkpoint_file(plan.parent / "resume" / "tiny.prior")
    dtypes = {name.split(".")[0]: value.dtype for name, value in point.tensors.items()}
    assert dtypes["denoiser"] == torch.float16 and dtypes["ema"] == torch.float16
    assert {v.dtype for k, v in point.tensors.items() if k.endswith("exp_avg_sq")} == {
        torch.bfloat16
    }
    history = [json.loads(x) for x in (plan.parent / "resume" / "tiny.log.jsonl").open()]
    assert history == [e for e in log if e.get("event") != "saved"]  # 3 steps: nothing thinned
    # A new machine: no state, the plan asks for more steps, the resume point is in the clone.
    (state / "tiny" / "run.prior").unlink()
    (state / "tiny" / "log.jsonl").unlink()
    drawn = _campaign(plan, state, "curves", "-o", str(tmp_path / "c.png"))  # from the history
    assert drawn.returncode == 0, drawn.stderr.decode()
    assert Image.open(tmp_path / "c.png").size[0] > 300
    _plan(plan, init, steps=5)
    assert _campaign(plan, state, "start", "tiny").returncode == 0
    assert _wait_stopped(plan, state).startswith("tiny: stopped, step 5/5")
    log = [json.loads(x) for x in (state / "tiny" / "log.jsonl").read_text().splitlines()]
    assert log[: len(history)] == history  # the new machine's log goes on from the history
    began = [e for e in log if e.get("event") == "began"][-1]
    assert began["origin"].endswith("tiny.prior") and began["step"] == 3


def test_a_history_keeps_the_checks_and_events_and_thins_the_progress():
    entries = [{"event": "began", "step": 0}]
    for step in range(0, 1001, 50):
        entries.append({"step": step, "total": 1000, "loss": 1.0 / (step + 1), "rate": 1.0})
        if step % 200 == 0:
            entries.append({"event": "saved", "step": step})
        if step == 500:
            entries += [{"step": 500, "checks": {"loss": 0.5}}, {"event": "grown", "step": 500}]
    kept = history(entries, every=250)
    assert [e["step"] for e in kept if "loss" in e and "event" not in e] == [0, 250, 500, 750, 1000]
    assert {"step": 500, "checks": {"loss": 0.5}} in kept and {
        "event": "grown",
        "step": 500,
    } in kept
    assert not [e for e in kept if e.get("event") == "saved"] and kept[0]["event"] == "began"
    assert history(entries, every=1) == [e for e in entries if e.get("event") != "saved"]


def test_curves_of_a_run_with_no_log_or_history_is_one_line_and_exit_2(tmp_path):
    plan, init = tmp_path / "campaign.toml", tmp_path / "init.prior"
    _plan(plan, init, steps=3)
    drawn = _campaign(plan, tmp_path / "s", "curves", "tiny", "-o", str(tmp_path / "c.png"))
    assert drawn.returncode == 2 and "tiny: no log in" in drawn.stderr.decode()
    assert not (tmp_path / "c.png").exists()


def test_stop_saves_the_step_a_running_run_reached(tmp_path):
    init, plan, state = tmp_path / "init.prior", tmp_path / "campaign.toml", tmp_path / "s"
    _tiny_init(init)
    _plan(plan, init, steps=100_000)
    assert _campaign(plan, state, "start", "tiny").returncode == 0
    again = _campaign(plan, state, "start", "tiny")
    assert again.returncode == 2 and "already running" in again.stderr.decode()
    pid = int((state / "tiny" / "pid").read_text())
    assert os.getpriority(os.PRIO_PROCESS, pid) == 19
    group = Path(f"/proc/{pid}/autogroup")
    if Path("/proc/self/autogroup").is_file():  # a session of its own yields as a whole
        assert group.read_text().split()[-1] == "19"
    log = state / "tiny" / "log.jsonl"
    for _ in range(240):  # the first steps
        if log.is_file() and '"began"' in log.read_text():
            break
        time.sleep(0.25)
    time.sleep(2)
    stopped = _campaign(plan, state, "stop", "tiny")
    assert stopped.returncode == 0, stopped.stderr.decode()
    entries = [json.loads(x) for x in log.read_text().splitlines()]
    last = entries[-1]
    assert last["event"] == "stopped" and last["saved"] == last["step"] > 0
    saved = read_checkpoint_file(state / "tiny" / "run.prior")
    assert saved.manifest.lineage[-1].iterations == last["step"]


def test_a_resume_point_resumes_close_to_the_run_it_rounds():
    torch.manual_seed(0)
    cfg = TrainConfig(steps=4, scenes=1, views=2, lr=1e-3)
    run = train(start(PixelRecipe(BuiltinPixelPrior(TINY), cfg)), stop=2)
    point = expand(compact(run.checkpoint()))
    resumed = from_checkpoint(point, "point")
    for (name, p), q in zip(
        named_parameters(run.recipe).items(), named_parameters(resumed.recipe).values(), strict=True
    ):
        assert (p - q).abs().max() <= 1e-3 * max(1.0, p.abs().max().item()), name
    state = run.optimizer.state_dict()["state"]
    again = resumed.optimizer.state_dict()["state"]
    for key in state:  # bfloat16 keeps squared gradients that float16 would flush to zero
        exact, rounded = state[key]["exp_avg_sq"], again[key]["exp_avg_sq"]
        assert torch.allclose(rounded, exact, rtol=1e-2, atol=0), key
        assert bool((rounded[exact > 0] > 0).all()), key
    train(resumed)
    assert resumed.iteration == 4


@pytest.mark.parametrize(
    "text, message",
    [
        ('[a]\nkind = "pixel"\n', "needs kind (pixel, vae, latent) and steps"),
        ('[a]\nkind = "pixel"\nsteps = 3\nsped = 2\n', "unknown key 'sped'"),
        ("[a\n", "not a readable campaign file"),
        ('[a]\nkind = "pixel"\nsteps = 3\ntrain = 2\n', "train is a table of recipe settings"),
    ],
)
def test_a_campaign_file_it_cannot_run_is_refused_naming_what(tmp_path, text, message):
    from m3d.errors import InputError

    plan = tmp_path / "campaign.toml"
    plan.write_text(text)
    with pytest.raises(InputError, match=re.escape(message)):
        load_plan(plan)


def test_a_plan_retunes_a_run_it_resumes_to_the_settings_it_names_and_only_those():
    from m3d.errors import InputError
    from training.worker import retuned

    torch.manual_seed(0)
    cfg = TrainConfig(steps=2, scenes=1, views=1, shape_only=0.0)
    run = start(PixelRecipe(BuiltinPixelPrior(replace(TINY, reference=True)), cfg))
    assert retuned(run, {"shape_only": 0.5, "reference_drop": 0.25})
    assert (run.recipe.cfg.shape_only, run.recipe.cfg.reference_drop) == (0.5, 0.25)
    assert not retuned(run, {"shape_only": 0.5})  # what it trains on already
    train(run)
    record = run.checkpoint().manifest.lineage[-1].config["train"]
    assert (record["shape_only"], record["reference_drop"]) == (0.5, 0.25)
    with pytest.raises(InputError, match="train.lr: not a setting a run can change as it goes"):
        retuned(run, {"lr": 1.0})


def test_the_project_campaign_file_names_runs_that_begin():
    plans = load_plan()
    assert plans, "the campaign has runs"
    for name, plan in plans.items():
        assert plan.init is None or (ROOT / plan.init).is_file(), name


@pytest.mark.slow
def test_the_quick_checks_score_a_prior_and_read_its_camera_only_where_it_has_one():
    import math

    from m3d.priors.builtin.model import with_branches
    from training.checks import quick_checks

    torch.manual_seed(0)
    plain = BuiltinPixelPrior(TINY)
    scores = quick_checks(plain, captions=2)
    assert set(scores) == {"loss", "prompt_use", "view_use", "color_right"}
    assert all(math.isfinite(v) for v in scores.values()) and 0 <= scores["color_right"] <= 1
    aware = quick_checks(with_branches(plain, camera=True), captions=2)
    assert aware["camera_use"] == 0.0, "a branch at zero reads no camera yet"
    assert aware["loss"] == pytest.approx(scores["loss"], rel=1e-5)


def test_a_check_that_falls_from_what_was_read_raises_an_alarm_that_status_shows(tmp_path):
    from training.campaign import RunFiles, status_line
    from training.checks import alarms

    earlier = [{"reference_use": 0.01}, {"reference_use": 0.079, "prompt_use": 0.3}]
    assert alarms(earlier, {"reference_use": 0.026, "prompt_use": 0.29}) == []
    assert alarms(earlier, {"reference_use": 0.0, "prompt_use": 0.29}) == [
        "reference_use fell from 0.079 to 0"
    ]
    assert alarms([{"reference_use": 0.015}], {"reference_use": 0.0}) == []  # never read
    assert alarms([], {"reference_use": 0.0}) == []
    files = RunFiles("tiny", tmp_path / "tiny", tmp_path / "resume")
    files.folder.mkdir()
    files.record(step=2000, total=4000, loss=0.1, rate=1.0)
    files.record(step=2000, checks={"reference_use": 0.0})
    files.record(event="alarm", step=2000, alarm="reference_use fell from 0.079 to 0")
    assert status_line(files).endswith("; ALARM: reference_use fell from 0.079 to 0")
    files.record(step=4000, checks={"reference_use": 0.05})
    assert "ALARM" not in status_line(files)  # the alarm was about an earlier check
