import os
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).parent
M3D = Path(sys.executable).parent / "m3d"  # the installed console script
TOOL = TESTS / "ckpt_tool.py"


def run(args: list[str], *, input: bytes | None = None, **kwargs) -> subprocess.CompletedProcess:
    """Run a command to completion, capturing bytes; stdin is empty unless `input` is given."""
    env = {**os.environ, "COLUMNS": "100"}
    return subprocess.run(
        args,
        input=input if input is not None else b"",
        capture_output=True,
        timeout=120,
        env=env,
        **kwargs,
    )


@pytest.fixture
def m3d():
    """Run the real `m3d` console script: m3d("info", "x.m3d", input=b"...")."""
    return lambda *args, **kw: run([str(M3D), *args], **kw)


@pytest.fixture
def tool():
    """Run tests/ckpt_tool.py, a stand-in stage built on m3d's CLI machinery."""
    return lambda *args, **kw: run([sys.executable, str(TOOL), *args], **kw)


def pytest_collection_modifyitems(config, items):
    """Tests marked `gpu` run only where torch sees a CUDA device."""
    import torch

    if torch.cuda.is_available():
        return
    no_cuda = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(no_cuda)
