"""What a caller asks an SDS stage for (`Given`), and the checked run a stage resolves it into
(`Request`).

Every rule about a run's inputs lives in the stage's `resolve`, built from the pieces here: where
it starts (an input, or a run to resume, not both), its config (the preset's with the options
given, or the resumed run's own with --iters), its prior (a resumed run's only when the
checkpoint may name it), the pixel prior that comes with a latent one, the reference images
that guide it (m3d.stages.guidance), and the prompt. A command, a batch job or a notebook gives
what the user gave; what comes back is complete, and the stage's `run` checks nothing again.
"""

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

from m3d.errors import InputError, quoted
from m3d.formats.checkpoint import Checkpoint, read_checkpoint_file
from m3d.formats.configs import config_from_dict
from m3d.formats.images import Picture
from m3d.formats.manifest import PriorRef
from m3d.priors.load import LoadedPrior, open_prior, pixel_companion, resume_prior
from m3d.stages.collapse import refuse_collapsed
from m3d.stages.config import ExtractConfig, check, default_preset, override, preset_config
from m3d.stages.guidance import Guide
from m3d.stages.lineage import check_checkpoint

Reader = Callable[[str | None, tuple[str, ...], str], Checkpoint]
"""How a stage reads a checkpoint it was given by path: (path, kinds, needed_by); the command
line's also reads stdin (path None)."""


def read_path(path: str | None, kinds: tuple[str, ...], needed_by: str) -> Checkpoint:
    """A checkpoint file, checked (a stage given no path from Python has no stdin to read)."""
    if path is None or path == "-":
        raise InputError(f"{needed_by} needs a checkpoint: give INPUT, or --resume CKPT")
    checkpoint = read_checkpoint_file(path, kinds, needed_by=needed_by)
    check_checkpoint(checkpoint, path)
    return checkpoint


@dataclass(frozen=True)
class Given:
    """An SDS stage's inputs as a user gives them: anything left out (None) comes from the
    input checkpoint, the preset or the resumed run."""

    prompt: str | None = None
    negative_prompt: str | None = None
    seed: int | None = None
    preset: str | None = None
    config: Any = None
    """A whole config to start from instead of the preset's (`options` still apply)."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """Config fields by name, as the command's options (None: not given)."""
    prior: str | LoadedPrior | None = None
    """The `--prior` value, or a prior already loaded."""
    pixel_prior: str | LoadedPrior | None = None
    """The `--pixel-prior` value (latent-prior stages), or a prior already loaded."""
    input: str | Checkpoint | None = None
    """The input checkpoint: a path (None: stdin, read only when needed) or the checkpoint."""
    resume: str | Checkpoint | None = None
    """A run to continue: a path, or the checkpoint."""
    source: str | None = None
    """How messages name the input (default: its path, or <stdin>)."""
    device: str = "cpu"
    read: Reader = read_path
    style: str | Picture | None = None
    """The `--style` image: a path, or a picture read already (m3d.formats.images)."""
    references: Mapping[str, str | Picture] | None = None
    """The `--reference` images by view (front, side, back, overhead): paths or pictures
    (None: none)."""


@dataclass(frozen=True)
class Request:
    """An SDS stage's run, resolved and checked: everything its runner needs."""

    cfg: Any
    """The stage's config (a guidance left open is the prior's, filled in as the run starts)."""
    prior: LoadedPrior
    prompt: str
    negative_prompt: str = ""
    seed: int = 0
    pixel_prior: LoadedPrior | None = None
    """The pixel prior that scores beside a latent prior (None: none)."""
    input: Checkpoint | None = None
    """A new edit's or refine's input (refine: a field is extracted first, with `extract`)."""
    extract: ExtractConfig | None = None
    resume: Checkpoint | None = None
    source: str = "<stdin>"
    device: str = "cpu"
    guide: Guide | None = None
    """The reference images that guide the run beside its prompt (None: none)."""


@dataclass(frozen=True)
class Opened:
    """Where a run starts: its input (None for a resumed run, or a stage without one), the run
    it resumes (None for a new one) and their name in messages."""

    input: Checkpoint | None
    resume: Checkpoint | None
    source: str


def opened(given: Given, needed_by: str, kinds: tuple[str, ...] | None, resumed: tuple[str, ...]):
    """The input (of `kinds`; None: the stage takes none) or the run to resume (of `resumed`
    kinds), read; never both."""
    if given.resume is not None:
        if given.input is not None:
            raise InputError("give INPUT or --resume CKPT, not both")
        source = _name(given.resume, given.source)
        resume = _read(given, given.resume, resumed, "--resume")
        return Opened(None, refuse_collapsed(resume, source, f"{needed_by} --resume"), source)
    if kinds is None:
        return Opened(None, None, given.source or "<stdin>")
    source = _name(given.input, given.source)
    opened = _read(given, given.input, kinds, needed_by)
    return Opened(refuse_collapsed(opened, source, needed_by), None, source)


def _name(value: str | Checkpoint | None, source: str | None) -> str:
    if source is not None:
        return source
    return value if isinstance(value, str) and value != "-" else "<stdin>"


def _read(given: Given, value, kinds: tuple[str, ...], needed_by: str) -> Checkpoint:
    if isinstance(value, Checkpoint):
        return value
    return given.read(value, kinds, needed_by)


def configured(stage: str, cls: type, given: Given, at: Opened, **not_resumed) -> Any:
    """The config of a new run (`given.config` or the preset's, with the options given), or of
    the run saved in `at.resume` (its own: only --iters may change; the preset and the
    `not_resumed` values, by option name, must be left out)."""
    if at.resume is None:
        return new_config(stage, given)
    options = {k: v for k, v in given.options.items() if v is not None}
    kept_on_resume(at, preset=given.preset, **not_resumed)
    recorded = recorded_config(at.resume, at.source, stage, cls)
    asked = override(given.config or recorded, options)
    for f in fields(recorded):
        mine, theirs = getattr(asked, f.name), getattr(recorded, f.name)
        if f.name != "iters" and mine is not None and mine != theirs:
            raise InputError(
                f"--resume {at.source}: the run was made with {f.name} {theirs!r}, not {mine!r}; "
                "a resumed run keeps its settings (only --iters may change)"
            )
    return replace(recorded, iters=asked.iters)


def new_config(stage: str, given: Given) -> Any:
    """The config of a new run of `stage`: `given.config` or the preset's, with the options
    given, checked."""
    options = {k: v for k, v in given.options.items() if v is not None}
    base = given.config if given.config is not None else preset_config(preset(given), stage)
    return check(override(base, options))


def kept_on_resume(at: Opened, **given) -> None:
    """Refuse what a resumed run was given that it keeps from its own run (by option name)."""
    named = sorted(k for k, v in given.items() if v is not None)
    if named:
        flags = ", ".join("--" + k.replace("_", "-") for k in named)
        kept = "a resumed run keeps its settings"
        raise InputError(f"--resume {at.source}: {kept}; leave out {flags}")


def preset(given: Given) -> str:
    """The preset a new run takes its settings from: the one given, else the device's."""
    return given.preset or default_preset(given.device.partition(":")[0])


def recorded_config(checkpoint: Checkpoint, source: str, stage: str, cls: type) -> Any:
    """The `cls` config of the `stage` run a resumable checkpoint was saved from."""
    manifest = checkpoint.manifest
    last = manifest.lineage[-1] if manifest.lineage else None
    if manifest.optimizer is None or last is None or last.stage != stage:
        raise InputError(f"{source}: not a resumable {stage} run (written without optimizer state)")
    return config_from_dict(cls, last.config, source)


def extract_options(given: Given) -> tuple[Given, dict[str, Any]]:
    """`given` without the extract stage's options (--grid, --threshold), and those given."""
    names = {f.name for f in fields(ExtractConfig)}
    grid = {k: v for k, v in given.options.items() if k in names and v is not None}
    rest = {k: v for k, v in given.options.items() if k not in names}
    return replace(given, options=rest), grid


def extract_config(given: Given, grid: Mapping[str, Any]) -> ExtractConfig:
    """How a field input is extracted before a mesh stage: the preset's, with --grid and
    --threshold as given."""
    return check(override(preset_config(preset(given), "extract"), grid))


def stage_prior(given: Given, at: Opened, space: str, either: bool = False) -> LoadedPrior:
    """The stage's prior: `--prior`, else a resumed run's recorded one where m3d may reload it
    (a builtin prior of `space`, or of either space where the stage takes both), else the
    builtin prior of `space`."""
    if isinstance(given.prior, LoadedPrior):
        return given.prior
    value = given.prior
    if at.resume is not None:
        recorded, wanted = at.resume.manifest.prior, space
        if either and recorded is not None:
            wanted = {"builtin:pixel": "pixel", "builtin:latent": "latent"}.get(recorded.id, space)
        value = resume_prior(recorded, value, wanted)
    return open_prior(value, space, given.device)


def check_space(prior: LoadedPrior, space: str, stage: str) -> None:
    """A stage's prior must work in its space."""
    if prior.model.space != space:
        other = "latent" if space == "pixel" else "pixel"
        raise InputError(f"--prior {prior.name}: {stage} needs a {space} prior, not a {other} one")


def checked_prompt(prompt: str | None, prior: LoadedPrior, negative: str, missing: str) -> str:
    """A prompt the prior can encode (unknown words fail now, not after the first step);
    `missing` is the message for no prompt, or one of blanks only."""
    if not prompt or not prompt.strip():
        raise InputError(missing)
    prior.model.encode_prompts([prompt], [negative])
    return prompt


def inherited(given: Given, manifest) -> tuple[str, int]:
    """A new run's negative prompt and seed: those given, else its input's."""
    negative = manifest.negative_prompt if given.negative_prompt is None else given.negative_prompt
    return negative, (manifest.seed or 0) if given.seed is None else given.seed


def no_prompt(at: Opened) -> str:
    """The message for an input without a prompt, where the stage takes the input's."""
    return f"{at.source}: the checkpoint has no prompt; pass --prompt"


def resumed_prompt(given: Given, at: Opened, option: str) -> tuple[str, str, int]:
    """A resumed run's prompt, negative prompt and seed; a prompt given must be its own."""
    manifest = at.resume.manifest
    if given.prompt and given.prompt != manifest.prompt:
        raise InputError(
            f"--resume {at.source}: the run is for {quoted(manifest.prompt)}, not "
            f"{quoted(given.prompt)}; leave {option} out to continue it"
        )
    return manifest.prompt, manifest.negative_prompt, manifest.seed or 0


def pixel_prior(given: Given, prior: LoadedPrior, cfg: Any, at: Opened) -> LoadedPrior | None:
    """The pixel prior a latent-prior stage scores with beside `prior` (None: none): --pixel-prior,
    else a resumed run's recorded one (a builtin one, or the file given as --prior: a checkpoint
    never makes m3d open a file), else the one that comes with the stage's prior; none for a
    pixel prior or a `pixel_weight` of 0."""
    value, weight = given.pixel_prior, given.options.get("pixel_weight")
    if prior.model.space != "latent":
        if value is not None or weight:
            option = "--pixel-prior" if value is not None else f"--pixel-weight {weight:g}"
            raise InputError(f"{option}: --prior {prior.value} is a pixel prior; it scores alone")
        return None
    if cfg.pixel_weight == 0:
        if value is not None:
            raise InputError("--pixel-prior: the run's pixel_weight is 0; give --pixel-weight W")
        return None
    if isinstance(value, LoadedPrior):
        return value
    if value is None and at.resume is not None and cfg.pixel_prior:
        trusted = prior.value if cfg.pixel_prior == prior.value else None  # given as --prior
        recorded = PriorRef(cfg.pixel_prior, None)
        value = resume_prior(recorded, trusted, "pixel", "--pixel-prior")
    chosen = value or pixel_companion(prior.value)
    if chosen is None:
        if weight:
            raise InputError(
                f"--pixel-weight {weight:g}: no pixel prior comes with --prior {prior.value}; "
                "pass --pixel-prior PRIOR, or leave --pixel-weight out"
            )
        return None
    return open_prior(chosen, "pixel", given.device)


def with_pixel_prior(
    cfg: Any, prior: LoadedPrior, pixel: LoadedPrior | None, at: Opened, prompt: str, negative: str
) -> Any:
    """`cfg` as a latent-prior stage runs it beside `pixel` (or none), which must encode the
    prompt; a new run records it by name. A resumed run needs the pixel prior it had."""
    if pixel is not None and prior.model.space == "latent":
        if pixel.model.space != "pixel":
            named = f"--pixel-prior {pixel.value}" if pixel.value else "--pixel-prior"
            raise InputError(f"{named}: a latent prior; give a pixel prior")
        pixel.model.encode_prompts([prompt], [negative])
        return cfg if at.resume is not None else replace(cfg, pixel_prior=pixel.value or "")
    weight = cfg.pixel_weight or 0.0
    if at.resume is not None and weight > 0:
        raise InputError(
            f"--resume {at.source}: the run was scored beside the pixel prior "
            f"{cfg.pixel_prior or '(unnamed)'} (pixel_weight {weight:g}); pass --pixel-prior "
            "PRIOR, the one it was made with"
        )
    return cfg
