"""Multi-resolution hash encoding (Müller et al. 2022), the coarse field's geometry and colour code.

Level l has resolution N_l = floor(N_min · b^l), b = exp((ln N_max − ln N_min) / (L − 1)); a
point's feature at a level is the trilinear blend of the 8 table entries of its grid cell's
corners, indexed densely where the level's (N_l + 1)³ vertices fit in the table and by a spatial
hash otherwise. The encoding is the concatenation of the L levels' F features.

Three implementations give the same values: `reference_encode` (plain PyTorch indexing under
autograd: the baseline of bench/hashgrid.py, and the tests' oracle), the fused C kernel
(m3d.fields.kernel, CPU float32: forward over points in parallel, backward over levels in
parallel), and a vectorized PyTorch fallback with an explicit index_add backward (CUDA, or a CPU
without a C compiler).
"""

import math
from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor, nn

PRIMES = (1, 2654435761, 805459861)


@dataclass(frozen=True)
class HashGridConfig:
    """A multiresolution hash grid (a coarse config's `hash_*` fields, m3d.fields.state)."""

    levels: int
    log2_size: int
    features: int
    min_resolution: int
    max_resolution: int

    @property
    def output_dim(self) -> int:
        return self.levels * self.features


def level_scales(config: HashGridConfig) -> Float[Tensor, " L"]:
    """Grid resolution of each level."""
    if config.levels == 1:
        return torch.tensor([float(config.min_resolution)])
    growth = math.exp(
        (math.log(config.max_resolution) - math.log(config.min_resolution)) / (config.levels - 1)
    )
    return torch.tensor(
        [
            math.floor(config.min_resolution * growth**level + 1e-6)  # the last is N_max exactly
            for level in range(config.levels)
        ],
        dtype=torch.float32,
    )


def corner_indices(
    points: Float[Tensor, "N 3"], scale: float, size: int
) -> tuple[Int[Tensor, "N 8"], Float[Tensor, "N 8"]]:
    """Table indices and trilinear weights of the 8 corners around each point at one level."""
    position = points * scale
    base = position.floor()
    frac = position - base
    base = base.long()
    res1 = math.ceil(scale) + 1
    dense = res1**3 <= size
    offsets = torch.tensor(
        [[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], device=points.device
    )
    corner = base[:, None, :] + offsets[None]  # (N, 8, 3)
    if dense:
        index = corner[..., 0] + res1 * (corner[..., 1] + res1 * corner[..., 2])
    else:
        index = (
            (corner[..., 0] * PRIMES[0])
            ^ (corner[..., 1] * PRIMES[1])
            ^ (corner[..., 2] * PRIMES[2])
        ) & (size - 1)
    weight = torch.where(offsets[None].bool(), frac[:, None, :], 1 - frac[:, None, :]).prod(-1)
    return index, weight


def reference_encode(
    points: Float[Tensor, "N 3"], table: Float[Tensor, "L T F"], scales: Tensor
) -> Float[Tensor, "N LF"]:
    """The naive implementation: gather under autograd, level by level."""
    points = _clamp(points)
    outputs = []
    for level in range(table.shape[0]):
        index, weight = corner_indices(points, float(scales[level]), table.shape[1])
        outputs.append((table[level][index] * weight[..., None].to(table.dtype)).sum(1))
    return torch.cat(outputs, -1)


def _clamp(points: Tensor) -> Tensor:
    """Points in [0, 1): the last grid vertex of a level stays inside its table."""
    return points.clamp(0.0, 1.0 - 1e-6)


class _KernelEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, table, scales):
        from m3d.fields.kernel import library

        lib = library()
        levels, size, features = table.shape
        out = torch.empty(points.shape[0], levels * features, dtype=torch.float32)
        lib.hashgrid_forward(
            points.data_ptr(),
            table.data_ptr(),
            scales.data_ptr(),
            out.data_ptr(),
            points.shape[0],
            levels,
            size,
            features,
        )
        ctx.save_for_backward(points, scales)
        ctx.table_shape = table.shape
        return out

    @staticmethod
    def backward(ctx, grad_out):
        from m3d.fields.kernel import library

        points, scales = ctx.saved_tensors
        levels, size, features = ctx.table_shape
        grad_table = torch.empty(ctx.table_shape, dtype=torch.float32)  # the kernel zeroes it
        grad_out = grad_out.contiguous().float()
        library().hashgrid_backward(
            points.data_ptr(),
            grad_out.data_ptr(),
            scales.data_ptr(),
            grad_table.data_ptr(),
            points.shape[0],
            levels,
            size,
            features,
        )
        return None, grad_table, None


class _TorchEncode(torch.autograd.Function):
    """Vectorized gathers forward; index_add_ into the table backward (no autograd graph)."""

    @staticmethod
    def forward(ctx, points, table, scales):
        levels, size, features = table.shape
        flat = table.reshape(-1, features)
        index, weight = _all_corners(_clamp(points), scales, size)
        gathered = flat[index]  # (N, L, 8, F)
        ctx.save_for_backward(index, weight)
        ctx.table_shape = table.shape
        return (gathered * weight[..., None]).sum(2).reshape(points.shape[0], -1)

    @staticmethod
    def backward(ctx, grad_out):
        index, weight = ctx.saved_tensors
        levels, size, features = ctx.table_shape
        grad = grad_out.reshape(-1, levels, 1, features) * weight[..., None]
        grad_table = torch.zeros(levels * size, features, dtype=grad.dtype, device=grad.device)
        grad_table.index_add_(0, index.reshape(-1), grad.reshape(-1, features))
        return None, grad_table.view(ctx.table_shape), None


def _all_corners(points: Tensor, scales: Tensor, size: int) -> tuple[Tensor, Tensor]:
    """Flat table indices (N, L, 8) over all levels, and their weights."""
    pairs = [corner_indices(points, float(s), size) for s in scales.tolist()]
    shift = torch.arange(len(pairs), device=points.device)[None, :, None] * size
    index = torch.stack([p[0] for p in pairs], 1) + shift
    return index, torch.stack([p[1] for p in pairs], 1).to(points.dtype)


def encode(
    points: Float[Tensor, "N 3"], table: Float[Tensor, "L T F"], scales: Tensor
) -> Float[Tensor, "N LF"]:
    """The hash encoding of points in [0, 1]³ (clamped), by the fastest implementation here."""
    from m3d.fields.kernel import library

    points = _clamp(points.detach())
    if table.device.type == "cpu" and table.dtype == torch.float32 and library() is not None:
        return _KernelEncode.apply(points.contiguous(), table.contiguous(), scales.contiguous())
    return _TorchEncode.apply(points, table, scales.to(points.device))


class HashEncoding(nn.Module):
    """The learnable table of a hash encoding; call it on points in [0, 1]³."""

    def __init__(self, config: HashGridConfig) -> None:
        super().__init__()
        self.config = config
        size = 2**config.log2_size
        self.table = nn.Parameter(
            torch.empty(config.levels, size, config.features).uniform_(-1e-4, 1e-4)
        )
        self.register_buffer("scales", level_scales(config), persistent=False)

    def forward(self, points: Float[Tensor, "N 3"]) -> Float[Tensor, "N LF"]:
        return encode(points, self.table, self.scales.cpu())
