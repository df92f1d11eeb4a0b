"""IP-Adapter (Ye et al. 2023): reference images for a Stable Diffusion prior,
`--prior diffusers:PATH#ip-adapter=ADAPTER`.

ADAPTER is a local folder holding one IP-Adapter weights file (`*.safetensors`, with the
`image_proj.` and `ip_adapter.` tensors of h94/IP-Adapter's files) and, in `image_encoder/`
beside it, the CLIP image encoder it was trained with (a transformers
CLIPVisionModelWithProjection: `config.json` and safetensors weights); or the weights file
itself, with `image_encoder/` beside it. Weights load from safetensors only: a weights file of
another kind is refused, and so is an image encoder folder with a pickle in it.

The adapter goes into the U-Net through diffusers (the loader its pipelines' `load_ip_adapter`
calls: decoupled cross-attention to the image's tokens beside the text's, and the adapter's
image projection). A reference is
encoded once per run (`encode_references`): CLIP's image embedding (the "plus" adapters: its
penultimate hidden states), then the adapter's projection into tokens; the U-Net then reads
the tokens as they are through its added conditions (`added_cond_kwargs["image_embeds"]`, the
projection already applied). The adapter's keys and values have no bias, so a row of zero
tokens adds exactly nothing: the protocol's "no reference".
"""

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from m3d.errors import InputError
from m3d.priors.diffusers_folder import check_weights, refuse_pickles

ENCODER = "image_encoder"
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)  # CLIP's image normalization
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass(frozen=True)
class AdapterFiles:
    """Where an adapter's weights and its image encoder are, checked."""

    weights: Path
    encoder: Path

    def identity(self) -> str:
        """The sha256 of the names and sizes of the weights file and the encoder's files (what
        a checkpoint records beside the pipeline's own)."""
        listing = [(self.weights.name, self.weights.stat().st_size)]
        listing += [
            (f.name, f.stat().st_size) for f in sorted(self.encoder.iterdir()) if f.is_file()
        ]
        return hashlib.sha256(json.dumps(listing).encode()).hexdigest()


def adapter_files(value: str) -> AdapterFiles:
    """The adapter `ip-adapter=value` names (a folder with one weights file, or the file),
    checked before anything is loaded: safetensors weights with the adapter's tensors, and an
    image encoder beside them with safetensors weights and no pickle."""
    named = f"ip-adapter={value}"
    path = Path(value).expanduser()
    if path.is_dir():
        found = sorted(path.glob("*.safetensors"))
        if len(found) != 1:
            what = "no .safetensors weights" if not found else f"{len(found)} weights files"
            raise InputError(
                f"{named}: the folder holds {what}; name the adapter's file "
                "(ip-adapter=DIR/FILE.safetensors; m3d loads safetensors only)"
            )
        path = found[0]
    elif not path.is_file():
        raise InputError(f"{named}: no such file or folder; give an IP-Adapter folder")
    if path.suffix != ".safetensors":
        raise InputError(
            f"{named}: not a .safetensors file; m3d never loads pickled weights: convert it "
            "(safetensors.torch.save_file) or use the adapter's .safetensors release"
        )
    encoder = path.parent / ENCODER
    if not (encoder / "config.json").is_file():
        raise InputError(
            f"{named}: no image encoder beside it ({encoder}/config.json); put the CLIP image "
            f"encoder the adapter was trained with in {ENCODER}/"
        )
    refuse_pickles(encoder, [])
    check_weights(encoder)
    _check_adapter_tensors(path)
    return AdapterFiles(path, encoder)


def _check_adapter_tensors(path: Path) -> None:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(path, "pt") as opened:
            keys = list(opened.keys())
    except (SafetensorError, OSError) as error:
        raise InputError(f"{path}: not a readable safetensors file ({error})") from None
    for prefix in ("image_proj.", "ip_adapter."):
        if not any(k.startswith(prefix) for k in keys):
            raise InputError(f"{path}: no {prefix}* tensors; not an IP-Adapter weights file")


class IPAdapter(nn.Module):
    """A loaded adapter: the CLIP image encoder and the adapter's projection, which turn
    reference images into the tokens the adapted U-Net reads (`tokens`)."""

    def __init__(self, encoder: nn.Module, projection: nn.Module, hidden_states: bool) -> None:
        super().__init__()
        self.encoder, self.projection, self.hidden_states = encoder, projection, hidden_states
        self.image_size = int(encoder.config.image_size)
        with torch.no_grad():  # (T, D) of the tokens the U-Net reads
            shape = (1, 3, self.image_size, self.image_size)
            self.projection_shape = tuple(self.tokens(torch.zeros(shape)).shape[1:])

    @torch.no_grad()
    def tokens(self, images: Tensor) -> Tensor:
        """(B, T, D) tokens of images in [0, 1]: centre-cropped square, resized to CLIP's
        size, normalized as CLIP was trained, embedded, projected."""
        side = min(images.shape[-2:])
        top, left = (images.shape[-2] - side) // 2, (images.shape[-1] - side) // 2
        square = images[..., top : top + side, left : left + side]
        size = (self.image_size, self.image_size)
        pixels = F.interpolate(square, size=size, mode="bicubic", align_corners=False).clamp(0, 1)
        mean = torch.tensor(CLIP_MEAN, device=pixels.device).view(1, 3, 1, 1)
        std = torch.tensor(CLIP_STD, device=pixels.device).view(1, 3, 1, 1)
        parameter = next(self.encoder.parameters())
        pixels = ((pixels - mean) / std).to(parameter.device, parameter.dtype)
        if self.hidden_states:  # the plus adapters read CLIP's penultimate hidden states
            embedded = self.encoder(pixels, output_hidden_states=True).hidden_states[-2]
        else:
            embedded = self.encoder(pixels).image_embeds
        return self.projection(embedded)


def load_ip_adapter(files: AdapterFiles, unet: nn.Module) -> IPAdapter:
    """Put the adapter of `files` into a Stable Diffusion `unet` (diffusers' IP-Adapter loader,
    as its pipelines' `load_ip_adapter` calls it with the weights' state dicts), and give its
    encoder and projection (in float32 on the CPU, as loaded); the U-Net then takes projected
    tokens (the projection is applied once per run, in `tokens`)."""
    from diffusers.models.embeddings import ImageProjection
    from safetensors.torch import load_file
    from transformers import CLIPVisionModelWithProjection

    try:
        encoder = CLIPVisionModelWithProjection.from_pretrained(
            files.encoder, local_files_only=True, use_safetensors=True
        )
    except (OSError, ValueError) as error:
        raise InputError(f"{files.encoder}: cannot load the image encoder ({error})") from None
    state = {part: {} for part in ("image_proj", "ip_adapter")}
    for key, value in load_file(files.weights).items():
        part, _, rest = key.partition(".")
        if part in state:
            state[part][rest] = value
    try:
        unet._load_ip_adapter_weights([state], low_cpu_mem_usage=False)
    except (KeyError, RuntimeError, ValueError) as error:
        raise InputError(
            f"{files.weights}: does not fit this pipeline's U-Net ({type(error).__name__}: "
            f"{str(error).splitlines()[0][:200]}); use the adapter made for its Stable Diffusion"
        ) from None
    layers = unet.encoder_hid_proj.image_projection_layers
    projection = layers[0].eval().requires_grad_(False)
    layers[0] = nn.Identity()  # the U-Net takes tokens already projected
    hidden = not isinstance(projection, ImageProjection)
    return IPAdapter(encoder.eval().requires_grad_(False), projection, hidden)
