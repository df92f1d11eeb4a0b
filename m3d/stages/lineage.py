"""The stage records of a checkpoint's lineage, checked before anything is built from them, and
read back (`stage_config`).

Each record of a stage m3d knows carries that stage's resolved config; `check_lineage` reads each
back with `config_from_dict`, so a config that names unknown keys, wrong types or sizes out of
bounds (a hash grid of 2^40 entries) is refused in one line before any memory is allocated, by
every command, `m3d info` included; so is a field or dmtet without the records its tensors'
sizes come from, or with tensors of other sizes than those records give.
"""

from collections.abc import Mapping

from m3d.errors import CheckpointError
from m3d.formats.configs import config_from_dict
from m3d.formats.manifest import Manifest
from m3d.stages.config import CoarseConfig, EditConfig, ExtractConfig, RefineConfig

STAGE_CONFIGS = {
    "coarse": CoarseConfig,
    "edit": EditConfig,
    "extract": ExtractConfig,
    "refine": RefineConfig,
}


NEEDED = {"field": ("coarse",), "dmtet": ("coarse", "extract")}  # the records a kind is built from


def check_lineage(
    manifest: Manifest, source: str, sizes: Mapping[str, int] | None = None
) -> Manifest:
    """`manifest` itself, once every stage record's config is a valid config of its stage, the
    records its kind is built from are there (a field's coarse record, a dmtet's coarse and
    extract records) and, given `sizes` (tensor name: how many values it holds), every tensor
    has the size those records ask for: a file the stages would refuse is refused by every
    command that reads it, `m3d info` included."""
    for record in manifest.lineage:
        if record.stage in STAGE_CONFIGS:
            config_from_dict(STAGE_CONFIGS[record.stage], record.config, source)
    stages = {record.stage for record in manifest.lineage}
    for stage in NEEDED.get(manifest.kind, ()):
        if stage not in stages:
            raise CheckpointError(
                f"{source}: a {manifest.kind} checkpoint whose lineage has no {stage} record "
                "(the configs that give its tensors' sizes); was it written by m3d?"
            )
    if sizes is not None and manifest.kind in NEEDED:
        _check_sizes(manifest, sizes, source)
    return manifest


def check_checkpoint(checkpoint, source: str):
    """`checkpoint` itself, once its lineage and its tensors' sizes pass `check_lineage`."""
    sizes = {name: tensor.numel() for name, tensor in checkpoint.tensors.items()}
    check_lineage(checkpoint.manifest, source, sizes)
    return checkpoint


def stage_config(manifest: Manifest, stage: str, cls: type, source: str):
    """The config of the last `stage` record of a lineage."""
    record = next((r for r in reversed(manifest.lineage) if r.stage == stage), None)
    if record is None:
        raise CheckpointError(f"{source}: its lineage has no {stage} stage; was it written by m3d?")
    return config_from_dict(cls, record.config, source)


def _check_sizes(manifest: Manifest, sizes: Mapping[str, int], source: str) -> None:
    from m3d.fields.sizes import field_sizes, mesh_sizes

    coarse = _last_config(manifest, "coarse", source)
    if manifest.kind == "field":
        expected, by = field_sizes(coarse), "its coarse config"
    else:
        grid = _last_config(manifest, "extract", source).grid
        expected = mesh_sizes(coarse, grid)
        by = f"its coarse and extract configs (grid {grid})"
    for name, size in sorted(expected.items()):
        if name in sizes and sizes[name] != size:
            raise CheckpointError(
                f"{source}: tensor '{name}' has {sizes[name]} values but {by} asks for {size}; "
                "the file is damaged"
            )


def _last_config(manifest: Manifest, stage: str, source: str):
    return stage_config(manifest, stage, STAGE_CONFIGS[stage], source)
