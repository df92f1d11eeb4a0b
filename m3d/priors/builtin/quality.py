"""How well a pixel prior's samples match their captions: colour and silhouette at the view.

For a sample of "a red cube, front view": the background is estimated from the image border
(world backgrounds are solid colours or vertical gradients), pixels far from it in CIEDE2000 are
the object; the colour most of its pixels show (each matched to the world's colours darkened by
any amount of light between ambient and full) must be the prompted one; and its mask must match
the ground-truth silhouette seen from that view: the best IoU over ground-truth masks rendered
from cameras spread over the view's sector and the coarse stage's distance, focal and elevation
ranges.
"""

import itertools
from dataclasses import dataclass
from functools import cache

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from m3d.render.cameras import Cameras
from m3d.world.appearance import COLORS
from m3d.world.captions import Description
from m3d.world.color import delta_e
from m3d.world.objects import OBJECTS
from m3d.world.render import render

OBJECT_THRESHOLD = 12.0  # CIEDE2000 from the background model: above it, a pixel is the object
SHADES = (0.35, 0.5, 0.65, 0.8, 1.0)  # how much light a surface gets: ambient 0.3 to fully lit
SECTORS = {"front": (-40.0, 0.0, 40.0), "side": (-90.0, 90.0), "back": (140.0, 180.0, 220.0)}


@dataclass(frozen=True)
class SampleQuality:
    color_right: bool
    silhouette_iou: float


def judge(image: Float[Tensor, "H W 3"], description: Description, view: str) -> SampleQuality:
    """Colour and silhouette of one sample (in [0, 1]) of a caption seen from `view`."""
    mask = object_mask(image)
    color_right = False
    if mask.any():
        wanted = description.color_of(OBJECTS[description.object].main)
        color_right = dominant_color(image[mask]) == wanted
    truths = _silhouettes(description.object, view, image.shape[0])
    ious = (
        (truths & mask).flatten(1).sum(1) / (truths | mask).flatten(1).sum(1).clamp_min(1)
    ).max()
    return SampleQuality(color_right, float(ious))


def dominant_color(pixels: Float[Tensor, "N 3"]) -> str:
    """The world colour most pixels show, allowing each to be that colour darkened by shading."""
    names = list(COLORS)
    palette = torch.tensor([COLORS[n] for n in names])
    shades = torch.tensor(SHADES)[:, None, None] * palette[None]  # (S, K, 3): albedo times light
    n, s, k = pixels.shape[0], *shades.shape[:2]
    distance = delta_e(
        pixels[:, None, None, :].expand(n, s, k, 3).reshape(-1, 3),
        shades.expand(n, s, k, 3).reshape(-1, 3),
    )
    label = distance.view(n, s, k).amin(1).argmin(1)
    return names[int(torch.bincount(label, minlength=k).argmax())]


def object_mask(image: Float[Tensor, "H W 3"]) -> Bool[Tensor, "H W"]:
    """Pixels unlike the background, modelled per row from the left and right border columns."""
    border = torch.stack([image[:, 0], image[:, -1]], 1).median(dim=1).values  # (H, 3): per row
    height, width, _ = image.shape
    background = border[:, None, :].expand(height, width, 3)
    difference = delta_e(image.reshape(-1, 3), background.reshape(-1, 3)).view(height, width)
    return difference > OBJECT_THRESHOLD


@cache
def _silhouettes(name: str, view: str, size: int) -> Tensor:
    """Ground-truth masks over a grid of cameras that the view label covers."""
    azimuths = SECTORS.get(view, (0.0,))
    elevations = (65.0, 77.0, 89.0) if view == "overhead" else (-10.0, 10.0, 30.0, 50.0)
    grid = list(itertools.product(azimuths, elevations, (1.5, 2.0), (0.8, 1.2)))
    a, e, d, f = (torch.tensor(v, dtype=torch.float32) for v in zip(*grid, strict=True))
    cameras = Cameras(e, a, d, f, torch.zeros(len(grid), 3))
    from m3d.world.captions import describe

    masks = render(describe(name), cameras, size, torch.Generator().manual_seed(0), "albedo").masks
    return masks > 0.5


def measure(
    prior, descriptions: list[Description], samples: int, seed: int = 0, steps: int = 50
) -> dict:
    """Shares of samples with the right colour and with silhouette IoU >= 0.5 (captions x views)."""
    from m3d.priors.sample import sample
    from m3d.world.captions import VIEWS, caption, with_view

    generator = torch.Generator().manual_seed(seed)
    right, matched, count = 0, 0, 0
    for description in descriptions:
        for view in VIEWS:
            prompts = [with_view(caption(description), view)] * samples
            for image in sample(prior, prompts, generator, steps=steps).permute(0, 2, 3, 1):
                quality = judge(image, description, view)
                right += quality.color_right
                matched += quality.silhouette_iou >= 0.5
                count += 1
    return {"samples": count, "color_right": right / count, "silhouette_ok": matched / count}
