"""Exported files in real Blender and three.js (headless Chromium): tests/viewers/check.py."""

import subprocess
import sys
from pathlib import Path

import pytest

CHECK = Path(__file__).parent / "viewers" / "check.py"


@pytest.mark.slow
def test_every_format_stands_upright_faces_front_and_shows_its_colour_in_blender_and_threejs():
    sys.path.insert(0, str(CHECK.parent))
    from check import USD_FILES, available, usd_installed

    if not any(available().values()):
        pytest.skip("neither Blender nor Chromium with three.js is installed (docs/export.md)")
    out = subprocess.run([sys.executable, str(CHECK)], capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout + out.stderr
    checked = [line for line in out.stdout.splitlines() if line.endswith("}") and " ok " in line]
    three = len(USD_FILES) if usd_installed() and available()["three.js"] else 0
    assert len(checked) == 5 * sum(available().values()) + three, out.stdout
