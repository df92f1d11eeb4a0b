"""Baking a volume texture into a UV texture, and filling the texels no chart covers.

`bake` rasterizes the mesh in its UV layout (m3d.render.raster.rasterize_uv): each covered
texel gets the texture field's colour at its 3D point. `fill_empty` then gives every other
texel a colour pulled from the charts near it (push-pull over a pyramid of halvings): a seam
sampled bilinearly, or a mip level that averages a chart with its surroundings, sees the
chart's own colours and never the empty background.
"""

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor

from m3d.render.raster import interpolate, rasterize_uv


@dataclass(frozen=True)
class Baked:
    texture: Float[Tensor, "H W 3"]  # every texel filled, in [0, 1]
    covered: Bool[Tensor, "H W"]  # texels whose centre lies in a chart


@torch.no_grad()
def bake(
    vertices: Float[Tensor, "V 3"],
    faces: Int[Tensor, "F 3"],
    uv: Float[Tensor, "V 2"],
    albedo: Callable[[Tensor], Tensor],
    size: int,
    chunk: int = 2**16,
) -> Baked:
    """The albedo field sampled at every texel centre of a `size`² texture, the rest filled."""
    rast = rasterize_uv(uv, faces, (size, size))
    covered = rast.mask[0]
    points = interpolate(vertices[None], rast, faces)[0][covered]
    colors = torch.cat([albedo(p).float() for p in points.split(chunk)]) if len(points) else None
    texture = torch.zeros(size, size, 3)
    if colors is not None:
        texture[covered] = colors.clamp(0, 1).cpu()
    return Baked(fill_empty(texture, covered), covered)


def fill_empty(
    texture: Float[Tensor, "H W C"], covered: Bool[Tensor, "H W"]
) -> Float[Tensor, "H W C"]:
    """Uncovered texels take the coverage-weighted average of ever coarser neighbourhoods
    (push-pull); covered texels are kept as they are."""
    if not covered.any():
        return texture
    image = texture.permute(2, 0, 1)[None]
    weight = covered[None, None].to(image.dtype)
    filled = _push_pull(image * weight, weight)
    out = torch.where(covered[None, None], image, filled)
    return out[0].permute(1, 2, 0).contiguous()


def _push_pull(weighted: Tensor, weight: Tensor) -> Tensor:
    """Colours (premultiplied by weight) averaged down to one texel, then pulled back up."""
    height, width = weight.shape[-2:]
    colour = weighted / weight.clamp_min(1e-12)
    if height <= 1 and width <= 1:
        return colour
    coarse_weighted = F.avg_pool2d(weighted, 2, ceil_mode=True)
    coarse_weight = F.avg_pool2d(weight, 2, ceil_mode=True)
    coarse = _push_pull(coarse_weighted, coarse_weight)
    up = F.interpolate(coarse, scale_factor=2.0, mode="nearest")[..., :height, :width]
    return torch.where(weight > 0, colour, up)
