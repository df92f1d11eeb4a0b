"""Regularizers of a field's surface, computed from the samples of a volume render.

- `orientation`: DreamFusion's orientation loss, Σ_i stop_grad(w_i) · max(0, n_i · d)² per ray
  (the predicted normal n_i of a sample should not face away from the camera, d being the ray's
  direction), averaged over the rays;
- `normal_tie`: Ref-NeRF's predicted-normal loss, ‖n_i − n̂_i‖² where n̂_i = −∇σ / ‖∇σ‖ is the
  density's own normal by central differences one `step` apart, at `count` samples drawn by
  their compositing weight: the gradient reaches the density (the six evaluations around each
  sample) and the normal head, so the shading normals and the surface agree and a bumpy
  density shows as bumpy shading.
"""

import torch
import torch.nn.functional as F
from torch import Tensor

from m3d.render.volume import Samples

AXES = torch.eye(3)


def orientation(samples: Samples) -> Tensor:
    """Σ stop_grad(w) · max(0, n · d)² over each ray's samples, averaged over the rays."""
    facing_away = (samples.normals * samples.directions).sum(-1).clamp_min(0)
    return (samples.weights.detach() * facing_away.square()).sum() / max(samples.rays, 1)


def normal_tie(
    density, samples: Samples, count: int, step: float, generator: torch.Generator
) -> Tensor:
    """Mean ‖n − n̂‖² at `count` samples drawn by weight (n̂: the density's normal by central
    differences `step` apart); zero when the render has no weight."""
    weights = samples.weights.detach().cpu()
    if len(weights) == 0 or float(weights.sum()) <= 0:
        return samples.weights.new_zeros(())
    chosen = torch.multinomial(weights, count, replacement=True, generator=generator)
    chosen = chosen.to(samples.points.device)
    points = samples.points[chosen].detach()
    offsets = step * AXES.to(points)
    around = torch.cat([points[:, None] + offsets, points[:, None] - offsets], 1)
    values = density(around.reshape(-1, 3)).view(count, 2, 3)
    gradient = (values[:, 0] - values[:, 1]) / (2 * step)
    surface = F.normalize(-gradient, dim=-1)
    return (samples.normals[chosen] - surface).square().sum(-1).mean()
