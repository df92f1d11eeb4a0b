"""Optimizer state in a checkpoint: tensors under ``optim.<param>.<key>``, settings in the manifest.

torch's `state_dict` numbers parameters by position; a checkpoint names them instead, so a resumed
run checks that it optimizes the same parameters and fails clearly when it does not.
"""

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from m3d.errors import CheckpointError
from m3d.formats.manifest import OptimizerState

if TYPE_CHECKING:
    import torch

PREFIX = "optim."
_NUMBER_SETTINGS = ("lr", "eps", "weight_decay", "momentum", "dampening", "initial_lr")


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
    strays = [n for g in record.param_groups for n in g["params"] if n not in index]
    if strays:
        raise CheckpointError(f"{source}: its optimizer groups name no parameter '{strays[0]}'")
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith(PREFIX):
            name, _, field = key[len(PREFIX) :].rpartition(".")
            if name not in index:
                raise CheckpointError(f"{source}: optimizer tensor '{key}' names no parameter")
            if field != "step" and tuple(value.shape) != tuple(params[name].shape):
                raise CheckpointError(
                    f"{source}: optimizer tensor '{key}' has shape {list(value.shape)} but this "
                    f"run's '{name}' has shape {list(params[name].shape)}"
                )
            state.setdefault(index[name], {})[field] = value
    groups = [
        {
            **{k: tuple(v) if isinstance(v, list) else v for k, v in g.items() if k != "params"},
            "params": [index[n] for n in g["params"]],
        }
        for g in record.param_groups
    ]
    if [len(g["params"]) for g in groups] != [len(g["params"]) for g in optimizer.param_groups]:
        raise CheckpointError(
            f"{source}: its optimizer groups its parameters differently from this run; "
            "resume with the same settings that wrote it"
        )
    try:
        optimizer.load_state_dict({"state": state, "param_groups": groups})
    except (ValueError, TypeError, KeyError, RuntimeError) as error:
        raise CheckpointError(f"{source}: its optimizer state does not load ({error})") from None


def check_optimizer(
    record: OptimizerState | None,
    entries: Mapping[str, tuple[str, tuple[int, ...]]],
    source: str,
) -> None:
    """Check an optimizer record and its ``optim.*`` tensors (name -> (dtype, shape)) against the
    parameters it claims: each a tensor of the checkpoint, listed once in the groups, with
    numeric settings, and each moment shaped like its parameter."""
    where = f"{source}: damaged optimizer state"
    names = sorted(n for n in entries if n.startswith(PREFIX))
    if record is None:
        if names:
            raise CheckpointError(f"{where}: tensor '{names[0]}' but no manifest 'optimizer'")
        return
    params = record.params
    for name in params:
        if name.startswith(PREFIX) or name not in entries:
            raise CheckpointError(f"{where}: it optimizes '{name}', which is not a tensor here")
    grouped = []
    for index, group in enumerate(record.param_groups):
        members = group.get("params")
        if not isinstance(members, list) or not all(isinstance(n, str) for n in members):
            raise CheckpointError(f"{where}: param_groups[{index}] has no list of 'params'")
        grouped += members
        for key, value in group.items():
            problem = _setting_problem(key, value)
            if problem:
                raise CheckpointError(
                    f"{where}: param_groups[{index}].{key} must be {problem}, "
                    f"got {_json_text(value)}"
                )
    if sorted(grouped) != sorted(params) or len(set(params)) != len(params):
        raise CheckpointError(f"{where}: its param_groups do not list each parameter once")
    if record.step < 0:
        raise CheckpointError(f"{where}: its step is negative ({record.step})")
    for name in names:
        param, _, key = name[len(PREFIX) :].rpartition(".")
        if param not in params:
            raise CheckpointError(f"{where}: tensor '{name}' is for no parameter it optimizes")
        shape, like = entries[name][1], entries[param][1]
        if key == "step" and shape not in ((), (1,)):
            raise CheckpointError(f"{where}: tensor '{name}' has shape {list(shape)}, not []")
        # A parameter may be stored flattened (a hash grid's levels): its size must agree.
        if key != "step" and math.prod(shape) != math.prod(like):
            raise CheckpointError(
                f"{where}: tensor '{name}' has shape {list(shape)}, which does not fit "
                f"'{param}' {list(like)}"
            )


def _setting_problem(key: str, value: Any) -> str | None:
    """What a group setting (``lr``, ``betas``, ...) must be, if `value` is not that."""
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if key == "params":
        return None
    if key in _NUMBER_SETTINGS:
        return None if number and math.isfinite(value) and value >= 0 else "a number >= 0"
    if key == "betas":
        ok = isinstance(value, list) and len(value) == 2
        ok = ok and all(_setting_problem("lr", b) is None and b < 1 for b in value)
        return None if ok else "a list of two numbers in [0, 1)"
    if value is None or isinstance(value, bool) or (number and math.isfinite(value)):
        return None
    if isinstance(value, list) and all(_setting_problem(key, v) is None for v in value):
        return None
    return "a number, true, false or null"


def _json_text(value: Any, limit: int = 40) -> str:
    """`value` as JSON, cut to `limit` characters."""
    import json

    text = json.dumps(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _jsonable(values: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for key, value in values.items():
        if isinstance(value, tuple):
            value = list(value)
        if hasattr(value, "item"):  # a 0-d tensor setting such as a tensor learning rate
            value = value.item()
        out[key] = value
    return out
