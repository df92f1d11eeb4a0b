"""The progress reporter: periodic log lines off a terminal, a tqdm bar on one."""

import io

from m3d.stages.progress import ProgressEvent, ProgressReporter


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_log_lines_at_start_every_interval_and_at_the_end():
    stream, clock = io.StringIO(), FakeClock()
    reporter = ProgressReporter("coarse", stream=stream, interval=10.0, clock=clock)
    for step in range(1, 101):
        clock.now += 0.5  # 2 it/s
        reporter(ProgressEvent(step=step, total=100, metrics={"loss": 1.0 / step}))
    lines = stream.getvalue().splitlines()
    assert [int(line.split()[2].split("/")[0]) for line in lines] == [1, 21, 41, 61, 81, 100]
    assert lines[1] == "coarse: iteration 21/100 (21%), loss 0.04762, 2.00 it/s, ETA 0:00:40"
    assert lines[-1].startswith("coarse: iteration 100/100 (100%), loss 0.01,") and lines[
        -1
    ].endswith("ETA 0:00:00")


def test_first_line_has_no_rate_yet_and_metrics_are_shown():
    stream, clock = io.StringIO(), FakeClock()
    reporter = ProgressReporter("refine", stream=stream, clock=clock)
    reporter(ProgressEvent(step=1, total=10, metrics={"normal": 0.25}))
    assert stream.getvalue() == "refine: iteration 1/10 (10%), normal 0.25\n"


def test_rate_counts_only_this_run_when_resumed():
    stream, clock = io.StringIO(), FakeClock()
    reporter = ProgressReporter("coarse", stream=stream, interval=0.0, clock=clock)
    for step in (501, 502, 503):
        clock.now += 0.25
        reporter(ProgressEvent(step=step, total=1000, metrics={"loss": 0.5}))
    assert stream.getvalue().splitlines()[-1].endswith("loss 0.5, 4.00 it/s, ETA 0:02:04")


def test_terminal_gets_a_bar_with_rate_eta_and_loss():
    stream = Terminal()
    with ProgressReporter("coarse", stream=stream) as reporter:
        for step in range(1, 51):
            reporter(ProgressEvent(step=step, total=50, metrics={"loss": 0.125}))
    text = stream.getvalue()
    assert (
        "coarse" in text
        and "50/50" in text
        and "loss=0.125" in text
        and "it/s" in text
        and "\r" in text
    )


def test_disabled_reporter_is_silent():
    stream = Terminal()
    with ProgressReporter("coarse", stream=stream, enabled=False) as reporter:
        reporter(ProgressEvent(step=1, total=2, metrics={"loss": 1.0}))
    assert stream.getvalue() == ""


def test_command_progress_follows_quiet(capsys):
    import click
    import pytest

    from m3d.cli.common import run, verbosity_options
    from m3d.cli.progress import command_progress

    @click.command()
    @verbosity_options
    def work() -> None:
        with command_progress("work") as report:
            for step in (1, 2):
                report(ProgressEvent(step=step, total=2, metrics={"loss": 0.5}))

    for args, expect_lines in [([], 2), (["-q"], 0)]:
        with pytest.raises(SystemExit):
            run(work, args)
        lines = capsys.readouterr().err.splitlines()
        assert len(lines) == expect_lines
        assert all(line.startswith("work: iteration") for line in lines)
