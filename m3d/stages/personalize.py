"""The personalize stage: DreamBooth (Ruiz et al. 2023) on a few images of one subject, so that
an identifier such as `[V]` in a prompt stands for it (Magic3D §6, "personalized text-to-3D").

`resolve` turns what a caller gives (the images, the identifier, the class word, a `--prior`,
options, or a run to resume) into a checked `Request`: the priors to personalize (both builtin
priors by default, one of them, or Stable Diffusion's LoRA adapters), the settings, and for a
resumed run exactly the priors its file records. `run` fine-tunes each prior in its turn (the
builtin pixel prior for coarse, then the builtin latent prior for refine): its vocabulary gains
the identifier as a new row of the token embedding (m3d.priors.personal.with_identifier), the
denoiser learns at the part's rate, the identifier's row at `token_lr`, on the subject's images
and the class images the prior sampled before it was changed (DreamBooth's prior preservation;
m3d.stages.personalize_training, m3d.stages.class_images).

The result is one `prior` checkpoint (m3d.priors.personal) whose `personalize` record names the
identifier, the class word, the images (names and hashes), the priors the run personalizes, and
for each part its config, its base prior and the iterations it ran. Saved mid-run it also holds
the optimizer state of the part in progress, and a resumed run continues from there exactly.
"""

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from m3d.errors import InputError, quoted
from m3d.formats.checkpoint import Checkpoint, read_checkpoint_file
from m3d.formats.configs import config_from_dict
from m3d.formats.manifest import StageRecord
from m3d.priors import lora
from m3d.priors.builtin.text import token_problems, words_of
from m3d.priors.load import BUILTIN_IDS, load_prior, parse_prior, prior_ref
from m3d.priors.personal import PERSONALIZE, is_personal
from m3d.priors.subject import SubjectImage, read_subject
from m3d.stages import request as inputs
from m3d.stages.class_images import class_images
from m3d.stages.config import PersonalizeConfig, check, override, preset_config
from m3d.stages.personalize_lora import LoraParts
from m3d.stages.personalize_parts import BUILTIN
from m3d.stages.personalize_training import (
    Personalization,
    iterations,
    phase,
    train,
)
from m3d.stages.progress import Progress
from m3d.stages.request import Given
from m3d.stages.runner import Saving

SPACES = ("pixel", "latent")
RESUMABLE = ("pixel_iters", "latent_iters")
"""What a resumed run may change."""


@dataclass(frozen=True)
class Base:
    """A prior to personalize, and what the file records of it."""

    prior: object
    record: dict


@dataclass(frozen=True)
class Request:
    """A personalize run, resolved and checked."""

    images: list[SubjectImage]
    cfg: PersonalizeConfig
    bases: dict[str, Base]
    """The priors to personalize by space, in the order they are trained."""
    token: str
    """The identifier, as the vocabulary keeps it."""
    class_word: str
    seed: int = 0
    prior: str = "builtin"
    """The --prior value the run personalizes (recorded: what a resumed run continues)."""
    parts: object = BUILTIN
    """How the parts are made: BUILTIN, or m3d.stages.personalize_lora.LoraParts."""
    resume: Checkpoint | None = None
    source: str = ""
    device: str = "cpu"


def resolve(
    given: Given, images: Sequence[str], token: str | None, class_word: str | None
) -> Request:
    """The personalize run `given` asks for: the subject's `images` learned under "a TOKEN
    WORD" by the priors --prior names (both builtin priors by default, or Stable Diffusion's
    LoRA adapters), or the run saved in `given.resume`, continued with the priors it recorded
    and its own settings (only the iterations may change)."""
    if token is None or class_word is None:
        missing = "--token" if token is None else "--class-word"
        raise InputError(
            f"{missing} is required: e.g. --token '[V]' --class-word mug (the identifier, and "
            "the kind of thing the subject is)"
        )
    subject = read_subject(list(images))
    at = inputs.opened(given, "personalize", None, ("prior",))
    options = {k: v for k, v in given.options.items() if v is not None}
    if at.resume is None:
        base = given.config or preset_config(inputs.preset(given), "personalize")
        cfg, seed, value = check(override(base, options)), given.seed or 0, given.prior
    else:
        fixed = {k: v for k, v in options.items() if k not in RESUMABLE}
        inputs.kept_on_resume(at, preset=given.preset, seed=given.seed, **fixed)
        cfg = override(recorded_config(at.resume, at.source), options)
        seed, value = at.resume.manifest.seed or 0, resumed_prior(given.prior, at)
    if value is not None and value.startswith("diffusers:"):
        bases, word, parts = _lora_bases(value, token, class_word, cfg, given.device)
    else:
        bases, parts = _builtin_bases(value, given.device), BUILTIN
        encode = next(iter(bases.values())).prior.encode_prompts
        word = check_request(token, class_word, lambda p: encode(p, [""] * len(p)))
    config = _resumable_record(at.resume, at.source).config if at.resume is not None else {}
    if config.get("spaces") is not None and list(bases) != config["spaces"]:
        raise InputError(
            f"--resume {at.source}: the run personalizes the {' and '.join(config['spaces'])} "
            f"prior (--prior {config['prior']}); give that --prior, or leave --prior out"
        )
    return Request(
        subject,
        cfg,
        bases,
        word,
        class_word.lower(),
        seed,
        value or "builtin",
        parts,
        at.resume,
        at.source,
        given.device,
    )


def resumed_prior(given: str | None, at: inputs.Opened) -> str | None:
    """The --prior value a resumed run personalizes: the one given, else the one its file
    records where m3d may reload it (a builtin prior; a file or pipeline only when given)."""
    config = _resumable_record(at.resume, at.source).config
    recorded = config.get("prior")
    if recorded is None and set(config.get("parts") or {}) == set(SPACES):
        recorded = "builtin"  # a file from before the prior was recorded, holding both parts
    if given is not None:
        return given
    if recorded is None:
        raise InputError(
            f"--resume {at.source}: the file does not record which priors the run personalizes; "
            "pass the --prior it was made with"
        )
    if recorded not in BUILTIN_IDS:
        raise InputError(
            f"--resume {at.source}: the run personalizes {recorded!r}; m3d does not open a prior "
            "because a file names it: pass --prior explicitly to continue the run (the same "
            "prior, if you trust it)"
        )
    return recorded


def _builtin_bases(value: str | None, device: str) -> dict[str, Base]:
    """The builtin priors to personalize, by space: both, or the one named (a builtin one, or
    a prior file from the builtin recipes)."""
    spec = parse_prior(value, "pixel")
    if spec.backend == "onnx":
        raise InputError(
            f"--prior {value}: an ONNX prior cannot be fine-tuned; personalize the prior it was "
            "exported from (builtin, or diffusers:PATH)"
        )
    spaces = SPACES if value in (None, "", "builtin") else None
    if spaces is None and spec.backend == "builtin":
        spaces = (spec.target,)
    file = spec.backend == "file"
    if file and is_personal(read_checkpoint_file(spec.target, ("prior",), needed_by="--prior")):
        raise InputError(
            f"--prior {value}: already personalized; personalize the prior it was made "
            "from (builtin by default)"
        )
    bases = {}
    for space in spaces or ("pixel",):
        named = f"builtin:{space}" if spaces else value
        prior, _ = load_prior(named, space, device)
        ref = prior_ref(named, prior.space)
        bases[prior.space] = Base(prior, {"id": ref.id, "sha256": ref.sha256})
    return bases


def _lora_bases(value: str, token: str, class_word: str, cfg: PersonalizeConfig, device: str):
    """The Stable Diffusion prior to personalize with LoRA adapters, the identifier (checked
    against its tokenizer) and the parts' maker."""
    prior = lora.stable_diffusion(value.split(":", 1)[1], device)
    if len(words_of(class_word)) != 1:
        raise InputError(f"--class-word {class_word!r}: give one word, e.g. --class-word dog")
    word = token.lower()
    vocabulary = prior.tokenizer.get_vocab()
    if len(words_of(word)) != 1 or word in vocabulary or f"{word}</w>" in vocabulary:
        raise InputError(
            f"--token {token!r} is already in the tokenizer's vocabulary (or is not one word); "
            "choose a word of its own, e.g. --token '[V]'"
        )
    bases = {"latent": Base(prior, lora.base_reference(prior.folder))}
    return bases, word, LoraParts(cfg.lora_rank)


def check_request(token: str, class_word: str, encode: Callable[[list[str]], object]) -> str:
    """The identifier as the vocabulary keeps it (lower case); InputError for an identifier that
    is not one new word, or a class word the prior cannot encode (`encode`: its tokenizer)."""
    if len(words_of(class_word)) != 1:
        raise InputError(
            f"--class-word {quoted(class_word)}: give one word naming the kind of subject, "
            "e.g. --class-word mug"
        )
    try:
        encode([f"a {class_word}"])
    except InputError as error:
        raise InputError(f"--class-word {quoted(class_word)}: {error}") from None
    word = token.lower()
    problems = token_problems((word,))
    if words_of(class_word) == [word]:
        problems = ["it is the class word"]
    if problems:
        raise InputError(
            f"--token {quoted(token)}: {problems[0]}; choose a word of its own that no caption "
            "uses, e.g. --token '[V]'"
        )
    return word


def run(
    request: Request,
    *,
    progress_for: Callable[[str], Progress] | None = None,
    saving: Saving | None = None,
) -> Checkpoint:
    """Personalize each base prior (by space, in order) on the subject's images.

    `progress_for(label)` gives the progress callback of each phase (class images, then each
    part's fine-tuning); `saving` gets a resumable prior file every `saving.every` iterations
    and on Ctrl-C or SIGTERM. The parts are made by `request.parts` (BUILTIN: a fine-tuned
    copy of each builtin prior; m3d.stages.personalize_lora.LoraParts: adapters of Stable
    Diffusion)."""
    cfg, resume, source, seed = request.cfg, request.resume, request.source, request.seed
    images = [image.record() for image in request.images]
    state = Personalization(cfg, request.token, request.class_word, images, seed)
    state.prior, state.spaces = request.prior, list(request.bases)
    records = saved_records(resume, state, request.bases, source) if resume is not None else {}
    for space, base in request.bases.items():
        record = records.get(space)
        done = record is not None and record["iterations"] >= iterations(cfg, space)
        if not done:  # sampled before the part is made: a LoRA part changes its base in place
            label = phase(progress_for, f"{space} class images")
            classes = class_images(
                base.prior, base.record, request.class_word, cfg.class_images, seed, label
            )
        if record is None:
            part = request.parts.new(space, base.prior, base.record, request.token, seed)
        else:
            part = request.parts.saved(resume, record, space, base.prior, base.record, source, seed)
        state.parts[space] = part.to(request.device)
        if not done:
            running = record is not None and record.get("running", False)
            held = resume if running else None
            train(state, part, request.images, classes, held, progress_for, saving, source)
    return state.checkpoint()


def recorded_config(checkpoint: Checkpoint, source: str) -> PersonalizeConfig:
    """The config of the personalize run a resumable prior file was saved from."""
    record = _resumable_record(checkpoint, source)
    return config_from_dict(PersonalizeConfig, record.config.get("personalize") or {}, source)


def recorded_request(checkpoint: Checkpoint, source: str) -> tuple[str, str, list[dict]]:
    """The identifier, class word and images of a saved personalize run."""
    config = _resumable_record(checkpoint, source).config
    return config.get("token"), config.get("class_word"), config.get("images")


def _resumable_record(checkpoint: Checkpoint, source: str) -> StageRecord:
    lineage = checkpoint.manifest.lineage
    if checkpoint.manifest.optimizer is None or not lineage or lineage[-1].stage != PERSONALIZE:
        raise InputError(
            f"{source}: not a resumable personalize run (a finished prior file, or one saved "
            "without --save-every)"
        )
    return lineage[-1]


def saved_records(
    resume: Checkpoint, state: Personalization, bases: dict, source: str
) -> dict[str, dict]:
    """The parts a saved run holds (as its file records them), once it is known to be a run of
    the same request on the same base priors."""
    record = _resumable_record(resume, source)
    token, class_word, images = recorded_request(resume, source)
    if (token, class_word) != (state.token, state.class_word) or images != state.images:
        raise InputError(
            f"--resume {source}: the run was made with --token {token!r} --class-word "
            f"{class_word!r} on other images; give the same ones, or start a new run"
        )
    parts = record.config.get("parts")
    if not isinstance(parts, dict):
        raise InputError(f"{source}: damaged: its personalize record has no 'parts'")
    order = list(bases)
    for space, saved in parts.items():
        if space not in bases:
            raise InputError(
                f"--resume {source}: the run personalized a {space} prior, which this one "
                "does not; give the same --prior"
            )
        if saved.get("base") != bases[space].record:
            raise InputError(
                f"--resume {source}: its {space} part was made from another base prior; "
                "continue it with the prior it was made from"
            )
    for space, saved in parts.items():
        later = [other for other in parts if order.index(other) > order.index(space)]
        if later and saved.get("iterations", 0) < iterations(state.cfg, space):
            raise InputError(
                f"--resume {source}: its {space} part is finished and the {later[0]} part has "
                f"begun, so it cannot be trained further; leave --{space}-iters as it was"
            )
    return parts
