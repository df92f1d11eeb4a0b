"""The personalize stage: DreamBooth (Ruiz et al. 2023) on a few images of one subject, so that
an identifier such as `[V]` in a prompt stands for it (Magic3D §6, "personalized text-to-3D").

Each prior (the builtin pixel prior for coarse, then the builtin latent prior for refine) is
fine-tuned in its turn. Its vocabulary gains the identifier as a new row of the token embedding
(m3d.priors.personal.with_identifier). Iteration k draws, from a generator seeded by (seed, k),
`batch` subject images (cut-outs over a random background, m3d.priors.subject) under the prompt
"a TOKEN WORD, V view" (V: the view the file name names, else drawn at random), and as many
class images under their own prompts ("a WORD, front view", ...), which the prior sampled
before it was changed (DreamBooth's prior preservation); it minimizes
the noise-prediction loss of the first plus `prior_weight` times that of the second. The
denoiser learns at the part's rate, the identifier's row at `token_lr`; the rest of the text
encoder (every other word) and the VAE stay as they were.

The result is one `prior` checkpoint (m3d.priors.personal) whose `personalize` record names the
identifier, the class word, the images (names and hashes), and for each part its config, its base
prior and the iterations it ran. Saved mid-run it also holds the optimizer state of the part in
progress, and `resume` continues from there exactly.
"""

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from m3d.errors import InputError, quoted
from m3d.formats.checkpoint import Checkpoint, read_checkpoint_file
from m3d.formats.configs import config_from_dict, config_to_dict
from m3d.formats.manifest import Manifest, StageRecord
from m3d.formats.optim import pack_optimizer, unpack_optimizer
from m3d.priors import lora
from m3d.priors.builtin.text import token_problems, words_of
from m3d.priors.load import BUILTIN_IDS, load_prior, parse_prior, prior_ref
from m3d.priors.personal import PERSONALIZE, is_personal
from m3d.priors.protocol import noise_prediction_loss
from m3d.priors.subject import SubjectImage, composited, fitted, framed, read_subject
from m3d.stages import request as inputs
from m3d.stages.class_images import class_images, class_prompts
from m3d.stages.config import PersonalizeConfig, check, override, preset_config
from m3d.stages.loop import iterate
from m3d.stages.personalize_lora import LoraParts
from m3d.stages.personalize_parts import BUILTIN
from m3d.stages.progress import Progress
from m3d.stages.request import Given
from m3d.stages.runner import Saving
from m3d.world.captions import VIEWS, article, with_view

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


def instance_prompt(token: str, class_word: str) -> str:
    """The prompt the subject's images are learned under (and that the stages are then given)."""
    return f"{article(token)} {token} {class_word}"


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


@dataclass
class Personalization:
    """A whole personalize run: its settings, its subject and its parts."""

    cfg: PersonalizeConfig
    token: str
    class_word: str
    images: list[dict]
    seed: int
    parts: dict = field(default_factory=dict)
    """The parts by space: PartRun (builtin) or m3d.stages.personalize_lora.LoraRun."""
    prior: str = "builtin"
    """The --prior value it personalizes."""
    spaces: list[str] = field(default_factory=list)
    """The spaces of its parts, in the order they are trained."""

    def checkpoint(self, running=None) -> Checkpoint:
        """The personalized prior file; with `running` (a part), the optimizer state of that
        part."""
        tensors, parts = {}, {}
        for space, part in self.parts.items():
            tensors |= part.tensors()
            parts[space] = {**part.record(), "running": part is running}
        record, optim = None, {}
        if running is not None:
            record, optim = pack_optimizer(running.optimizer, running.parameters())
        config = {
            "personalize": config_to_dict(self.cfg),
            "token": self.token,
            "class_word": self.class_word,
            "instance_prompt": instance_prompt(self.token, self.class_word),
            "images": self.images,
            "parts": parts,
            "prior": self.prior,
            "spaces": self.spaces,
        }
        manifest = Manifest(
            kind="prior",
            prompt=instance_prompt(self.token, self.class_word),
            seed=self.seed,
            optimizer=record,
            lineage=(
                StageRecord(
                    PERSONALIZE,
                    config,
                    iterations=sum(p.iteration for p in self.parts.values()),
                    seconds=sum(p.seconds for p in self.parts.values()),
                ),
            ),
        )
        return Checkpoint(manifest, tensors | optim)


def iterations(cfg: PersonalizeConfig, space: str) -> int:
    return cfg.pixel_iters if space == "pixel" else cfg.latent_iters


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
            label = _phase(progress_for, f"{space} class images")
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
            _train(state, part, request.images, classes, held, progress_for, saving, source)
    return state.checkpoint()


def _emptied(prompts: list[str], share: float, generator: torch.Generator) -> list[str]:
    """The prompts, each left empty with probability `share` (drawn from `generator`)."""
    dropped = torch.rand(len(prompts), generator=generator) < share
    return ["" if d else p for p, d in zip(prompts, dropped.tolist(), strict=True)]


def _seen_from(prompt: str, view: str | None, generator: torch.Generator) -> str:
    """The prompt of a subject image with the view suffix the stages' prompts carry: the view
    its file name names, else one drawn at random (a picture of unknown view stands for all)."""
    if view is None:
        view = VIEWS[int(torch.randint(0, len(VIEWS), (), generator=generator))]
    return with_view(prompt, view)


def _phase(progress_for, label: str) -> Progress | None:
    return progress_for(label) if progress_for is not None else None


def _train(
    state: Personalization,
    part,
    images: list[SubjectImage],
    classes: torch.Tensor,
    resume: Checkpoint | None,
    progress_for,
    saving: Saving | None,
    source: str,
) -> None:
    """Fine-tune one part through the loop of every resumable run (m3d.stages.loop)."""
    cfg, space, prior = state.cfg, part.space, part.prior
    end = part.begin()
    part.optimizer = torch.optim.Adam(part.groups(cfg))
    if resume is not None and resume.manifest.optimizer is not None:
        record = resume.manifest.optimizer
        unpack_optimizer(part.optimizer, part.parameters(), record, resume.tensors, source)
    subject = [fitted(image, prior.image_size) for image in framed(images, cfg.subject_span)]
    prompt = instance_prompt(state.token, state.class_word)
    views = [image.view for image in images]
    class_texts = class_prompts(state.class_word, len(classes))
    scored, device = part.scored(), next(iter(part.parameters().values())).device

    def encoded(pixels: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():  # a latent prior's VAE is frozen: the denoiser learns its latents
            return prior.encode_images(pixels.to(device))

    def step(k: int, generator: torch.Generator) -> dict[str, float]:
        chosen = torch.randint(0, len(subject), (cfg.batch,), generator=generator).tolist()
        batch = torch.stack([composited(*subject[i], generator) for i in chosen])
        texts = [_seen_from(prompt, views[i], generator) for i in chosen]
        texts = _emptied(texts, cfg.empty_prompts, generator)
        loss = noise_prediction_loss(scored, encoded(batch), texts, generator)
        metrics = {"loss": loss.item()}
        if len(classes) and cfg.prior_weight:
            picked = torch.randint(0, len(classes), (cfg.batch,), generator=generator)
            texts = [class_texts[i] for i in picked.tolist()]
            texts = _emptied(texts, cfg.empty_prompts, generator)
            pixels = classes[picked].float() / 255
            preserved = noise_prediction_loss(scored, encoded(pixels), texts, generator)
            loss = loss + cfg.prior_weight * preserved
            metrics["class_loss"] = preserved.item()
        part.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        part.optimizer.step()
        return metrics

    save = None if saving is None else (lambda _: saving.write(state.checkpoint(part)))
    every = saving.every if saving is not None else 0
    total, progress = iterations(cfg, space), _phase(progress_for, space)
    try:
        iterate(part, total, step, progress, on_save=save, save_every=every)
    finally:
        end()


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
