"""Stage configs: documented fields, presets, strict round trips through checkpoint lineage."""

import dataclasses
import json
from pathlib import Path

import click
import pytest

from m3d.errors import CheckpointError, InputError
from m3d.stages.config import (
    PRESETS,
    BatchConfig,
    CoarseConfig,
    EditConfig,
    EvalConfig,
    ExportConfig,
    ExtractConfig,
    PersonalizeConfig,
    Presets,
    RefineConfig,
    TurntableConfig,
    config_from_dict,
    config_to_dict,
    default_preset,
    field_docs,
    override,
    preset_config,
)

STAGES = [f.name for f in dataclasses.fields(Presets)]
COMMAND_SETTINGS = [TurntableConfig, EvalConfig, BatchConfig]  # configs outside the presets
CONFIG_CLASSES = [f.type for f in dataclasses.fields(Presets)] + COMMAND_SETTINGS
COMMANDS = {
    ("coarse",): (CoarseConfig,),
    ("extract",): (ExtractConfig,),
    ("refine",): (RefineConfig, ExtractConfig),
    ("edit",): (EditConfig,),
    ("personalize",): (PersonalizeConfig,),
    ("export",): (ExportConfig,),
    ("render",): (TurntableConfig,),
    ("eval",): (EvalConfig,),
    ("batch", "run"): (BatchConfig,),
}
"""Each command and the configs whose fields its options are."""


@pytest.mark.parametrize("cls", CONFIG_CLASSES, ids=lambda c: c.__name__)
def test_every_field_has_a_help_docstring(cls):
    docs = field_docs(cls)
    assert set(docs) == {f.name for f in dataclasses.fields(cls)}
    assert all(text.endswith(".") and len(text) > 10 for text in docs.values())


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("stage", STAGES)
def test_configs_round_trip_through_json(preset, stage):
    cfg = preset_config(preset, stage)
    assert dataclasses.is_dataclass(cfg) and type(cfg).__dataclass_params__.frozen
    recorded = json.loads(json.dumps(config_to_dict(cfg)))
    assert config_from_dict(type(cfg), recorded, "x.m3d") == cfg


def test_paper_preset_holds_the_paper_numbers():
    coarse, refine = PRESETS["paper"].coarse, PRESETS["paper"].refine
    assert (coarse.hash_levels, coarse.hash_log2_size, coarse.hash_features) == (16, 19, 4)
    assert (coarse.hash_min_resolution, coarse.hash_max_resolution, coarse.mlp_hidden) == (
        16,
        4096,
        32,
    )
    assert (coarse.occupancy_resolution, coarse.occupancy_init, coarse.occupancy_decay) == (
        256,
        20.0,
        0.6,
    )
    assert (coarse.iters, coarse.batch, coarse.resolution, coarse.lr) == (5000, 32, 64, 1e-2)
    assert (coarse.t_range, coarse.weighting, coarse.samples_per_ray) == (
        (0.02, 0.98),
        "uniform",
        1024,
    )
    assert (refine.iters, refine.batch, refine.resolution) == (3000, 32, 512)
    assert (refine.t_range, refine.weighting, refine.focal_range) == (
        (0.02, 0.5),
        "sigma2",
        (1.2, 1.8),
    )
    assert PRESETS["paper"].extract.grid == 128


def test_cpu_preset_is_the_same_method_scaled_down():
    paper, cpu = PRESETS["paper"], PRESETS["cpu"]
    for stage in STAGES:
        a, b = getattr(paper, stage), getattr(cpu, stage)
        for name in ("iters", "batch", "resolution", "grid"):
            if hasattr(a, name):
                assert getattr(b, name) <= getattr(a, name), (stage, name)
    assert cpu.coarse.t_range == paper.coarse.t_range and cpu.refine.t_range == paper.refine.t_range


def test_cpu_refine_frames_its_views_within_what_the_shipped_latent_prior_learned():
    from m3d.cli.io import read_checkpoint
    from m3d.priors.load import shipped_weights
    from training.recipes import FOCAL_BEFORE_CLOSEUPS

    shipped = read_checkpoint(str(shipped_weights("latent")))
    train = shipped.manifest.lineage[-1].config["train"]
    learned = tuple(train.get("focal_range", FOCAL_BEFORE_CLOSEUPS))
    # Close-ups the prior never saw drove plain colours off (docs/performance.md).
    low, high = PRESETS["cpu"].refine.focal_range
    assert learned[0] <= low < high <= learned[1], (learned, (low, high))
    assert PRESETS["paper"].refine.focal_range == (1.2, 1.8)  # the paper's close-ups


def test_stage_configs_are_their_camera_distributions():
    from m3d.render.cameras import CLOSEUP_CAMERAS, COARSE_CAMERAS, CameraDistribution

    names = [f.name for f in dataclasses.fields(CameraDistribution)]
    for cfg, expected in (
        (PRESETS["paper"].coarse, COARSE_CAMERAS),
        (RefineConfig(), CLOSEUP_CAMERAS),
    ):
        assert isinstance(cfg, CameraDistribution)
        assert {n: getattr(cfg, n) for n in names} == {n: getattr(expected, n) for n in names}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"frobnicate": 1}, "CoarseConfig has unknown key 'frobnicate'"),
        ({"iters": "many"}, "'iters' must be an integer, got 'many'"),
        ({"iters": True}, "'iters' must be an integer, got True"),
        ({"lr": float("nan")}, "'lr' must be a finite number"),
        ({"t_range": [0.1]}, "'t_range' must be a list of 2 numbers"),
    ],
)
def test_recorded_config_is_checked_strictly(change, message):
    recorded = {**config_to_dict(CoarseConfig()), **change}
    with pytest.raises(CheckpointError, match="^x.m3d: ") as caught:
        config_from_dict(CoarseConfig, recorded, "x.m3d")
    assert message in str(caught.value)


def test_a_recorded_config_missing_a_key_is_refused():
    recorded = config_to_dict(CoarseConfig())
    del recorded["lr"]
    with pytest.raises(CheckpointError, match="CoarseConfig has no key 'lr'"):
        config_from_dict(CoarseConfig, recorded, "x.m3d")


def test_override_replaces_given_values_only_and_checks_types():
    cfg = override(CoarseConfig(), {"iters": 10, "lr": 1, "batch": None, "t_range": [0.1, 0.5]})
    assert (cfg.iters, cfg.lr, cfg.batch, cfg.t_range) == (10, 1.0, 32, (0.1, 0.5))
    assert isinstance(cfg.lr, float)
    with pytest.raises(InputError, match="'iters' must be an integer, got 2.5"):
        override(CoarseConfig(), {"iters": 2.5})


def test_presets_by_name_and_device():
    assert default_preset("cuda") == "paper" and default_preset("cpu") == "cpu"
    with pytest.raises(InputError, match="unknown preset 'fast': choose one of paper, cpu"):
        preset_config("fast", "coarse")


def config_table(stage: str) -> str:
    """The table docs/configs.md shows for `stage`: every field, its preset values, its help."""
    from m3d.stages.config import field_docs

    paper, cpu = getattr(PRESETS["paper"], stage), getattr(PRESETS["cpu"], stage)
    docs = field_docs(type(paper))
    rows = ["| field | paper | cpu | meaning |", "| --- | --- | --- | --- |"]
    a, b = config_to_dict(paper), config_to_dict(cpu)
    for name in a:
        rows.append(f"| `{name}` | `{a[name]}` | `{b[name]}` | {' '.join(docs[name].split())} |")
    return "\n".join(rows)


def test_configs_page_shows_every_field_as_the_code_has_it():
    text = (Path(__file__).parents[1] / "docs" / "configs.md").read_text()
    for stage in STAGES:
        cls = type(getattr(PRESETS["paper"], stage)).__name__
        section = text.split(f"## `{stage}` ({cls})\n\n")[1]
        assert section.startswith(config_table(stage) + "\n"), stage


def test_configs_page_shows_the_command_settings_outside_the_presets():
    text = (Path(__file__).parents[1] / "docs" / "configs.md").read_text()
    for cls in COMMAND_SETTINGS:
        section = text.split(f"## {cls.__name__}\n\n")[1]
        rows = ["| field | default | meaning |", "| --- | --- | --- |"]
        docs = field_docs(cls)
        for name, value in config_to_dict(cls()).items():
            rows.append(f"| `{name}` | `{value}` | {' '.join(docs[name].split())} |")
        assert section.startswith("\n".join(rows) + "\n"), cls.__name__


@pytest.mark.parametrize("path", list(COMMANDS), ids=" ".join)
def test_every_option_named_after_a_config_field_is_that_field_with_its_help(path):
    from m3d.cli.main import cli
    from m3d.cli.options import option_help

    command = cli
    for name in path:
        command = command.commands[name]
    classes, checked = COMMANDS[path], 0
    for param in command.params:
        cls = next((c for c in classes if param.name in field_docs(c)), None)
        if cls is None or not isinstance(param, click.Option):
            continue
        assert param.help == option_help(cls, param.name), param.name
        assert " ".join(field_docs(cls)[param.name].split()) in param.help
        assert param.opts[0] == "--" + param.name.replace("_", "-")
        checked += 1
    assert checked >= 2, path


def test_an_option_help_shows_the_defaults_of_each_preset_or_of_its_config():
    from m3d.cli.options import option_help

    assert option_help(CoarseConfig, "iters").endswith("[default: 5000 (paper), 400 (cpu)]")
    assert option_help(CoarseConfig, "lr").endswith("[default: 0.01]")
    assert option_help(TurntableConfig, "size").endswith("[default: 256]")
    assert "[default: 8 for .png" in option_help(TurntableConfig, "views")


def test_resolved_config_travels_in_a_checkpoint_lineage():
    from builders import tiny_tensors

    from m3d.formats.checkpoint import Checkpoint, checkpoint_from_bytes, checkpoint_to_bytes
    from m3d.formats.manifest import Manifest, StageRecord

    cfg = override(PRESETS["cpu"].coarse, {"iters": 7, "t_range": (0.1, 0.9)})
    record = StageRecord(stage="coarse", config=config_to_dict(cfg), iterations=7, seconds=1.5)
    written = Checkpoint(Manifest(kind="field", lineage=(record,)), tiny_tensors("field"))
    loaded = checkpoint_from_bytes(checkpoint_to_bytes(written), "x.m3d")
    (entry,) = loaded.manifest.lineage
    assert config_from_dict(CoarseConfig, entry.config, "x.m3d") == cfg


def test_variable_length_tuples_round_trip_and_are_checked():
    from m3d.priors.builtin.model import LatentConfig

    cfg = LatentConfig(latent_mean=(0.5, -1.0, 2.0), latent_std=(1.0, 2.0, 3.0))
    assert config_from_dict(LatentConfig, config_to_dict(cfg), "x") == cfg
    recorded = {**config_to_dict(cfg), "latent_std": [1.0, "wide"]}
    with pytest.raises(CheckpointError, match="'latent_std' must be a finite number, got 'wide'"):
        config_from_dict(LatentConfig, recorded, "x")
    with pytest.raises(CheckpointError, match="'latent_mean' must be a list of numbers"):
        config_from_dict(LatentConfig, {**config_to_dict(cfg), "latent_mean": 0.5}, "x")
