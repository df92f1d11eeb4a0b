"""Random solid colours behind some views, in place of the environment map.

The coarse and refine stages' `random_background` share of views (why: their configs). A
`Backdrop` picks the views that get a solid colour; both renderers (volume and surface) fill
their background rays through `Backdrop.fill`.
"""

from dataclasses import dataclass

import torch
from jaxtyping import Bool, Float
from torch import Tensor


@dataclass(frozen=True)
class Backdrop:
    """Solid colours that replace the environment map behind some views: the views where
    `chosen` is true are composited over their row of `colors`."""

    chosen: Bool[Tensor, " B"]
    colors: Float[Tensor, "B 3"]

    @staticmethod
    def draw(batch: int, chance: float, generator: torch.Generator) -> "Backdrop | None":
        """Each of `batch` views over a uniformly random colour with probability `chance`;
        None (nothing drawn) when `chance` is 0."""
        if chance <= 0:
            return None
        chosen = torch.rand(batch, generator=generator) < chance
        return Backdrop(chosen, torch.rand(batch, 3, generator=generator))

    def fill(self, sky: Float[Tensor, "N 3"]) -> Float[Tensor, "N 3"]:
        """The background colours of every view's rays (view-major, the same number per view)
        with the chosen views' replaced by their solid colour."""
        if len(sky) % len(self.chosen):
            raise ValueError(f"{len(sky)} rays do not split into {len(self.chosen)} views")
        per_view = sky.view(len(self.chosen), -1, 3)
        solid = self.colors.to(sky)[:, None, :].expand_as(per_view)
        return torch.where(self.chosen.to(sky.device)[:, None, None], solid, per_view).view(-1, 3)
