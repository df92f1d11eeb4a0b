"""Optimizer state in a checkpoint: tensors under ``optim.<param>.<key>``, settings in the manifest.

torch's `state_dict` numbers parameters by position; a checkpoint names them instead, so a resumed
run checks that it optimizes the same parameters and fails clearly when it does not.
"""

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from m3d.errors import CheckpointError
from m3d.formats.manifest import OptimizerState

if TYPE_CHECKING:
    import torch

PREFIX = "optim."


def pack_optimizer(
    optimizer: "torch.optim.Optimizer", params: Mapping[str, "torch.Tensor"]
) -> tuple[OptimizerState, dict[str, "torch.Tensor"]]:
    """Split an optimizer's state into a manifest record and named tensors."""
    names_by_id = {id(p): name for name, p in params.items()}
    order = [names_by_id[id(p)] for group in optimizer.param_groups for p in group["params"]]
    state = optimizer.state_dict()
    tensors = {
        f"{PREFIX}{order[index]}.{key}": value.detach().cpu().clone()
        for index, per_param in state["state"].items()
        for key, value in per_param.items()
    }
    groups = [
        {
            **_jsonable({k: v for k, v in g.items() if k != "params"}),
            "params": [order[i] for i in g["params"]],
        }
        for g in state["param_groups"]
    ]
    step = max((int(s.get("step", 0)) for s in state["state"].values()), default=0)
    record = OptimizerState(
        name=type(optimizer).__name__, step=step, param_groups=groups, params=order
    )
    return record, tensors


def unpack_optimizer(
    optimizer: "torch.optim.Optimizer",
    params: Mapping[str, "torch.Tensor"],
    record: OptimizerState,
    tensors: Mapping[str, "torch.Tensor"],
    source: str,
) -> None:
    """Load a packed state into `optimizer`, whose parameters are `params` (same names)."""
    if record.name != type(optimizer).__name__:
        raise CheckpointError(
            f"{source}: holds {record.name} state but this run uses {type(optimizer).__name__}"
        )
    if sorted(record.params) != sorted(params):
        extra = sorted(set(record.params) ^ set(params))
        raise CheckpointError(
            f"{source}: its optimizer state does not match this run's parameters (differ: "
            f"{', '.join(extra[:5])}); resume with the same settings that wrote it"
        )
    names_by_id = {id(p): name for name, p in params.items()}
    order = [names_by_id[id(p)] for group in optimizer.param_groups for p in group["params"]]
    index = {name: i for i, name in enumerate(order)}
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith(PREFIX):
            name, _, field = key[len(PREFIX) :].rpartition(".")
            if name not in index:
                raise CheckpointError(f"{source}: optimizer tensor '{key}' names no parameter")
            state.setdefault(index[name], {})[field] = value
    groups = [
        {
            **{k: tuple(v) if isinstance(v, list) else v for k, v in g.items() if k != "params"},
            "params": [index[n] for n in g["params"]],
        }
        for g in record.param_groups
    ]
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def _jsonable(values: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for key, value in values.items():
        if isinstance(value, tuple):
            value = list(value)
        if hasattr(value, "item"):  # a 0-d tensor setting such as a tensor learning rate
            value = value.item()
        out[key] = value
    return out
