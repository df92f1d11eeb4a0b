"""The paper preset on the code paths of real models, checked on the CPU before any GPU runs it:
`m3d coarse` and `m3d refine` with `--preset paper` for two iterations each, at the paper's
resolutions (64² views for coarse, 512² for refine, a 128-cell DMTet grid), on a random Stable
Diffusion pipeline of the paper's sizes (512² images, VAE downsampling 8 times to 4 x 64 x 64
latents) built here. Each stage runs as its own process, whose peak memory is measured.

Batches: the paper's 32 does not fit this machine's CPU memory beside other work, so each stage
runs the largest batch that keeps its peak near 5 GiB (a fifth of the 24 GiB here). Coarse: 1
view. Each is 64² rays x 1024 samples (4.2 million before empty-space skipping, all of them at
the start) through the 16-level hash grid and both MLPs: about 3.2 GiB a view beside 1.6 GiB
for the field, its Adam state and the pipeline, so 2 views peak at 8 GiB and 32 would need
about 100 GiB. Refine: 16 views; about 2.9 GiB for the 128-cell grid (2.1 million vertices)
and its surface, and 0.12 GiB per 512² view through the rasterizer and the VAE encoder, so 32
would peak near 7 GiB. docs/performance.md records the peaks.
"""

import json
import os
import subprocess

import pytest
from builders import paper_sized_stable_diffusion
from helpers import M3D

from m3d.formats.checkpoint import read_checkpoint_file

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]  # minutes of CPU work per stage

COARSE_BATCH, REFINE_BATCH = 1, 16
PEAK_GIB = 6.5  # what a stage may take here: its measured peak, with room to spare


def measured(args: list[str], env: dict) -> tuple[int, str, float]:
    """Run `args` to completion: its exit code, stderr and peak resident memory (GiB)."""
    process = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        stderr = process.stderr.read().decode()
        _, status, usage = os.wait4(process.pid, 0)
    except BaseException:  # the test timed out or was interrupted: leave no stage running
        process.kill()
        process.wait()
        raise
    finally:
        process.stderr.close()
    process.returncode = os.waitstatus_to_exitcode(status)
    return process.returncode, stderr, usage.ru_maxrss / 2**20  # kilobytes on Linux


def test_coarse_and_refine_run_the_paper_preset_on_a_stable_diffusion_pipeline(tmp_path):
    folder = paper_sized_stable_diffusion(tmp_path / "sd")
    env = {**os.environ, "M3D_CACHE": str(tmp_path / "cache"), "HF_HUB_OFFLINE": "1"}
    paper = ["--preset", "paper", "--prior", f"diffusers:{folder}", "--iters", "2"]
    peaks = {}

    field = tmp_path / "cube.field.m3d"
    args = ["coarse", "a red cube", *paper, "--batch", str(COARSE_BATCH), "--restarts", "0"]
    code, stderr, peaks["coarse"] = measured([M3D, *args, "-o", str(field)], env)
    assert code == 0, stderr
    checkpoint = read_checkpoint_file(field, ("field",))
    (record,) = checkpoint.manifest.lineage
    config = record.config
    assert (record.stage, record.iterations) == ("coarse", 2)
    assert (config["resolution"], config["batch"], config["samples_per_ray"]) == (64, 1, 1024)
    assert checkpoint.manifest.prior.id == f"diffusers:{folder}"
    assert checkpoint.manifest.prior.sha256  # the pipeline's identity is recorded
    assert tuple(checkpoint.tensors["geometry.encoding"].shape) == (16 * 2**19, 4)
    assert tuple(checkpoint.tensors["occupancy.density"].shape) == (256, 256, 256)

    mesh = tmp_path / "cube.mesh.m3d"
    args = ["refine", str(field), *paper, "--batch", str(REFINE_BATCH)]
    code, stderr, peaks["refine"] = measured([M3D, *args, "-o", str(mesh)], env)
    assert code == 0, stderr
    checkpoint = read_checkpoint_file(mesh, ("dmtet",))
    stages = [(r.stage, r.iterations) for r in checkpoint.manifest.lineage]
    assert stages == [("coarse", 2), ("extract", 0), ("refine", 2)]
    extract, refine = (r.config for r in checkpoint.manifest.lineage[1:])
    assert extract["grid"] == 128 and (refine["resolution"], refine["batch"]) == (512, 16)
    assert tuple(checkpoint.tensors["sdf"].shape) == (129**3,)

    print(json.dumps({"peak_gib": {k: round(v, 2) for k, v in peaks.items()}}))
    assert all(peak < PEAK_GIB for peak in peaks.values()), peaks
