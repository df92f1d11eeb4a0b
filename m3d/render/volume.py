"""Volume rendering of the coarse field over packed, occupancy-filtered ray samples.

Each pixel's ray is clipped to the bounding sphere and marched with a fixed step (the sphere's
diameter over `samples_per_ray`, jittered per ray); samples in empty occupancy cells are dropped
before the field is evaluated, so the field only sees the packed survivors. Compositing uses
α_i = 1 − exp(−σ_i δ) and transmittance exp(−Σ_{j<i} σ_j δ) along each ray, computed over the
packed samples with one cumulative sum; colour (shaded per sample), opacity, depth and normal
are accumulated per ray, then the environment map fills what is left (or, for the views a
`Backdrop` picks, a solid colour: m3d.render.backdrop).
"""

from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor

from m3d.render.backdrop import Backdrop
from m3d.render.cameras import Cameras
from m3d.render.shading import shade


@dataclass(frozen=True)
class Samples:
    """The packed ray samples a render evaluated, for regularizers of the field's surface."""

    points: Float[Tensor, "N 3"]
    weights: Float[Tensor, " N"]  # compositing weight of each sample
    normals: Float[Tensor, "N 3"]  # the field's predicted normal there
    directions: Float[Tensor, "N 3"]  # its ray's unit direction
    rays: int  # rays of the render


@dataclass(frozen=True)
class VolumeRender:
    images: Float[Tensor, "B H W 3"]  # shaded colour over the background
    opacity: Float[Tensor, "B H W"]
    depth: Float[Tensor, "B H W"]
    normals: Float[Tensor, "B H W 3"]
    samples: int  # field evaluations (after occupancy filtering)
    packed: Samples | None = None


def sphere_interval(origins: Tensor, directions: Tensor, radius: float) -> tuple[Tensor, Tensor]:
    """Entry and exit distances of rays through the sphere (entry >= 0; exit < entry: a miss)."""
    b = (origins * directions).sum(-1)
    c = (origins * origins).sum(-1) - radius**2
    disc = (b * b - c).clamp_min(0).sqrt()
    hit = b * b - c > 0
    near = (-b - disc).clamp_min(0)
    far = torch.where(hit, -b + disc, torch.zeros_like(b) - 1)
    return near, far


def render_volume(
    geometry,
    background,
    cameras: Cameras,
    size: int,
    generator: torch.Generator,
    occupancy=None,
    samples_per_ray: int = 1024,
    radius: float = 2.0,
    modes: tuple[str, ...] | None = None,
    mix: Tensor | None = None,
    backdrop: Backdrop | None = None,
) -> VolumeRender:
    """Render `cameras` at size x size; `modes`/`mix` as m3d.render.shading (default albedo),
    over the environment map `background`, or over `backdrop`'s colours where it says."""
    device = next(geometry.parameters()).device
    batch = len(cameras)
    rays = cameras.rays(size, size)
    origins, directions = rays.origins.reshape(-1, 3), rays.directions.reshape(-1, 3)
    count = origins.shape[0]
    step = 2 * radius / samples_per_ray
    near, far = sphere_interval(origins, directions, radius)
    # 1. Candidate samples along every ray, then the occupancy filter.
    steps = ((far - near) / step).ceil().clamp(0, samples_per_ray).long()
    ray = torch.repeat_interleave(torch.arange(count), steps)
    first = torch.cumsum(steps, 0) - steps
    k = torch.arange(ray.numel()) - first[ray]
    jitter = torch.rand(count, generator=generator)
    t = near[ray] + (k + jitter[ray]) * step
    points = origins[ray] + t[:, None] * directions[ray]
    if occupancy is not None:
        keep = occupancy.occupied(points, step)
        ray, t, points = ray[keep], t[keep], points[keep]
    ray_d, points_d = ray.to(device), points.to(device)
    # 2. The field at the survivors, shaded in its view's mode.
    sample = geometry(points_d)
    view = ray_d // (size * size)
    if modes is None:
        modes, mix = ("albedo",) * batch, torch.zeros(batch)
    color = shade(
        sample.albedo, sample.normal, points_d, view, cameras.light_position.to(device), modes, mix
    )
    # 3. Compositing over the packed samples: exclusive cumulative optical depth per ray.
    tau = (sample.density * step).double()  # float64: one running sum spans every ray
    total = torch.cumsum(tau, 0)
    start = torch.zeros(count, device=device, dtype=tau.dtype)
    if ray_d.numel():
        first_of_ray = torch.ones_like(ray_d, dtype=torch.bool)
        first_of_ray[1:] = ray_d[1:] != ray_d[:-1]
        offsets = (total - tau)[first_of_ray]
        start[ray_d[first_of_ray]] = offsets
    before = total - tau - start[ray_d]
    weight = (torch.exp(-before) * -torch.expm1(-tau)).float()

    def accumulate(values: Tensor) -> Tensor:
        out = torch.zeros(count, *values.shape[1:], device=device, dtype=values.dtype)
        return out.index_add(0, ray_d, values)

    opacity = accumulate(weight)
    rgb = accumulate(weight[:, None] * color)
    depth = accumulate(weight * t.to(device))
    normals = accumulate(weight[:, None] * sample.normal)
    sky = background(directions.to(device))
    if backdrop is not None:
        sky = backdrop.fill(sky)
    image = rgb + (1 - opacity[:, None]) * sky
    shape = (batch, size, size)
    return VolumeRender(
        image.view(*shape, 3),
        opacity.view(shape),
        depth.view(shape),
        normals.view(*shape, 3),
        int(ray.numel()),
        Samples(points_d, weight, sample.normal, directions.to(device)[ray_d], count),
    )
