"""The coarse stage's neural field and its environment-map background (Magic3D §4.1, appendix).

Geometry and colour share one hash encoding of the point (normalized from the bounding sphere's
cube [−r, r]³ to [0, 1]³); a single-hidden-layer MLP (32 units) gives density and albedo, another
gives the normal. Density is softplus(raw + bias) with the pre-activation bias
τ·(1 − ‖μ‖/ρ) (τ = 10, ρ = 0.5) that starts the optimization from a blob at the origin; albedo
is sigmoid(raw); normals are normalized. The background is a small MLP of the ray direction.
Tensor names match the `field` checkpoint schema (docs/checkpoint-format.md).
"""

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from m3d.fields.hashgrid import HashEncoding, HashGridConfig
from m3d.fields.sizes import DIRECTION_FREQUENCIES


class MLP(nn.Module):
    """Linear, ReLU, Linear: the paper's single-layer MLPs (`hidden` and `out` in checkpoints)."""

    def __init__(self, inputs: int, hidden: int, outputs: int) -> None:
        super().__init__()
        self.hidden, self.out = nn.Linear(inputs, hidden), nn.Linear(hidden, outputs)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(F.relu(self.hidden(x)))


@dataclass(frozen=True)
class FieldSample:
    density: Float[Tensor, " N"]
    albedo: Float[Tensor, "N 3"]
    normal: Float[Tensor, "N 3"]


class Geometry(nn.Module):
    """Density, albedo and normal at world points."""

    def __init__(
        self,
        encoding: HashGridConfig,
        hidden: int,
        radius: float,
        bias_scale: float,
        bias_radius: float,
    ) -> None:
        super().__init__()
        self.encoding = HashEncoding(encoding)
        self.density_albedo = MLP(encoding.output_dim, hidden, 4)
        self.normal = MLP(encoding.output_dim, hidden, 3)
        self.radius, self.bias_scale, self.bias_radius = radius, bias_scale, bias_radius

    def density_bias(self, points: Float[Tensor, "N 3"]) -> Float[Tensor, " N"]:
        return self.bias_scale * (1 - points.norm(dim=-1) / self.bias_radius)

    def features(self, points: Float[Tensor, "N 3"]) -> Float[Tensor, "N D"]:
        return self.encoding((points / self.radius + 1) / 2)

    def forward(self, points: Float[Tensor, "N 3"]) -> FieldSample:
        h = self.features(points)
        raw = self.density_albedo(h)
        density = F.softplus(raw[:, 0] + self.density_bias(points))
        normal = F.normalize(self.normal(h), dim=-1)
        return FieldSample(density, torch.sigmoid(raw[:, 1:]), normal)

    def density(self, points: Float[Tensor, "N 3"]) -> Float[Tensor, " N"]:
        h = self.features(points)
        return F.softplus(self.density_albedo(h)[:, 0] + self.density_bias(points))

    def albedo(self, points: Float[Tensor, "N 3"]) -> Float[Tensor, "N 3"]:
        return torch.sigmoid(self.density_albedo(self.features(points))[:, 1:])


def direction_features(directions: Float[Tensor, "N 3"]) -> Float[Tensor, "N Db"]:
    """The direction and its sines and cosines at a few frequencies."""
    parts = [directions]
    for k in range(DIRECTION_FREQUENCIES):
        parts += [torch.sin(2**k * torch.pi * directions), torch.cos(2**k * torch.pi * directions)]
    return torch.cat(parts, -1)


class Background(MLP):
    """Environment map: colour of a ray direction (an MLP of 16 hidden units)."""

    def __init__(self, hidden: int) -> None:
        super().__init__(3 * (1 + 2 * DIRECTION_FREQUENCIES), hidden, 3)

    def forward(self, directions: Float[Tensor, "N 3"]) -> Float[Tensor, "N 3"]:
        features = direction_features(F.normalize(directions, dim=-1))
        return torch.sigmoid(super().forward(features))


class Material(nn.Module):
    """The fine stage's volume texture: albedo at world points from a hash encoding and a
    single-layer MLP (the coarse field's colour branch, kept when a field is extracted)."""

    def __init__(self, encoding: HashGridConfig, hidden: int, radius: float) -> None:
        super().__init__()
        self.encoding = HashEncoding(encoding)
        self.albedo = MLP(encoding.output_dim, hidden, 3)
        self.radius = radius

    @classmethod
    def of_geometry(cls, geometry: Geometry) -> "Material":
        """The coarse field's albedo as a material (same encoding, the MLP's colour rows)."""
        hidden = geometry.density_albedo.hidden
        material = cls(geometry.encoding.config, hidden.out_features, geometry.radius)
        with torch.no_grad():
            material.encoding.table.copy_(geometry.encoding.table)
            material.albedo.hidden.load_state_dict(hidden.state_dict())
            material.albedo.out.weight.copy_(geometry.density_albedo.out.weight[1:])
            material.albedo.out.bias.copy_(geometry.density_albedo.out.bias[1:])
        return material

    def forward(self, points: Float[Tensor, "N 3"]) -> Float[Tensor, "N 3"]:
        return torch.sigmoid(self.albedo(self.encoding((points / self.radius + 1) / 2)))
