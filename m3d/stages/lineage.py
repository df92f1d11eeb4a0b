"""The stage records of a checkpoint's lineage, checked before anything is built from them, and
read back (`stage_config`).

Each record of a stage m3d knows carries that stage's resolved config; `check_lineage` reads each
back with `config_from_dict`, so a config that names unknown keys, wrong types or sizes out of
bounds (a hash grid of 2^40 entries) is refused in one line before any memory is allocated, by
every command, `m3d info` included.
"""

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


def check_lineage(manifest: Manifest, source: str) -> Manifest:
    """`manifest` itself, once every stage record's config is a valid config of its stage."""
    for record in manifest.lineage:
        if record.stage in STAGE_CONFIGS:
            config_from_dict(STAGE_CONFIGS[record.stage], record.config, source)
    return manifest


def stage_config(manifest: Manifest, stage: str, cls: type, source: str):
    """The config of the last `stage` record of a lineage."""
    record = next((r for r in reversed(manifest.lineage) if r.stage == stage), None)
    if record is None:
        raise CheckpointError(f"{source}: its lineage has no {stage} stage; was it written by m3d?")
    return config_from_dict(cls, record.config, source)
