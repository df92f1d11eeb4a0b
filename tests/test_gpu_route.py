"""training/gpu.sh, the campaign's accelerator route, run as its CPU smoke run."""

import json
import os
import subprocess
from pathlib import Path

import pytest
import torch

from m3d.formats.checkpoint import read_checkpoint_file
from m3d.priors.builtin.model import load_builtin_prior

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "training" / "gpu.sh"


def _run(tmp_path, **env) -> subprocess.CompletedProcess:
    import sys

    env = os.environ | {"OUT": str(tmp_path / "out"), "PYTHON": sys.executable} | env
    return subprocess.run([str(SCRIPT)], capture_output=True, env=env, cwd=ROOT, timeout=600)


@pytest.mark.slow  # a minute or more: three processes that import torch, samples to judge
def test_the_smoke_run_continues_both_runs_and_judges_them(tmp_path):
    result = _run(tmp_path, DEVICE="cpu", SMOKE="1")
    assert result.returncode == 0, result.stderr.decode()[-2000:]
    out = tmp_path / "out"
    for name, space in (("pixel", "pixel"), ("latent", "latent")):
        checkpoint = read_checkpoint_file(out / f"{name}.prior")
        prior = load_builtin_prior(checkpoint, name)
        assert prior.space == space and prior.camera_aware and prior.image_conditioned
        assert checkpoint.manifest.lineage[-1].iterations >= 2
        assert any(k.startswith("optim.") for k in checkpoint.tensors), "a run to continue"
    lines = [json.loads(x) for x in (out / "acceptance.jsonl").read_text().splitlines()]
    assert [x["bench"] for x in lines][-1] == "acceptance_summary"
    assert {x["space"] for x in lines if x["bench"] == "acceptance"} == {"pixel", "latent"}


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present")
def test_without_a_device_it_says_so_in_one_line(tmp_path):
    result = _run(tmp_path)
    lines = result.stderr.decode().strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and "no CUDA device" in lines[0]
