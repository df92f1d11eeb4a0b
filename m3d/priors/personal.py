"""Personalized prior files (`m3d personalize`): one file for the stages of both spaces.

A personalized file is a `prior` checkpoint whose last lineage record is a `personalize` record.
Its config's `parts` holds one entry per space it serves:

- a builtin part (`"kind": "builtin"`): the prior's config (BuiltinConfig or LatentConfig, with
  the identifier in `tokens`) and its weights under `<space>.denoiser.*`, `<space>.text_encoder.*`
  (and `latent.vae.*`);
- a LoRA part (`"kind": "lora"`, m3d.priors.lora): adapters of a Stable Diffusion U-Net under
  `lora.*` and the identifier's embedding under `token.*`, with a reference to the base pipeline.

`m3d coarse --prior FILE` takes the pixel part, `m3d refine` and `m3d edit` the latent part.
"""

from dataclasses import replace

import torch

from m3d.errors import CheckpointError, InputError
from m3d.priors.builtin.model import builtin_prior
from m3d.priors.lora import load_lora_part

PERSONALIZE = "personalize"


def is_personal(checkpoint) -> bool:
    """Whether a prior checkpoint was written by personalize."""
    lineage = checkpoint.manifest.lineage
    return bool(lineage) and lineage[-1].stage == PERSONALIZE


def parts_of(checkpoint, source: str) -> dict:
    """The `parts` of a personalized file's record, by space."""
    parts = checkpoint.manifest.lineage[-1].config.get("parts")
    if (
        not isinstance(parts, dict)
        or not parts
        or not all(isinstance(p, dict) for p in parts.values())
    ):
        raise CheckpointError(f"{source}: damaged: its personalize record has no 'parts'")
    return parts


def load_personal(checkpoint, source: str, space: str, device: str = "cpu"):
    """The prior of `space` in a personalized file."""
    parts = parts_of(checkpoint, source)
    if space not in parts:
        held = " and ".join(sorted(parts))
        raise InputError(
            f"{source}: this personalized prior holds a {held} prior, not a {space} one; give "
            f"it to a stage that takes a {held} prior, or personalize a {space} prior too"
        )
    part = parts[space]
    if part.get("kind") == "lora":
        return load_lora_part(checkpoint, part, source, device)
    return builtin_part(checkpoint, part, space, source).to(device)


def builtin_part(checkpoint, part: dict, space: str, source: str):
    """A builtin prior rebuilt from a personalized file's part, weights loaded, frozen."""
    recorded = part.get("prior")
    if not isinstance(recorded, dict):
        raise CheckpointError(f"{source}: damaged: its {space} part has no 'prior' config")
    return builtin_prior(
        recorded,
        space == "latent",
        checkpoint.tensors,
        lambda name: f"{space}.{name}",
        source,
        f"(its {space} part)",
    )


def with_identifier(base, token: str):
    """A copy of a builtin prior whose vocabulary has `token` as a new last row, initialised to
    the mean of the existing rows (a word that means nothing in particular yet)."""
    config = replace(base.config, tokens=(*base.config.tokens, token))
    prior = type(base)(config)
    for name, module in base.modules().items():
        state = {k: v.detach().clone() for k, v in module.state_dict().items()}
        if name == "text_encoder":
            rows = state["tokens.weight"]
            state["tokens.weight"] = torch.cat([rows, rows[1:].mean(0, keepdim=True)])
        prior.modules()[name].load_state_dict(state)
        prior.modules()[name].eval().requires_grad_(False)
    return prior


def part_tensors(space: str, prior) -> dict[str, torch.Tensor]:
    """A builtin prior's weights under the names a personalized file keeps them."""
    return {
        f"{space}.{name}.{key}": value.detach().float().contiguous()
        for name, module in prior.modules().items()
        for key, value in module.state_dict().items()
    }


def describe_personal(checkpoint, source: str, describe_part) -> dict:
    """What `m3d prior info` reports of a personalized file: the subject it learned (identifier,
    class word, images), the settings, and each part as `describe_part(prior)` describes it,
    with its base prior and iterations."""
    record = checkpoint.manifest.lineage[-1]
    config, parts = record.config, parts_of(checkpoint, source)
    described = {}
    for space, part in parts.items():
        if part.get("kind") == "lora":  # described from its record: the pipeline is not loaded
            kept = ("token", "rank", "targets")
            facts = {"kind": "lora", "space": space, **{k: part.get(k) for k in kept}}
        else:
            facts = describe_part(load_personal(checkpoint, source, space))
        described[space] = {**facts, "base": part.get("base"), "iterations": part.get("iterations")}
    return {
        "prior": source,
        "kind": "personalized",
        "token": config.get("token"),
        "class_word": config.get("class_word"),
        "prompt": config.get("instance_prompt"),
        "images": config.get("images"),
        "settings": config.get("personalize"),
        "trained_steps": record.iterations,
        "seconds": record.seconds,
        "resumable": checkpoint.manifest.optimizer is not None,
        "parts": described,
    }
