"""Cameras and lights: the paper's random sampling, fixed orbits, per-pixel rays and clip matrices.

Conventions (docs/conventions.md): the world is right-handed with +Z up and an object's front
facing +X; azimuth is measured from +X towards +Y, elevation from the XY plane towards +Z. Camera
frames follow OpenGL (look down -Z, +Y up). Pixel rows run top to bottom and pixel (row i, col j)
has its centre at (j + 0.5, i + 0.5); normalized device coordinates are x = 2u/W - 1, y = 1 - 2v/H.
The focal length in pixels is the focal multiplier times the image width; pixels are square and the
principal point is the image centre.
"""

import math
from dataclasses import dataclass

import torch
from jaxtyping import Float
from torch import Tensor

from m3d.render.camera_distribution import CLOSEUP_CAMERAS, COARSE_CAMERAS, CameraDistribution

__all__ = [
    "CLOSEUP_CAMERAS",
    "COARSE_CAMERAS",
    "CameraDistribution",
    "Cameras",
    "Rays",
    "camera_records",
    "orbit_cameras",
    "sample_cameras",
    "view_label",
]

NEAR, FAR = 0.05, 100.0


@dataclass(frozen=True)
class Rays:
    """Per-pixel rays: origins and unit directions in world space."""

    origins: Float[Tensor, "B H W 3"]
    directions: Float[Tensor, "B H W 3"]


@dataclass(frozen=True)
class Cameras:
    """A batch of look-at-the-origin cameras with a point light each; angles in degrees."""

    elevation: Float[Tensor, " B"]
    azimuth: Float[Tensor, " B"]
    distance: Float[Tensor, " B"]
    focal: Float[Tensor, " B"]
    light_position: Float[Tensor, "B 3"]

    def __len__(self) -> int:
        return self.elevation.shape[0]

    def to(self, device: torch.device | str) -> "Cameras":
        return Cameras(*(getattr(self, name).to(device) for name in self.__dataclass_fields__))

    def __getitem__(self, index: slice) -> "Cameras":
        """The cameras of a slice of the batch."""
        return Cameras(*(getattr(self, name)[index] for name in self.__dataclass_fields__))

    @property
    def position(self) -> Float[Tensor, "B 3"]:
        return self.distance[:, None] * _direction(self.elevation, self.azimuth)

    def conditioning(self) -> Float[Tensor, "B 4"]:
        """(elevation, azimuth, distance, focal) per camera: what a camera-aware prior reads."""
        return torch.stack([self.elevation, self.azimuth, self.distance, self.focal], dim=1)

    def view_labels(self) -> list[str]:
        """front, side, back or overhead for each camera, for view-dependent prompts."""
        return [
            view_label(a, e)
            for a, e in zip(self.azimuth.tolist(), self.elevation.tolist(), strict=True)
        ]

    def camera_to_world(self) -> Float[Tensor, "B 4 4"]:
        """Columns: camera right, up, back (= -forward) axes and centre, in world space."""
        azimuth = torch.deg2rad(self.azimuth)
        forward = -_direction(self.elevation, self.azimuth)
        zero = torch.zeros_like(azimuth)
        # The tangent of the azimuth circle stays defined straight overhead, unlike cross(f, up).
        right = torch.stack([-torch.sin(azimuth), torch.cos(azimuth), zero], dim=-1)
        up = torch.linalg.cross(right, forward)
        matrix = torch.zeros(len(self), 4, 4, dtype=azimuth.dtype, device=azimuth.device)
        matrix[:, :3, 0], matrix[:, :3, 1], matrix[:, :3, 2] = right, up, -forward
        matrix[:, :3, 3], matrix[:, 3, 3] = self.position, 1.0
        return matrix

    def world_to_camera(self) -> Float[Tensor, "B 4 4"]:
        c2w = self.camera_to_world()
        rotation_t = c2w[:, :3, :3].transpose(1, 2)
        matrix = torch.zeros_like(c2w)
        matrix[:, :3, :3] = rotation_t
        matrix[:, :3, 3] = -(rotation_t @ c2w[:, :3, 3:]).squeeze(-1)
        matrix[:, 3, 3] = 1.0
        return matrix

    def projection(self, height: int, width: int) -> Float[Tensor, "B 4 4"]:
        """OpenGL perspective projection (camera space to clip space)."""
        matrix = torch.zeros(len(self), 4, 4, dtype=self.focal.dtype, device=self.focal.device)
        matrix[:, 0, 0] = 2.0 * self.focal
        matrix[:, 1, 1] = 2.0 * self.focal * width / height
        matrix[:, 2, 2] = -(FAR + NEAR) / (FAR - NEAR)
        matrix[:, 2, 3] = -2.0 * FAR * NEAR / (FAR - NEAR)
        matrix[:, 3, 2] = -1.0
        return matrix

    def mvp(self, height: int, width: int) -> Float[Tensor, "B 4 4"]:
        """World space to clip space, for rasterization."""
        return self.projection(height, width) @ self.world_to_camera()

    def rays(self, height: int, width: int) -> Rays:
        """One ray per pixel, through the pixel centre."""
        device, dtype = self.focal.device, self.focal.dtype
        v, u = torch.meshgrid(
            torch.arange(height, device=device, dtype=dtype) + 0.5,
            torch.arange(width, device=device, dtype=dtype) + 0.5,
            indexing="ij",
        )
        f = (self.focal * width)[:, None, None]
        camera_dirs = torch.stack(
            [
                (u - width / 2) / f,
                -(v - height / 2) / f,
                -torch.ones_like(f).expand(-1, height, width),
            ],
            dim=-1,
        )
        rotation = self.camera_to_world()[:, :3, :3]
        directions = torch.einsum("bij,bhwj->bhwi", rotation, camera_dirs)
        directions = directions / directions.norm(dim=-1, keepdim=True)
        origins = self.position[:, None, None, :].expand_as(directions)
        return Rays(origins=origins, directions=directions)


def view_label(azimuth: float, elevation: float) -> str:
    """DreamFusion's view classes: overhead above 60 deg, else front/back/side by azimuth."""
    if elevation > 60.0:
        return "overhead"
    a = abs((azimuth + 180.0) % 360.0 - 180.0)
    return "front" if a < 45.0 else "back" if a > 135.0 else "side"


def sample_cameras(n: int, distribution: CameraDistribution, generator: torch.Generator) -> Cameras:
    """`n` random cameras and lights, on the CPU; equal generators give equal cameras."""

    def uniform(bounds: tuple[float, float], size: tuple[int, ...] = ()) -> Tensor:
        low, high = bounds
        return low + (high - low) * torch.rand((n, *size), generator=generator)

    elevation, azimuth = uniform(distribution.elevation_range), uniform(distribution.azimuth_range)
    distance, focal = uniform(distribution.distance_range), uniform(distribution.focal_range)
    # The light: the camera direction turned by psi ~ U(0, max) about a random perpendicular axis.
    toward_camera = _direction(elevation, azimuth)
    psi = torch.deg2rad(uniform((0.0, distribution.light_angle_max)))
    perpendicular = _random_perpendicular(toward_camera, generator)
    light_dir = torch.cos(psi)[:, None] * toward_camera + torch.sin(psi)[:, None] * perpendicular
    light_position = uniform(distribution.light_distance_range)[:, None] * light_dir
    return Cameras(elevation, (azimuth + 180.0) % 360.0 - 180.0, distance, focal, light_position)


def orbit_cameras(
    n: int, elevation: float = 15.0, distance: float = 2.0, focal: float = 1.0
) -> Cameras:
    """`n` cameras evenly around the object, starting at its front, light at each camera."""
    azimuth = (torch.arange(n, dtype=torch.float32) * (360.0 / n) + 180.0) % 360.0 - 180.0
    elevations = torch.full((n,), float(elevation))
    distances = torch.full((n,), float(distance))
    light = distances[:, None] * _direction(elevations, azimuth)
    return Cameras(elevations, azimuth, distances, torch.full((n,), float(focal)), light)


def camera_records(cameras: Cameras, size: int) -> list[dict]:
    """One JSON-ready record per camera (`m3d cameras`): index, view label, resolution `size`,
    angles (degrees), distance, focal multiplier, position, light position, and the camera-to-world
    and model-view-projection (for a `size`-square image) matrices as nested lists."""
    columns = {  # each computed once for the batch (position and light are properties)
        "azimuth": cameras.azimuth,
        "elevation": cameras.elevation,
        "distance": cameras.distance,
        "focal": cameras.focal,
        "position": cameras.position,
        "light_position": cameras.light_position,
        "camera_to_world": cameras.camera_to_world(),
        "mvp": cameras.mvp(size, size),
    }
    values = {name: column.tolist() for name, column in columns.items()}
    return [
        {"index": i, "view": view, "resolution": size} | {k: v[i] for k, v in values.items()}
        for i, view in enumerate(cameras.view_labels())
    ]


def _direction(
    elevation: Float[Tensor, " B"], azimuth: Float[Tensor, " B"]
) -> Float[Tensor, "B 3"]:
    """Unit vector from the origin towards the given elevation and azimuth (degrees)."""
    e, a = torch.deg2rad(elevation), torch.deg2rad(azimuth)
    return torch.stack(
        [torch.cos(e) * torch.cos(a), torch.cos(e) * torch.sin(a), torch.sin(e)], dim=-1
    )


def _random_perpendicular(
    axis: Float[Tensor, "B 3"], generator: torch.Generator
) -> Float[Tensor, "B 3"]:
    """A uniformly random unit vector perpendicular to each (unit) row of `axis`."""
    # Build an orthonormal basis (b1, b2) of the plane; a helper axis far from `axis` avoids b1 = 0.
    helper = torch.where(
        axis[:, 2:3].abs() < 0.9, torch.tensor([0.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 0.0])
    )
    b1 = torch.linalg.cross(axis, helper)
    b1 = b1 / b1.norm(dim=-1, keepdim=True)
    b2 = torch.linalg.cross(axis, b1)
    angle = 2.0 * math.pi * torch.rand(axis.shape[0], generator=generator)
    return torch.cos(angle)[:, None] * b1 + torch.sin(angle)[:, None] * b2
