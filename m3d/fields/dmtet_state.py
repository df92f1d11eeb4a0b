"""A DMTet mesh model (the fine stage's modules) to and from the tensors of a `dmtet`
checkpoint; m3d.fields.state is the coarse field's.

A `dmtet` checkpoint holds the grid's box, SDF and deformation, the volume texture (`material.*`)
and the environment map kept from the coarse stage (`background.*`); the grid resolution comes
from the `extract` record of its lineage and the texture's hash grid from the `coarse` record
(docs/checkpoint-format.md), which the caller reads (m3d.stages.lineage).
"""

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

from m3d.fields.field import Background, Material
from m3d.fields.state import copy_weights, hash_config
from m3d.geometry.dmtet import DMTet


@dataclass
class MeshModel:
    dmtet: DMTet
    material: Material
    background: Background

    def to(self, device: str) -> "MeshModel":
        for module in (self.dmtet, self.material, self.background):
            module.to(device)
        return self


def parameters(model: MeshModel) -> dict[str, torch.nn.Parameter]:
    """The tensors the fine stage optimizes, under their checkpoint names."""
    named = {"sdf": model.dmtet.sdf, "deformation": model.dmtet.deformation}
    named["material.encoding"] = model.material.encoding.table
    named |= {f"material.albedo.{k}": p for k, p in model.material.albedo.named_parameters()}
    return named


def mesh_tensors(model: MeshModel) -> dict[str, Tensor]:
    tensors = {k: p.detach().cpu() for k, p in parameters(model).items()}
    table = tensors["material.encoding"]
    tensors["material.encoding"] = table.reshape(-1, table.shape[-1])
    tensors["box"] = torch.stack([model.dmtet.low, model.dmtet.high]).cpu()
    tensors |= {f"background.{k}": p.detach().cpu() for k, p in model.background.named_parameters()}
    return tensors


def load_mesh_model(coarse, grid: int, tensors: Mapping[str, Tensor], source: str) -> MeshModel:
    """The modules a `dmtet` checkpoint describes, with its weights: its texture's hash grid
    and MLP as the coarse config `coarse` has them, its grid of `grid` cells."""
    box = tensors["box"].float()
    dmtet = DMTet(grid, box[0], box[1])
    material = Material(hash_config(coarse), coarse.mlp_hidden, coarse.bound_radius)
    background = Background(coarse.background_hidden)
    model = MeshModel(dmtet, material, background)
    named = parameters(model) | {f"background.{k}": p for k, p in background.named_parameters()}
    copy_weights(named, tensors, source, f"its lineage (grid {grid})")
    return model
