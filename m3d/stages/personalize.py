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

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from m3d.errors import InputError, quoted
from m3d.formats.checkpoint import Checkpoint
from m3d.formats.configs import config_from_dict, config_to_dict
from m3d.formats.manifest import Manifest, StageRecord
from m3d.formats.optim import pack_optimizer, unpack_optimizer
from m3d.priors.personal import PERSONALIZE, builtin_part, part_tensors, with_identifier
from m3d.priors.protocol import noise_prediction_loss
from m3d.priors.subject import SubjectImage, composited, fitted, framed
from m3d.stages.config import PersonalizeConfig, check
from m3d.stages.loop import iterate
from m3d.stages.progress import Progress
from m3d.world.captions import VIEWS, article, with_view

SPACES = ("pixel", "latent")
CLASS_SAMPLE_STEPS = 50


def instance_prompt(token: str, class_word: str) -> str:
    """The prompt the subject's images are learned under (and that the stages are then given)."""
    return f"{article(token)} {token} {class_word}"


def class_prompts(class_word: str, count: int) -> list[str]:
    """The prompts of the class images: 'a WORD' from each view in turn."""
    text = f"{article(class_word)} {class_word}"
    return [with_view(text, VIEWS[i % len(VIEWS)]) for i in range(count)]


def check_request(token: str, class_word: str, encode: Callable[[list[str]], object]) -> str:
    """The identifier as the vocabulary keeps it (lower case); InputError for an identifier that
    is not one new word, or a class word the prior cannot encode (`encode`: its tokenizer)."""
    from m3d.priors.builtin.text import token_problems, words_of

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
class PartRun:
    """One builtin prior's fine-tuning: what the loop needs (iteration, seconds, seed) and
    keeps. The denoiser and the identifier's row of the token embedding are trained."""

    space: str
    prior: object
    base: dict
    """What identifies the base prior (a builtin one: its id and weights' sha256)."""
    optimizer: torch.optim.Optimizer | None
    iteration: int = 0
    seconds: float = 0.0
    seed: int = 0

    def parameters(self) -> dict[str, torch.nn.Parameter]:
        """The trained parameters by checkpoint name."""
        named = {f"{self.space}.denoiser.{k}": p for k, p in self.prior.denoiser.named_parameters()}
        named[f"{self.space}.text_encoder.tokens.weight"] = self.prior.text_encoder.tokens.weight
        return named

    def groups(self, cfg: PersonalizeConfig) -> list[dict]:
        """The optimizer's parameter groups, each at its rate."""
        embedding = self.prior.text_encoder.tokens.weight
        return [
            {
                "params": list(self.prior.denoiser.parameters()),
                "lr": learning_rate(cfg, self.space),
            },
            {"params": [embedding], "lr": cfg.token_lr},
        ]

    def begin(self) -> Callable[[], None]:
        """Make the trained parameters trainable; the function that puts them back."""
        denoiser, embedding = self.prior.denoiser, self.prior.text_encoder.tokens.weight
        denoiser.train().requires_grad_(True)
        embedding.requires_grad_(True)
        rows = torch.zeros(embedding.shape[0], 1, device=embedding.device)
        rows[-1] = 1  # the identifier's row: every other word keeps its meaning
        hook = embedding.register_hook(lambda grad: grad * rows.to(grad))

        def end() -> None:
            hook.remove()
            denoiser.eval().requires_grad_(False)
            embedding.requires_grad_(False)

        return end

    def scored(self):
        """The prior as the training loss calls it (prompts encoded with gradients)."""
        return self.prior

    def record(self) -> dict:
        """What the file's `parts` keeps of this part."""
        return {
            "kind": "builtin",
            "prior": config_to_dict(self.prior.config),
            "base": self.base,
            "iterations": self.iteration,
            "seconds": self.seconds,
        }

    def tensors(self) -> dict[str, torch.Tensor]:
        return part_tensors(self.space, self.prior)

    def to(self, device: str) -> "PartRun":
        self.prior.to(device)
        return self


class BuiltinParts:
    """How the builtin priors are personalized: each one a copy with the identifier added."""

    def new(self, space: str, base, ref: dict, token: str, seed: int) -> PartRun:
        return PartRun(space, with_identifier(base, token), ref, None, seed=seed)

    def saved(self, checkpoint, record: dict, space, base, ref, source: str, seed: int):
        prior = builtin_part(checkpoint, record, space, source)
        return PartRun(space, prior, ref, None, record["iterations"], record["seconds"], seed)


BUILTIN = BuiltinParts()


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


def learning_rate(cfg: PersonalizeConfig, space: str) -> float:
    return cfg.pixel_lr if space == "pixel" else cfg.latent_lr


def run(
    images: list[SubjectImage],
    cfg: PersonalizeConfig,
    bases: dict[str, tuple[object, dict]],
    *,
    token: str,
    class_word: str,
    progress_for: Callable[[str], Progress] | None = None,
    resume: Checkpoint | None = None,
    on_save: Callable[[Checkpoint], None] | None = None,
    save_every: int = 0,
    seed: int = 0,
    source: str = "",
    device: str = "cpu",
    kind=None,
) -> Checkpoint:
    """Personalize each base prior (by space, in order) on the subject's images.

    `bases` maps a space to its prior and what identifies it (the file records it);
    `progress_for(label)` gives the progress callback of each phase (class images, then each
    part's fine-tuning); the base priors are on `device`. `kind` makes the parts (BUILTIN: a
    fine-tuned copy of each builtin prior; m3d.stages.personalize_lora.LoraParts: adapters of
    Stable Diffusion)."""
    kind = kind or BUILTIN
    check(cfg)
    state = Personalization(cfg, token, class_word, [i.record() for i in images], seed)
    records = saved_records(resume, state, bases, source) if resume is not None else {}
    for space, (base, ref) in bases.items():
        record = records.get(space)
        done = record is not None and record["iterations"] >= iterations(cfg, space)
        if not done:  # sampled before the part is made: a LoRA part changes its base in place
            label = _phase(progress_for, f"{space} class images")
            classes = class_images(base, ref, class_word, cfg.class_images, seed, label)
        if record is None:
            part = kind.new(space, base, ref, token, seed)
        else:
            part = kind.saved(resume, record, space, base, ref, source, seed)
        state.parts[space] = part.to(device)
        if not done:
            running = record is not None and record.get("running", False)
            held = resume if running else None
            _train(state, part, images, classes, held, progress_for, on_save, save_every, source)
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
    on_save,
    save_every: int,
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

    save = None if on_save is None else (lambda _: on_save(state.checkpoint(part)))
    total, progress = iterations(cfg, space), _phase(progress_for, space)
    try:
        iterate(part, total, step, progress, on_save=save, save_every=save_every)
    finally:
        end()


def class_images(
    base, ref: dict, class_word: str, count: int, seed: int, progress: Progress | None
) -> torch.Tensor:
    """`count` samples of the class prompts by the base prior, (N, 3, H, W) uint8, kept in the
    cache (`class-images/`) under a key of the prior's weights and the request."""
    from m3d.cache import cache_folder
    from m3d.priors.sample import sample
    from m3d.stages.progress import ProgressEvent

    if count == 0:
        return torch.zeros(0, 3, base.image_size, base.image_size, dtype=torch.uint8)
    prompts = class_prompts(class_word, count)
    key = json.dumps(
        [ref, prompts, seed, CLASS_SAMPLE_STEPS, base.sample_guidance_scale], sort_keys=True
    )
    file = (
        cache_folder("class-images")
        / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.safetensors"
    )
    kept = _read_class_images(file, count)
    if kept is not None:
        return kept
    generator = torch.Generator().manual_seed(seed)
    chunks, chunk = [], 16
    for start in range(0, count, chunk):
        pixels = sample(base, prompts[start : start + chunk], generator, steps=CLASS_SAMPLE_STEPS)
        chunks.append((pixels * 255).round().to(torch.uint8))
        if progress is not None:
            progress(ProgressEvent(min(start + chunk, count), count))
    images = torch.cat(chunks)
    _write_class_images(file, images)
    return images


def _read_class_images(file, count: int) -> torch.Tensor | None:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        images = load_file(file)["images"] if file.is_file() else None
    except (SafetensorError, KeyError, OSError):
        return None  # a damaged cache entry is sampled again
    return images if images is not None and len(images) == count else None


def _write_class_images(file, images: torch.Tensor) -> None:
    from safetensors.torch import save_file

    file.parent.mkdir(parents=True, exist_ok=True)
    temporary = file.with_suffix(f".{os.getpid()}.partial")
    save_file({"images": images.contiguous()}, temporary)
    os.replace(temporary, file)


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
        if saved.get("base") != bases[space][1]:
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
