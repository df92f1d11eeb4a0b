import logging
import sys

import pytest
import torch
from builders import sphere_dmtet_checkpoint
from helpers import M3D, TOOL, invoke, run


@pytest.fixture(autouse=True)
def m3d_logger():
    """Each test starts with the m3d logger as the library leaves it (commands configure it)."""
    logger = logging.getLogger("m3d")
    saved = (logger.handlers[:], logger.level, logger.propagate)
    yield
    logger.handlers[:], logger.level, logger.propagate = saved


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for the module's tests: bit-for-bit equality needs it (refine's parallel
    CPU reductions add in an order that varies from run to run, about 1e-6 after two
    iterations). Use with `pytestmark = pytest.mark.usefixtures("one_thread")`."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def sphere_dmtet():
    """The dmtet checkpoint of a red sphere (grid 32, surface at density 2)."""
    return sphere_dmtet_checkpoint(32)


@pytest.fixture
def m3d():
    """Run an m3d command line in this process: m3d("info", "x.m3d", input=b"...") gives its
    exit code, stdout and stderr (bytes) as a user would see them (see helpers.invoke)."""
    return lambda *args, **kw: invoke(list(args), **kw)


@pytest.fixture
def tool():
    """Run tests/ckpt_tool.py, a stand-in stage built on m3d's CLI machinery, in this process."""
    from ckpt_tool import tool as group

    return lambda *args, **kw: invoke(list(args), group=group, **kw)


@pytest.fixture
def m3d_process():
    """Run the real `m3d` console script as a process (for stdin, pipes, signals, terminals)."""
    return lambda *args, **kw: run([str(M3D), *args], **kw)


@pytest.fixture
def tool_process():
    """Run tests/ckpt_tool.py as a process."""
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
