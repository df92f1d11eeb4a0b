"""What the fine stage adds on the builtin world, end to end with the shipped priors (slow)."""

import json
import subprocess

import pytest
from helpers import M3D

PROMPT = "a black cylinder with white dots"
# Interval score matching with the texture free to move (docs/performance.md, "Patterns": 0.559
# for this prompt's seed 0); SDS leaves the field's plain texture (0.500 before and after).
REFINE = "--score ism --texture-lr 1e-2 --textureless-prob 0.2"


@pytest.mark.slow
def test_a_patterned_prompts_exported_mesh_shows_more_of_its_pattern_than_its_coarse_field(
    tmp_path,
):
    field, glb = tmp_path / "cube.field.m3d", tmp_path / "cube.glb"
    pipeline = (
        f"'{M3D}' -q coarse '{PROMPT}' --seed 0 | tee '{field}' | '{M3D}' -q refine {REFINE} "
        f"| '{M3D}' -q export -o '{glb}'"
    )
    done = subprocess.run(
        ["bash", "-o", "pipefail", "-c", pipeline], capture_output=True, timeout=1200
    )
    assert done.returncode == 0, done.stderr.decode()

    def scores(path):
        out = subprocess.run(
            [str(M3D), "eval", str(path), "--prompt", PROMPT], capture_output=True, check=True
        )
        return json.loads(out.stdout)

    coarse, exported = scores(field), scores(glb)
    assert coarse["pattern_score"] <= 0.6  # the 32² coarse stage cannot see the pattern
    assert exported["pattern_score"] > coarse["pattern_score"] + 0.02
    assert exported["iou"] >= coarse["iou"] - 0.05
