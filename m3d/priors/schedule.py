"""Diffusion noise schedules, SDS timestep ranges and weightings w(t).

Discrete DDPM schedules: ``x_t = sqrt(abar_t) x + sqrt(1 - abar_t) eps`` for t in 0..T-1.
Weightings: ``uniform`` (w = 1, the coarse stage), ``one-minus-alpha-bar`` (w = 1 - abar_t,
DreamFusion's), ``sigma2`` (w = sigma_t^2 with sigma_t the noise level of the EDM/VE view,
sigma_t^2 = (1 - abar_t) / abar_t: the paper's fine-stage w(t) = sigma_t^2, written for eDiff-I's
EDM parametrization; in the VP view sigma_t^2 would be 1 - abar_t, which is the option above).
"""

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor

from m3d.priors.names import WEIGHTINGS


@dataclass(frozen=True)
class NoiseSchedule:
    """abar_t (cumulative product of 1 - beta_t) for t = 0..T-1."""

    alphas_cumprod: Float[Tensor, " T"]

    @property
    def steps(self) -> int:
        return self.alphas_cumprod.shape[0]

    @classmethod
    def scaled_linear(cls, steps: int = 1000, beta_start: float = 0.00085, beta_end: float = 0.012):
        """Stable Diffusion's schedule: betas linear in sqrt space."""
        betas = torch.linspace(beta_start**0.5, beta_end**0.5, steps, dtype=torch.float64) ** 2
        return cls(torch.cumprod(1 - betas, 0).float())

    @classmethod
    def linear(cls, steps: int = 1000, beta_start: float = 0.0001, beta_end: float = 0.02):
        """DDPM's original schedule (also DeepFloyd IF's stage I family)."""
        betas = torch.linspace(beta_start, beta_end, steps, dtype=torch.float64)
        return cls(torch.cumprod(1 - betas, 0).float())

    def weight(self, t: Int[Tensor, " B"], weighting: str) -> Float[Tensor, " B"]:
        abar = self.alphas_cumprod.to(t.device)[t]
        if weighting == "uniform":
            return torch.ones_like(abar)
        if weighting == "one-minus-alpha-bar":
            return 1 - abar
        if weighting == "sigma2":
            return (1 - abar) / abar
        raise ValueError(
            f"unknown SDS weighting {weighting!r}: choose one of {', '.join(WEIGHTINGS)}"
        )


@dataclass(frozen=True)
class TimestepRange:
    """SDS timesteps as fractions of the schedule, optionally annealed linearly over a run.

    From iteration 0 to `anneal_iters` the range moves from `start` to `end` (`end` None: fixed).
    """

    start: tuple[float, float] = (0.02, 0.98)
    end: tuple[float, float] | None = None
    anneal_iters: int = 0

    def at(self, iteration: int) -> tuple[float, float]:
        if self.end is None or self.anneal_iters <= 0:
            return self.start
        f = min(max(iteration / self.anneal_iters, 0.0), 1.0)
        return tuple(a + f * (b - a) for a, b in zip(self.start, self.end, strict=True))

    def sample(
        self, batch: int, steps: int, iteration: int, generator: torch.Generator
    ) -> Int[Tensor, " B"]:
        """Integer timesteps, uniform over the range at this iteration (inclusive)."""
        low, high = self.at(iteration)
        first, last = int(low * (steps - 1)), int(high * (steps - 1))
        return torch.randint(first, last + 1, (batch,), generator=generator)
