"""The training of a personalize run's parts (m3d.stages.personalize): iteration k draws, from
a generator seeded by (seed, k), `batch` subject images (cut-outs over a random background) under
"a TOKEN WORD, V view" (V: the view the file name names, else drawn at random) and as many class
images under their own prompts, and minimizes the noise-prediction loss of the first plus
`prior_weight` times that of the second, in the loop of every resumable run
(m3d.stages.loop); `Personalization` is the run's state and its prior file."""

from dataclasses import dataclass, field

import torch

from m3d.formats.checkpoint import Checkpoint
from m3d.formats.configs import config_to_dict
from m3d.formats.manifest import Manifest, StageRecord
from m3d.formats.optim import pack_optimizer, unpack_optimizer
from m3d.priors.personal import PERSONALIZE
from m3d.priors.protocol import noise_prediction_loss
from m3d.priors.subject import SubjectImage, composited, fitted, framed
from m3d.stages.class_images import class_prompts
from m3d.stages.config import PersonalizeConfig
from m3d.stages.loop import iterate
from m3d.stages.progress import Progress
from m3d.stages.runner import Saving
from m3d.world.captions import VIEWS, article, with_view


def instance_prompt(token: str, class_word: str) -> str:
    """The prompt the subject's images are learned under (and that the stages are then given)."""
    return f"{article(token)} {token} {class_word}"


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


def phase(progress_for, label: str) -> Progress | None:
    return progress_for(label) if progress_for is not None else None


def train(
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
    total, progress = iterations(cfg, space), phase(progress_for, space)
    try:
        iterate(part, total, step, progress, on_save=save, save_every=every)
    finally:
        end()
