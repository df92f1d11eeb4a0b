"""The multi-resolution hash encoding: its levels, and three implementations that agree."""

import os
import subprocess
import sys

import pytest
import torch

from m3d.fields.hashgrid import (
    HashEncoding,
    HashGridConfig,
    _TorchEncode,
    corner_indices,
    encode,
    level_scales,
    reference_encode,
)
from m3d.fields.kernel import library
from m3d.fields.state import hash_config
from m3d.stages.config import PRESETS

SMALL = HashGridConfig(levels=6, log2_size=10, features=3, min_resolution=3, max_resolution=96)


def test_paper_levels_grow_exponentially_from_16_to_4096():
    scales = level_scales(hash_config(PRESETS["paper"].coarse))
    assert scales[0] == 16 and scales[-1] == 4096 and len(scales) == 16
    ratios = scales[1:] / scales[:-1]
    assert torch.all((ratios > 1.40) & (ratios < 1.50)), "b = exp(ln 256 / 15) = 1.447"


def test_dense_levels_index_every_vertex_once_and_hashed_levels_stay_in_the_table():
    grid = torch.stack(torch.meshgrid(*[torch.arange(4.0)] * 3, indexing="ij"), -1).view(-1, 3)
    index, weight = corner_indices(grid / 4 + 1e-3, 4.0, 2**10)  # (4 + 1)^3 = 125 <= 1024: dense
    assert index.unique().numel() == 125 and index.max() < 125
    assert torch.allclose(weight.sum(1), torch.ones(len(grid)))
    index, _ = corner_indices(torch.rand(1000, 3), 64.0, 2**10)  # 65^3 > 1024: hashed
    assert index.min() >= 0 and index.max() < 2**10 and index.unique().numel() > 900


def test_the_encoding_interpolates_trilinearly_inside_a_cell():
    encoding = HashEncoding(HashGridConfig(1, 10, 1, 2, 2))
    with torch.no_grad():
        encoding.table[0, :27, 0] = torch.arange(27.0)  # value = x + 3y + 9z at the vertices
    points = torch.rand(50, 3, generator=torch.Generator().manual_seed(0))
    expected = (points * 2) @ torch.tensor([1.0, 3.0, 9.0])
    assert torch.allclose(encoding(points)[:, 0], expected, atol=1e-5)


def _table(generator, features=SMALL.features):
    return torch.rand(SMALL.levels, 2**SMALL.log2_size, features, generator=generator) * 2 - 1


@pytest.mark.parametrize("features", [3, 1, 2, 4, 8])  # the kernel's generic and unrolled loops
@pytest.mark.parametrize("implementation", ["kernel", "torch"])
def test_implementations_match_the_reference_forward_and_backward(implementation, features):
    if implementation == "kernel" and library() is None:
        pytest.skip("no C compiler here: the kernel is not built")
    generator = torch.Generator().manual_seed(1)
    table = _table(generator, features).requires_grad_()
    scales = level_scales(SMALL)
    points = torch.rand(3000, 3, generator=generator)
    points[:5] = torch.tensor([0.0, 1.0, 0.5])  # the box's faces are inside too
    upstream = torch.randn(3000, SMALL.levels * features, generator=generator)
    expected = reference_encode(points, table, scales)
    (want,) = torch.autograd.grad((expected * upstream).sum(), table)
    run = encode if implementation == "kernel" else _TorchEncode.apply
    got = run(points, table, scales)
    (grad,) = torch.autograd.grad((got * upstream).sum(), table)
    assert torch.allclose(got, expected, atol=1e-5)
    assert torch.allclose(grad, want, atol=1e-4)


def test_table_gradient_matches_finite_differences():
    generator = torch.Generator().manual_seed(2)
    table = _table(generator).double()
    scales = level_scales(SMALL)
    points = torch.rand(40, 3, generator=generator).double()
    weights = torch.randn(40, SMALL.output_dim, generator=generator).double()
    table.requires_grad_()
    (grad,) = torch.autograd.grad(
        (_TorchEncode.apply(points, table, scales) * weights).sum(), table
    )
    used = grad.abs().flatten().nonzero()[:20, 0].tolist()
    for flat in used:
        step = torch.zeros_like(table).view(-1)
        step[flat] = 1e-6
        plus = (
            reference_encode(points, table.detach() + step.view_as(table), scales) * weights
        ).sum()
        minus = (
            reference_encode(points, table.detach() - step.view_as(table), scales) * weights
        ).sum()
        assert abs((plus - minus).item() / 2e-6 - grad.view(-1)[flat].item()) < 1e-6


def test_without_a_compiler_the_pytorch_version_runs(tmp_path):
    script = (
        "import torch; from m3d.fields.kernel import library; "
        "from m3d.fields.hashgrid import HashEncoding, HashGridConfig; "
        "assert library() is None; e = HashEncoding(HashGridConfig(4, 8, 2, 2, 16)); "
        "e(torch.rand(10, 3)).sum().backward(); assert e.table.grad is not None"
    )
    env = {**os.environ, "M3D_KERNELS": "0", "XDG_CACHE_HOME": str(tmp_path)}
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True)
    assert result.returncode == 0, result.stderr.decode()
    assert not (tmp_path / "m3d").exists(), "nothing was compiled"
