"""Ctrl-C and SIGTERM stop a run only between iterations, so what it saves resumes exactly."""

import os
import signal

import pytest
import torch
from builders import small_coarse_config, tiny_pixel_prior

from m3d.errors import Terminated
from m3d.formats.checkpoint import checkpoint_from_bytes, checkpoint_to_bytes
from m3d.formats.manifest import PriorRef
from m3d.stages import coarse
from m3d.stages.coarse import optimize, start_run
from m3d.stages.runner import restored

CFG = small_coarse_config(guidance_scale=2.0)


def _signal_inside_step(run, signum: int, at: int, times: int = 1) -> None:
    """Deliver `signum` (`times` times) while the optimizer is halfway through the step of
    iteration `at`: after it has updated its first parameter group, before the second."""
    step = run.optimizer.step

    def slow_step(*args, **kwargs):
        if run.iteration == at:
            first, rest = run.optimizer.param_groups[:1], run.optimizer.param_groups[1:]
            run.optimizer.param_groups = first
            step(*args, **kwargs)
            for _ in range(times):
                os.kill(os.getpid(), signum)
            run.optimizer.param_groups = rest  # the rest of the same step
            step(*args, **kwargs)
            run.optimizer.param_groups = first + rest
            return None
        return step(*args, **kwargs)

    run.optimizer.step = slow_step


@pytest.mark.parametrize(
    ("signum", "raised"), [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Terminated)]
)
def test_a_signal_inside_a_step_saves_that_whole_iteration_and_resumes_exactly(signum, raised):
    prior = tiny_pixel_prior()
    straight = start_run("a red cube", CFG, seed=4, prior_ref=PriorRef("test"))
    optimize(straight, prior)
    run = start_run("a red cube", CFG, seed=4, prior_ref=PriorRef("test"))
    _signal_inside_step(run, signum, at=1)
    saved = []

    def save(r) -> None:
        saved.append(checkpoint_to_bytes(r.checkpoint(with_optimizer=True)))

    with pytest.raises(raised):
        optimize(run, prior, on_save=save, save_every=100)
    assert len(saved) == 1
    checkpoint = checkpoint_from_bytes(saved[0], "x.m3d")
    assert checkpoint.manifest.lineage[-1].iterations == 2  # iteration 1 finished, then stopped
    resumed = restored(coarse.STAGE, None, checkpoint, "x.m3d")
    optimize(resumed, prior)
    for name, value in straight.checkpoint().tensors.items():
        assert torch.equal(value, resumed.checkpoint().tensors[name]), name
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored


def test_a_second_signal_stops_at_once_and_saves_nothing():
    prior = tiny_pixel_prior()
    run = start_run("a red cube", CFG, seed=4, prior_ref=PriorRef("test"))
    _signal_inside_step(run, signal.SIGINT, at=1, times=2)
    saved = []
    with pytest.raises(KeyboardInterrupt):
        optimize(run, prior, on_save=saved.append, save_every=100)
    assert saved == [] and run.iteration == 1
