"""A training run: a recipe, its optimizer, the moving average of its weights and where it stands.

`train` runs it through the loop every resumable run of m3d uses (m3d.stages.loop): step k draws
from a generator seeded by (seed, k), `on_save` is called every `save_every` steps and once more on
Ctrl-C or SIGTERM. `to_checkpoint` and `from_checkpoint` write and read the `prior` checkpoint that
keeps it (weights, optimizer state, moving average, the recipe's config and the step reached), so
that a resumed run ends with exactly the weights of an uninterrupted one.
"""

import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from m3d.errors import CheckpointError
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.manifest import Manifest, StageRecord
from m3d.formats.optim import pack_optimizer, unpack_optimizer
from m3d.priors.builtin.model import (
    BRANCHES,
    LATENT_RECIPE,
    PIXEL_RECIPE,
    VAE_RECIPE,
    load_builtin_prior,
    load_weights,
    old_reference,
    with_branches,
)
from m3d.priors.builtin.reference import ReferenceEncoder
from m3d.priors.builtin.vae import VAE, VAEConfig
from m3d.stages.config import config_from_dict, config_to_dict
from m3d.stages.loop import iterate
from m3d.stages.progress import Progress
from training.recipes import (
    FOCAL_BEFORE_CLOSEUPS,
    LatentRecipe,
    LatentTrainConfig,
    PixelRecipe,
    Recipe,
    TrainConfig,
    VAERecipe,
    VAETrainConfig,
    latent_config_around,
)

log = logging.getLogger("m3d.training")


@dataclass
class TrainingRun:
    """What a training run holds between steps (and its checkpoint keeps)."""

    recipe: Recipe
    optimizer: torch.optim.Optimizer
    ema: dict[str, Tensor] | None = None
    """Moving average of the trained weights, by checkpoint name (None: the recipe keeps none)."""
    earlier: tuple[StageRecord, ...] = field(default=())
    """The lineage the output inherits (a latent prior: the record of its autoencoder)."""
    iteration: int = 0
    """Steps taken."""
    seconds: float = 0.0
    """Time spent on them, over every session of the run."""

    @property
    def seed(self) -> int:
        return self.recipe.cfg.seed

    def checkpoint(self) -> Checkpoint:
        return to_checkpoint(
            self.recipe, self.optimizer, self.iteration, self.seconds, self.earlier, ema=self.ema
        )


def start(recipe: Recipe, earlier: tuple[StageRecord, ...] = ()) -> TrainingRun:
    """A fresh run of `recipe`: Adam at the recipe's rate, averaging from its initial weights."""
    return TrainingRun(recipe, optimizer_for(recipe), moving_average(recipe), earlier)


def optimizer_for(recipe: Recipe) -> torch.optim.Optimizer:
    """Adam over the recipe's parameters at its rate; where its config scales the rate of a
    prior's added branches (camera, reference: `branch_lr_scale`), those in a second group."""
    params = named_parameters(recipe)
    scale = 1.0 if isinstance(recipe, VAERecipe) else recipe.cfg.branch_lr_scale
    if scale == 1.0:
        return torch.optim.Adam(params.values(), lr=recipe.cfg.lr)
    branch = [p for name, p in params.items() if is_branch(name)]
    base = [p for name, p in params.items() if not is_branch(name)]
    groups = [{"params": base}] + (
        [{"params": branch, "lr": recipe.cfg.lr * scale}] if branch else []
    )
    return torch.optim.Adam(groups, lr=recipe.cfg.lr)


def is_branch(name: str) -> bool:
    """Whether a trained parameter (checkpoint name) belongs to a branch added to a prior."""
    module, _, rest = name.partition(".")
    return module == "reference_encoder" or (module == "denoiser" and rest.startswith(BRANCHES))


def train(
    run: TrainingRun,
    progress: Progress | None = None,
    *,
    stop: int | None = None,
    on_save: Callable[[TrainingRun], None] | None = None,
    save_every: int = 0,
    save_seconds: float = 0.0,
) -> TrainingRun:
    """Take steps until `stop` (default: the recipe's `steps`), updating the moving average;
    saved as m3d.stages.loop.iterate says."""
    recipe, optimizer = run.recipe, run.optimizer
    params = named_parameters(recipe)

    def step(k: int, generator: torch.Generator) -> dict[str, float]:
        loss, metrics = recipe.loss(generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if run.ema is not None:
            with torch.no_grad():
                for name, average in run.ema.items():
                    average.lerp_(params[name].detach(), 1 - recipe.ema_decay)
        return {"loss": loss.item(), **metrics}

    return iterate(
        run,
        recipe.cfg.steps,
        step,
        progress,
        stop=stop,
        on_save=on_save,
        save_every=save_every,
        save_seconds=save_seconds,
    )


def named_parameters(recipe: Recipe) -> dict[str, torch.nn.Parameter]:
    """The parameters a recipe trains, by checkpoint name."""
    return {
        f"{name}.{key}": p
        for name, module in recipe.modules.items()
        for key, p in module.named_parameters()
    }


def moving_average(recipe: Recipe, stored: dict[str, Tensor] | None = None):
    """The recipe's moving average of its trained weights (checkpoint names): `stored` (from a
    checkpoint) where given, else the current weights; None when its config keeps none."""
    if not recipe.ema_decay:
        return None
    params = named_parameters(recipe)
    if stored and all(f"ema.{name}" in stored for name in params):
        return {name: stored[f"ema.{name}"].float().clone() for name in params}
    return {name: p.detach().clone() for name, p in params.items()}


def to_checkpoint(
    recipe: Recipe,
    optimizer: torch.optim.Optimizer,
    step: int,
    seconds: float,
    earlier: tuple[StageRecord, ...] = (),
    *,
    ema: dict[str, Tensor] | None = None,
) -> Checkpoint:
    """The `prior` checkpoint of a recipe at `step`: its weights (a latent prior's frozen VAE
    too), optimizer state, moving average (`ema.*`, where given) and configs."""
    record, optim_tensors = pack_optimizer(optimizer, named_parameters(recipe))
    config = {k: config_to_dict(v) for k, v in recipe.config().items()}
    config |= {
        "train": config_to_dict(recipe.cfg),
        "step": step,
    }  # earlier versions resume from "step"
    manifest = Manifest(
        kind="prior",
        seed=recipe.cfg.seed,
        optimizer=record,
        lineage=(*earlier, StageRecord(recipe.name, config, iterations=step, seconds=seconds)),
    )
    stored = {
        f"{name}.{key}": value.detach()
        for name, module in recipe.stored().items()
        for key, value in module.state_dict().items()
    }
    averaged = {f"ema.{k}": v.clone() for k, v in (ema or {}).items()}
    return Checkpoint(manifest, stored | averaged | optim_tensors)


def from_checkpoint(
    checkpoint: Checkpoint,
    source: str,
    progress=None,
    *,
    steps: int | None = None,
    focal_range: tuple[float, float] | None = None,
    pool_cache=None,
    pool_maker=None,
) -> TrainingRun:
    """The run a checkpoint keeps, its modules in training mode. `steps` replaces the recipe's
    total, `focal_range` a latent recipe's cameras from here on (fine-tuning on new views),
    `pool_cache` is the folder that keeps rendered pools between runs (`progress` reports the
    rendering of a pool), `pool_maker` renders a latent recipe's pool (LatentRecipe)."""
    record = checkpoint.manifest.lineage[-1] if checkpoint.manifest.lineage else None
    stage = record.stage if record is not None else None
    if stage not in (PIXEL_RECIPE, VAE_RECIPE, LATENT_RECIPE):
        raise CheckpointError(f"{source}: not a file written by a builtin training recipe")
    if stage != VAE_RECIPE:
        checkpoint = renewed_reference(checkpoint, source)
        record = checkpoint.manifest.lineage[-1]
    recorded = dict(recorded_config(record, "train", source))
    if steps is not None:
        recorded["steps"] = steps
    if stage == PIXEL_RECIPE:
        recorded.setdefault("mix", "captions")  # files from before the mix was a choice
        cfg = config_from_dict(TrainConfig, recorded, source)
        recipe = PixelRecipe(load_builtin_prior(checkpoint, source), cfg)
    elif stage == VAE_RECIPE:
        cfg = config_from_dict(VAETrainConfig, recorded, source)
        recipe = VAERecipe(
            autoencoder(record, checkpoint.tensors, source), cfg, progress, pool_cache
        )
    else:
        if "focal_range" not in recorded:
            recorded = from_before_closeups(recorded, source)
        if focal_range is not None:
            recorded["focal_range"] = list(focal_range)
        cfg = config_from_dict(LatentTrainConfig, recorded, source)
        prior = load_builtin_prior(checkpoint, source)
        prior.vae.requires_grad_(False)
        recipe = LatentRecipe(prior, cfg, progress, pool_cache, pool_maker)
    for name, module in recipe.modules.items():  # the last weights, not their moving average
        load_weights(module, name, checkpoint.tensors, source)
        module.requires_grad_(True).train()
    params = named_parameters(recipe)
    optimizer = optimizer_for(recipe)
    unpack_optimizer(optimizer, params, checkpoint.manifest.optimizer, checkpoint.tensors, source)
    return TrainingRun(
        recipe,
        optimizer,
        moving_average(recipe, checkpoint.tensors),
        checkpoint.manifest.lineage[:-1],
        record.iterations,
        record.seconds,
    )


def renewed_reference(checkpoint: Checkpoint, source: str) -> Checkpoint:
    """A prior training file as it resumes: where its image conditioning is of the layout
    before `reference_as_prompt` (attention layers of its own), those layers, their moving
    average and optimizer state dropped and a fresh reference encoder of today's layout in
    their place (trained from the next step, fresh in Adam, in the old one's group); any other
    file as it is."""
    record = checkpoint.manifest.lineage[-1]
    prior = recorded_config(record, "prior", source)
    if not prior.get("reference") or prior.get("reference_as_prompt", False):
        return checkpoint
    log.info(
        "%s: its reference layers are of an older layout: a fresh encoder replaces them", source
    )
    tensors = {k: v for k, v in checkpoint.tensors.items() if not old_reference(k)}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        fresh = ReferenceEncoder(prior["text_width"]).state_dict()
    names = [f"reference_encoder.{k}" for k in fresh]
    tensors |= {f"reference_encoder.{k}": v for k, v in fresh.items()}
    if any(k.startswith("ema.") for k in tensors):
        tensors |= {f"ema.reference_encoder.{k}": v.clone() for k, v in fresh.items()}
    manifest = checkpoint.manifest
    optimizer = manifest.optimizer
    if optimizer is not None:
        groups = [
            {**g, "params": [n for n in g["params"] if not old_reference(n)]}
            for g in optimizer.param_groups
        ]
        old_groups = [
            i
            for i, g in enumerate(optimizer.param_groups)
            if len(g["params"]) > len(groups[i]["params"])
        ]
        home = old_groups[0] if old_groups else len(groups) - 1
        groups[home]["params"] = groups[home]["params"] + names
        kept = [n for n in optimizer.params if not old_reference(n)]
        optimizer = replace(optimizer, param_groups=groups, params=kept + names)
    config = record.config | {"prior": prior | {"reference_as_prompt": True}}
    lineage = (*manifest.lineage[:-1], replace(record, config=config))
    return Checkpoint(replace(manifest, lineage=lineage, optimizer=optimizer), tensors)


def grown(
    run: TrainingRun, camera: bool, reference: bool, branch_lr_scale: float | None = None
) -> TrainingRun:
    """`run` continued by a prior with a camera branch and/or reference conditioning added (a
    pixel recipe's; m3d.priors.builtin.model.with_branches), and with its branches' rate
    scaled by `branch_lr_scale` where given (any prior recipe): its weights and their moving
    average carry over, Adam keeps the state of every parameter it had, and the new layers
    start at zero, fresh in the optimizer and in the average."""
    recipe = run.recipe
    cfg = recipe.cfg
    if branch_lr_scale is not None:
        cfg = replace(cfg, branch_lr_scale=branch_lr_scale)
    prior = recipe.prior
    if (camera and not prior.camera_aware) or (reference and not prior.image_conditioned):
        if not isinstance(recipe, PixelRecipe):
            raise CheckpointError(f"{recipe.name}: only a pixel run grows branches as it goes")
        prior = with_branches(prior, camera, reference)
        for module in prior.modules().values():
            module.requires_grad_(True).train()
        larger = PixelRecipe(prior, cfg)
    else:  # the same modules, regrouped
        larger, recipe.cfg = recipe, cfg
    before, after = named_parameters(run.recipe), named_parameters(larger)
    optimizer = optimizer_for(larger)
    for name, p in before.items():
        if p in run.optimizer.state:
            optimizer.state[after[name]] = {k: v.clone() for k, v in run.optimizer.state[p].items()}
    ema = None
    if run.ema is not None:
        ema = {name: run.ema.get(name, p.detach()).clone() for name, p in after.items()}
    return TrainingRun(larger, optimizer, ema, run.earlier, run.iteration, run.seconds)


def recorded_config(record: StageRecord, key: str, source: str) -> dict:
    """The config `key` of a training recipe's record; a CheckpointError when it has none."""
    value = record.config.get(key)
    if not isinstance(value, dict):
        raise CheckpointError(f"{source}: damaged: its {record.stage} record has no '{key}' config")
    return value


def autoencoder(record: StageRecord, tensors: dict[str, Tensor], source: str) -> VAE:
    """The autoencoder a `train vae` record describes, with its weights from `tensors`; refused
    (CheckpointError) when no latent prior could be built around it."""
    config = config_from_dict(VAEConfig, recorded_config(record, "vae", source), source)
    if problems := latent_config_around(config).problems():  # torch would fail building it
        raise CheckpointError(
            f"{source}: {'; '.join(problems)}; its vae config builds no autoencoder "
            "(give a file written by `python -m training vae`)"
        )
    vae = VAE(config)
    load_weights(vae, "vae", tensors, source)
    return vae


def from_before_closeups(recorded: dict, source: str) -> dict:
    """A latent recipe's config recorded before it kept `focal_range` (its pool then used the
    coarse stage's cameras), with that range written out; says so in the log."""
    log.info(
        "%s: a latent training file from before the close-ups: its pool's cameras were "
        "focal %.2f to %.2f, and it resumes on those (--focal-range changes them)",
        source,
        *FOCAL_BEFORE_CLOSEUPS,
    )
    return recorded | {"focal_range": list(FOCAL_BEFORE_CLOSEUPS)}
