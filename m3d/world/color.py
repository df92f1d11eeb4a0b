"""Colour difference: sRGB to CIELAB (D65) and CIEDE2000 (Sharma, Wu and Dalal 2005)."""

import math

import torch
from jaxtyping import Float
from torch import Tensor

_SRGB_TO_XYZ = torch.tensor(
    [
        [0.4124564, 0.3575761, 0.1804375],
        [0.2126729, 0.7151522, 0.0721750],
        [0.0193339, 0.1191920, 0.9503041],
    ],
    dtype=torch.float64,
)
_WHITE_D65 = torch.tensor([0.95047, 1.0, 1.08883], dtype=torch.float64)


def srgb_to_lab(rgb: Float[Tensor, "N 3"]) -> Float[Tensor, "N 3"]:
    """CIELAB (L in [0, 100]) of sRGB colours in [0, 1]."""
    c = rgb.double().clamp(0, 1)
    linear = torch.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = linear @ _SRGB_TO_XYZ.T / _WHITE_D65
    delta = 6 / 29
    f = torch.where(xyz > delta**3, xyz ** (1 / 3), xyz / (3 * delta**2) + 4 / 29)
    return torch.stack(
        [116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], -1
    )


def ciede2000(lab1: Float[Tensor, "N 3"], lab2: Float[Tensor, "N 3"]) -> Float[Tensor, " N"]:
    """The CIEDE2000 colour difference (kL = kC = kH = 1) between pairs of CIELAB colours."""
    l1, a1, b1 = lab1.double().unbind(-1)
    l2, a2, b2 = lab2.double().unbind(-1)
    # 1. Adjusted a', chroma C' and hue h'.
    c_mean = (torch.hypot(a1, b1) + torch.hypot(a2, b2)) / 2
    g = 0.5 * (1 - torch.sqrt(c_mean**7 / (c_mean**7 + 25.0**7)))
    a1p, a2p = (1 + g) * a1, (1 + g) * a2
    c1p, c2p = torch.hypot(a1p, b1), torch.hypot(a2p, b2)
    h1p = torch.where(c1p == 0, 0.0, torch.rad2deg(torch.atan2(b1, a1p)) % 360)
    h2p = torch.where(c2p == 0, 0.0, torch.rad2deg(torch.atan2(b2, a2p)) % 360)
    # 2. Differences in lightness, chroma and hue.
    dl, dc = l2 - l1, c2p - c1p
    dh = h2p - h1p
    dh = torch.where(dh > 180, dh - 360, torch.where(dh < -180, dh + 360, dh))
    dh = torch.where(c1p * c2p == 0, 0.0, dh)
    dhp = 2 * torch.sqrt(c1p * c2p) * torch.sin(torch.deg2rad(dh / 2))
    # 3. Means, with the hue mean taken the short way round the circle.
    l_mean, cp_mean = (l1 + l2) / 2, (c1p + c2p) / 2
    h_sum = h1p + h2p
    h_mean = torch.where(
        (h1p - h2p).abs() <= 180,
        h_sum / 2,
        torch.where(h_sum < 360, (h_sum + 360) / 2, (h_sum - 360) / 2),
    )
    h_mean = torch.where(c1p * c2p == 0, h_sum, h_mean)
    # 4. Weighting functions and the rotation term.
    h = torch.deg2rad(h_mean)
    t = 1 - 0.17 * torch.cos(h - math.radians(30)) + 0.24 * torch.cos(2 * h)
    t = t + 0.32 * torch.cos(3 * h + math.radians(6)) - 0.20 * torch.cos(4 * h - math.radians(63))
    s_l = 1 + 0.015 * (l_mean - 50) ** 2 / torch.sqrt(20 + (l_mean - 50) ** 2)
    s_c = 1 + 0.045 * cp_mean
    s_h = 1 + 0.015 * cp_mean * t
    rotation = 30 * torch.exp(-(((h_mean - 275) / 25) ** 2))
    r_c = 2 * torch.sqrt(cp_mean**7 / (cp_mean**7 + 25.0**7))
    r_t = -torch.sin(torch.deg2rad(2 * rotation)) * r_c
    terms = (dl / s_l) ** 2 + (dc / s_c) ** 2 + (dhp / s_h) ** 2 + r_t * (dc / s_c) * (dhp / s_h)
    return torch.sqrt(terms.clamp_min(0))


def delta_e(rgb1: Float[Tensor, "N 3"], rgb2: Float[Tensor, "N 3"]) -> Float[Tensor, " N"]:
    """CIEDE2000 between sRGB colours in [0, 1]."""
    return ciede2000(srgb_to_lab(rgb1), srgb_to_lab(rgb2))
