"""A coarse field's modules to and from the tensors of a `field` checkpoint.

Names follow docs/checkpoint-format.md: the hash table of shape (levels, entries, features) is
stored flat as `geometry.encoding` (levels · entries, features); MLPs as `<name>.hidden.*` and
`<name>.out.*`; the occupancy grid as `occupancy.density`.
"""

from collections.abc import Mapping

import torch
from torch import Tensor

from m3d.errors import CheckpointError
from m3d.fields.field import Background, Geometry
from m3d.fields.hashgrid import HashGridConfig
from m3d.geometry.occupancy import OccupancyGrid


def hash_config(cfg) -> HashGridConfig:
    """The hash grid a coarse config asks for."""
    return HashGridConfig(
        cfg.hash_levels,
        cfg.hash_log2_size,
        cfg.hash_features,
        cfg.hash_min_resolution,
        cfg.hash_max_resolution,
    )


def build_field(cfg) -> tuple[Geometry, Background, OccupancyGrid]:
    """Fresh modules for a coarse config (weights from torch's current seed)."""
    geometry = Geometry(
        hash_config(cfg),
        cfg.mlp_hidden,
        cfg.bound_radius,
        cfg.density_bias_scale,
        cfg.density_bias_radius,
    )
    occupancy = OccupancyGrid(
        cfg.occupancy_resolution, cfg.bound_radius, cfg.occupancy_init, cfg.occupancy_decay
    )
    return geometry, Background(cfg.background_hidden), occupancy


def parameters(geometry: Geometry, background: Background) -> dict[str, torch.nn.Parameter]:
    """The trainable parameters under their checkpoint names."""
    named = {"geometry.encoding": geometry.encoding.table}
    for head in ("density_albedo", "normal"):
        for key, p in getattr(geometry, head).named_parameters():
            named[f"geometry.{head}.{key}"] = p
    named |= {f"background.{key}": p for key, p in background.named_parameters()}
    return named


def field_tensors(geometry, background, occupancy) -> dict[str, Tensor]:
    tensors = {k: p.detach().cpu() for k, p in parameters(geometry, background).items()}
    tensors["geometry.encoding"] = tensors["geometry.encoding"].reshape(
        -1, geometry.encoding.config.features
    )
    tensors["occupancy.density"] = occupancy.density.cpu()
    return tensors


def load_field(cfg, tensors: Mapping[str, Tensor], source: str):
    """Modules of a coarse config with the checkpoint's weights."""
    geometry, background, occupancy = build_field(cfg)
    copy_weights(parameters(geometry, background), tensors, source, "its coarse config")
    density = tensors["occupancy.density"].float()
    if density.shape != occupancy.density.shape:
        raise CheckpointError(f"{source}: occupancy grid does not match its coarse config")
    occupancy.density = density.clone()
    return geometry, background, occupancy


def copy_weights(
    named: Mapping[str, torch.nn.Parameter], tensors: Mapping[str, Tensor], source: str, by: str
) -> None:
    """Copy each checkpoint tensor into the parameter of its name; a tensor whose size is not
    the one `by` (what decided the shapes) asks for is a CheckpointError."""
    for name, p in named.items():
        value = tensors[name].float()
        if value.numel() != p.numel():
            raise CheckpointError(
                f"{source}: tensor '{name}' has {value.numel()} values but {by} asks for "
                f"{p.numel()}; the file is damaged"
            )
        with torch.no_grad():
            p.copy_(value.view_as(p))
