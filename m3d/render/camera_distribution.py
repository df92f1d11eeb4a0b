"""Where random training cameras and their point light are drawn from (paper appendix).

Kept free of torch so that stage configs, which extend it, can be read by `m3d --help`.
"""

from dataclasses import dataclass, replace
from typing import Annotated

from m3d.formats.configs import Between, Ordered

Range = tuple[float, float]


@dataclass(frozen=True)
class CameraDistribution:
    """Camera and light sampling ranges; DreamFusion's elevation and azimuth, Magic3D's rest."""

    elevation_range: Annotated[Range, Ordered(-90, 90)] = (-10.0, 90.0)
    """Camera elevation range in degrees."""
    azimuth_range: Annotated[Range, Ordered(-360, 360)] = (-180.0, 180.0)
    """Camera azimuth range in degrees (0 looks at the object's front)."""
    distance_range: Annotated[Range, Ordered(0.01, 1000)] = (1.5, 2.0)
    """Camera distance range from the origin."""
    focal_range: Annotated[Range, Ordered(0.01, 100)] = (0.7, 1.35)
    """Focal length range, as a multiple of the image width."""
    light_angle_max: Annotated[float, Between(0, 180)] = 60.0
    """Largest angle in degrees between the light and the camera direction."""
    light_distance_range: Annotated[Range, Ordered(0, 1000)] = (0.8, 1.5)
    """Point-light distance range from the origin."""


COARSE_CAMERAS = CameraDistribution()
CLOSEUP_CAMERAS = replace(COARSE_CAMERAS, focal_range=(1.2, 1.8))
