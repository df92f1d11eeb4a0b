"""The JSON manifest carried by every checkpoint (schema version 1).

Stored in the safetensors metadata under ``"m3d.manifest"`` as JSON with sorted keys. Every key is
documented in docs/checkpoint-format.md; `manifest_from_json` checks each one and names the first
that is wrong.
"""

import json
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from m3d import __version__
from m3d.errors import CheckpointError, NotACheckpointError
from m3d.formats import json_text

SEEDS = range(-(2**63), 2**63)  # a seed is a 64-bit integer, as torch's generators take
COUNTS = range(0, 2**63)  # iterations and optimizer steps
FORMAT_NAME = "m3d-checkpoint"
SCHEMA_VERSION = 1
METADATA_KEY = "m3d.manifest"
KINDS = ("field", "dmtet", "prior")


@dataclass(frozen=True)
class PriorRef:
    """The prior a checkpoint was made with: its id (e.g. ``builtin:pixel``) and weights hash."""

    id: str
    sha256: str | None = None


@dataclass(frozen=True)
class StageRecord:
    """One stage run in a checkpoint's lineage, with the resolved config it ran with."""

    stage: str
    config: dict[str, Any]
    iterations: int = 0
    seconds: float = 0.0
    m3d_version: str = __version__


@dataclass(frozen=True)
class OptimizerState:
    """Optimizer settings and step, for resuming; its tensors are stored under ``optim.``."""

    name: str
    step: int
    param_groups: list[dict[str, Any]]
    params: list[str]


@dataclass(frozen=True)
class Manifest:
    """Everything about a checkpoint that is not a tensor."""

    kind: str
    prompt: str = ""
    negative_prompt: str = ""
    prior: PriorRef | None = None
    seed: int | None = None
    lineage: tuple[StageRecord, ...] = ()
    optimizer: OptimizerState | None = None
    created: str = field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))
    m3d_version: str = __version__
    schema_version: int = SCHEMA_VERSION
    format: str = FORMAT_NAME


def manifest_to_json(manifest: Manifest) -> str:
    """Serialize with sorted keys, so equal manifests give equal bytes."""
    return json.dumps(manifest_to_dict(manifest), sort_keys=True, allow_nan=False)


def manifest_to_dict(manifest: Manifest) -> dict[str, Any]:
    data = {name: getattr(manifest, name) for name in Manifest.__dataclass_fields__}
    data["prior"] = vars(manifest.prior) if manifest.prior else None
    data["lineage"] = [vars(record) for record in manifest.lineage]
    data["optimizer"] = vars(manifest.optimizer) if manifest.optimizer else None
    return data


def manifest_from_json(text: str, source: str) -> Manifest:
    """Parse and check a manifest; raise CheckpointError naming `source` and the bad key."""
    try:
        data = json_text.loads(text)  # NaN and Infinity refused: they are not JSON
    except json_text.TooDeep:
        raise CheckpointError(
            f"{source}: damaged: its m3d manifest nests deeper than {json_text.MAX_DEPTH} levels"
        ) from None
    except json.JSONDecodeError:
        raise CheckpointError(f"{source}: damaged: its m3d manifest is not valid JSON") from None
    check = _Checker(source)
    check.kind(data, dict, "manifest")
    if data.get("format") != FORMAT_NAME:
        raise NotACheckpointError(
            f"{source}: not an m3d checkpoint (manifest format is {data.get('format')!r})"
        )
    version = check.key(data, "schema_version", int)
    if version > SCHEMA_VERSION:
        raise CheckpointError(
            f"{source}: written by a newer m3d ({data.get('m3d_version', '?')}, schema version "
            f"{version}); this m3d {__version__} reads schema version {SCHEMA_VERSION}: upgrade m3d"
        )
    if version < 1:
        raise CheckpointError(f"{source}: damaged: invalid schema_version {version}")
    kind = check.key(data, "kind", str)
    if kind not in KINDS:
        raise CheckpointError(
            f"{source}: unknown checkpoint kind {kind!r} (known: {', '.join(KINDS)})"
        )
    prior = check.optional(data, "prior", dict)
    optimizer = check.optional(data, "optimizer", dict)
    return Manifest(
        kind=kind,
        prompt=check.key(data, "prompt", str),
        negative_prompt=check.key(data, "negative_prompt", str),
        prior=_prior(prior, check) if prior is not None else None,
        seed=check.within(check.optional(data, "seed", int), SEEDS, "seed"),
        lineage=tuple(_record(r, i, check) for i, r in enumerate(check.key(data, "lineage", list))),
        optimizer=_optimizer(optimizer, check) if optimizer is not None else None,
        created=check.key(data, "created", str),
        m3d_version=check.key(data, "m3d_version", str),
        schema_version=version,
    )


def _prior(data: dict, check: "_Checker") -> PriorRef:
    return PriorRef(
        id=check.key(data, "id", str, "prior"), sha256=check.optional(data, "sha256", str, "prior")
    )


def _record(data: object, index: int, check: "_Checker") -> StageRecord:
    where = f"lineage[{index}]"
    check.kind(data, dict, where)
    return StageRecord(
        stage=check.key(data, "stage", str, where),
        config=check.key(data, "config", dict, where),
        iterations=check.within(
            check.key(data, "iterations", int, where), COUNTS, f"{where}.iterations"
        ),
        seconds=float(check.key(data, "seconds", (int, float), where)),
        m3d_version=check.key(data, "m3d_version", str, where),
    )


def _optimizer(data: dict, check: "_Checker") -> OptimizerState:
    params = check.key(data, "params", list, "optimizer")
    groups = check.key(data, "param_groups", list, "optimizer")
    if not all(isinstance(p, str) for p in params) or not all(isinstance(g, dict) for g in groups):
        raise CheckpointError(f"{check.source}: damaged: manifest key 'optimizer' is malformed")
    return OptimizerState(
        name=check.key(data, "name", str, "optimizer"),
        step=check.within(check.key(data, "step", int, "optimizer"), COUNTS, "optimizer.step"),
        param_groups=groups,
        params=params,
    )


@dataclass(frozen=True)
class _Checker:
    source: str

    def kind(self, value: object, expected: type | tuple, where: str) -> None:
        # bool is an int in Python; a manifest integer must not be true/false.
        if not isinstance(value, expected) or (isinstance(value, bool) and expected is not bool):
            names = getattr(expected, "__name__", None) or " or ".join(t.__name__ for t in expected)
            raise CheckpointError(
                f"{self.source}: damaged: manifest {where} must be "
                f"{_JSON_NAMES.get(names, names)}, got {json.dumps(value)[:60]}"
            )

    def key(self, data: dict, name: str, expected: type | tuple, where: str = "") -> Any:
        path = f"{where}.{name}" if where else name
        if name not in data:
            raise CheckpointError(f"{self.source}: damaged: manifest has no key '{path}'")
        self.kind(data[name], expected, f"key '{path}'")
        return data[name]

    def optional(self, data: dict, name: str, expected: type, where: str = "") -> Any:
        return None if data.get(name) is None else self.key(data, name, expected, where)

    def within(self, value: int | None, allowed: range, path: str) -> int | None:
        if value is not None and value not in allowed:
            raise CheckpointError(
                f"{self.source}: damaged: manifest key '{path}' is {value}, outside "
                f"{allowed.start} to {allowed.stop - 1}"
            )
        return value


_JSON_NAMES = {
    "str": "a string",
    "int": "an integer",
    "dict": "an object",
    "list": "a list",
    "int or float": "a number",
}
