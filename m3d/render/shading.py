"""Point-light shading shared by the world renders and the stages (Magic3D appendix, DreamFusion).

`lit` = ambient + (1 − ambient)·max(0, n·l) for a point light; the modes are albedo-only,
textureless (white albedo, lit), diffuse (albedo times lit) and soft (albedo times a random mix
of 1 and lit, one mix per view). Works on any batch of points as long as each has its view's
index, so it serves pixels (rasterized) and packed ray samples (volume rendering) alike.
"""

import torch
from jaxtyping import Float, Int
from torch import Tensor

SHADINGS = ("albedo", "textureless", "diffuse", "soft")
AMBIENT = 0.3


def shade(
    albedo: Float[Tensor, "N 3"],
    normals: Float[Tensor, "N 3"],
    points: Float[Tensor, "N 3"],
    view: Int[Tensor, " N"],
    light_position: Float[Tensor, "B 3"],
    modes: tuple[str, ...],
    mix: Float[Tensor, " B"],
) -> Float[Tensor, "N 3"]:
    """Colour of each point under its view's light and shading mode."""
    to_light = light_position[view] - points
    to_light = to_light / to_light.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    lit = AMBIENT + (1 - AMBIENT) * (normals * to_light).sum(-1, keepdim=True).clamp_min(0)
    code = torch.tensor([SHADINGS.index(m) for m in modes], device=albedo.device)[view][:, None]
    s = mix.to(albedo.device)[view][:, None]
    return torch.where(
        code == 0,
        albedo,
        torch.where(
            code == 1,
            lit.expand_as(albedo),
            torch.where(code == 2, albedo * lit, albedo * (1 - s + s * lit)),
        ),
    )
