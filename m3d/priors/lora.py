"""Personalized Stable Diffusion: LoRA adapters of its U-Net and an identifier's embedding.

`m3d personalize --prior diffusers:PATH` trains low-rank adapters (peft's LoRA, on the U-Net's
attention projections, as diffusers' DreamBooth LoRA training does) and one new token of the
CLIP tokenizer. The prior file keeps only those: the adapters' weights under `lora.*`, the
token's embedding as `token.embedding`, and a reference to the base pipeline (the folder's path,
the sha256 of its model_index.json and of the sorted names and sizes of its weight files).

Loading such a file opens the recorded folder (the user asked for it by passing the file as
--prior), through the same checks as `--prior diffusers:PATH` (no pickle, safetensors only), and
refuses it when its hashes differ from the recorded ones.
"""

import hashlib
from pathlib import Path

import torch

from m3d.errors import CheckpointError, InputError, quoted

TARGETS = ("to_q", "to_k", "to_v", "to_out.0")


def base_reference(folder: Path) -> dict:
    """What identifies a base pipeline: its path and hashes of its index and weights' names."""
    index = (folder / "model_index.json").read_bytes()
    names = sorted(
        f"{p.relative_to(folder).as_posix()}:{p.stat().st_size}"
        for p in folder.rglob("*.safetensors")
    )
    return {
        "path": str(folder.resolve()),
        "model_index_sha256": hashlib.sha256(index).hexdigest(),
        "weights_sha256": hashlib.sha256("\n".join(names).encode()).hexdigest(),
    }


def check_rank(rank, adapters: dict[str, torch.Tensor], source: str) -> int:
    """The rank a LoRA part records, once every adapter's shape agrees with it (lora_A is
    (rank, in), lora_B (out, rank)); checked before the pipeline is loaded."""
    if not isinstance(rank, int) or isinstance(rank, bool) or rank < 1:
        raise CheckpointError(
            f"{source}: damaged: its LoRA part's rank is {rank!r}, not a whole number from 1"
        )
    if not adapters:
        raise CheckpointError(f"{source}: damaged: its LoRA part has no adapters (lora.*)")
    for name, tensor in sorted(adapters.items()):
        side = 0 if ".lora_A." in name else 1 if ".lora_B." in name else None
        if side is None or tensor.dim() != 2 or tensor.shape[side] != rank:
            raise CheckpointError(
                f"{source}: damaged: adapter 'lora.{name}' has shape {list(tensor.shape)}, which "
                f"does not fit its LoRA part's rank {rank}"
            )
    return rank


def stable_diffusion(value: str, device: str):
    """The Stable Diffusion prior `diffusers:value` names; any other pipeline is an InputError."""
    from m3d.priors.diffusers_folder import pipeline_space, resolve_folder
    from m3d.priors.diffusers_prior import load_diffusers_prior

    space, _ = pipeline_space(resolve_folder(value.partition("#")[0]), value)
    if space != "latent":  # refused before its (large) text encoder is loaded
        raise InputError(
            f"--prior diffusers:{value}: not a Stable Diffusion pipeline; personalize trains "
            "LoRA adapters of Stable Diffusion 1.x/2.x (or use the builtin priors)"
        )
    return load_diffusers_prior(value, device)


def add_identifier(prior, token: str) -> int:
    """Add `token` to the prior's tokenizer and a row for it to its text encoder (initialised
    to the mean of the others); its id. A token already in the vocabulary is an InputError."""
    if prior.tokenizer.add_tokens([token]) == 0:
        raise InputError(
            f"--token {quoted(token)} is already in the tokenizer's vocabulary; choose a word of "
            "its own, e.g. --token '[V]' or sks"
        )
    encoder = prior.text_encoder
    mean = encoder.get_input_embeddings().weight.detach().mean(0)
    encoder.resize_token_embeddings(len(prior.tokenizer))
    with torch.no_grad():
        encoder.get_input_embeddings().weight[-1] = mean
    prior.forget_prompts()
    return len(prior.tokenizer) - 1


def add_adapters(prior, rank: int) -> None:
    """LoRA adapters (rank `rank`, alpha = rank) on the U-Net's attention projections."""
    from peft import LoraConfig

    config = LoraConfig(
        r=rank, lora_alpha=rank, init_lora_weights="gaussian", target_modules=list(TARGETS)
    )
    prior.denoiser.unet.add_adapter(config)


def adapter_tensors(prior) -> dict[str, torch.Tensor]:
    """The adapters' weights, by `lora.` names."""
    from peft.utils import get_peft_model_state_dict

    state = get_peft_model_state_dict(prior.denoiser.unet)
    return {f"lora.{k}": v.detach().float().cpu().contiguous() for k, v in state.items()}


def adapter_parameters(prior) -> dict[str, torch.nn.Parameter]:
    """The adapters' trainable parameters by the names adapter_tensors gives their weights."""
    return {
        f"lora.{_peft_name(name)}": p
        for name, p in prior.denoiser.unet.named_parameters()
        if "lora_" in name
    }


def _peft_name(name: str) -> str:
    """A parameter's name as peft's state dict names it (without the adapter's name)."""
    return name.replace(".default", "")


def load_lora_part(checkpoint, part: dict, source: str, device: str = "cpu"):
    """The Stable Diffusion prior a personalized file's LoRA part applies to, adapted."""
    from peft.utils import set_peft_model_state_dict

    base = part.get("base")
    if not isinstance(base, dict) or not isinstance(base.get("path"), str):
        raise CheckpointError(f"{source}: damaged: its LoRA part names no base pipeline")
    folder = Path(base["path"])
    if not (folder / "model_index.json").is_file():
        raise InputError(
            f"{source}: its base pipeline {folder} is not there; personalize again from a "
            "pipeline folder on this machine"
        )
    found = base_reference(folder)
    for key in ("model_index_sha256", "weights_sha256"):
        if found[key] != base.get(key):
            raise InputError(
                f"{source}: the pipeline at {folder} is not the one it was trained on (its "
                f"{key.split('_sha')[0].replace('_', ' ')} differs); personalize it again"
            )
    token = part.get("token")
    if not isinstance(token, str) or "token.embedding" not in checkpoint.tensors:
        raise CheckpointError(f"{source}: damaged: its LoRA part has no identifier")
    state = {k[5:]: v for k, v in checkpoint.tensors.items() if k.startswith("lora.")}
    rank = check_rank(part.get("rank", 4), state, source)
    prior = stable_diffusion(str(folder), device)
    index = add_identifier(prior, token)
    vector = checkpoint.tensors["token.embedding"].reshape(-1)
    width = prior.text_encoder.get_input_embeddings().weight.shape[1]
    if vector.numel() != width:
        raise CheckpointError(
            f"{source}: damaged: its identifier's embedding has {vector.numel()} values, but "
            f"the pipeline's text encoder embeds words in {width}"
        )
    with torch.no_grad():
        prior.text_encoder.get_input_embeddings().weight[index] = vector.to(prior.dtype)
    add_adapters(prior, rank)
    try:
        result = set_peft_model_state_dict(prior.denoiser.unet, state)
    except RuntimeError as error:  # torch lists every mismatch; the first says what is wrong
        problem = next(
            (line.strip() for line in str(error).splitlines() if "size mismatch" in line),
            str(error).splitlines()[0],
        )
        raise CheckpointError(
            f"{source}: adapters that do not fit the pipeline ({problem})"
        ) from None
    if getattr(result, "unexpected_keys", None):
        raise CheckpointError(f"{source}: adapters that fit no layer ({result.unexpected_keys[0]})")
    prior.denoiser.unet.to(prior.device, prior.dtype).eval().requires_grad_(False)
    prior._cache_key += hashlib.sha256(vector.numpy().tobytes()).hexdigest()  # [V]'s prompts
    return prior
