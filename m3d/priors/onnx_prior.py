"""Denoisers run by ONNX Runtime: `m3d prior export-onnx` writes them, `--prior onnx:DIR` loads.

An ONNX prior folder holds:

    denoiser.onnx   the U-Net eps(x_t, t, text tokens), batch and prompt length dynamic
    prior.m3d       the prior file it came from (text encoder, autoencoder, schedule: torch);
                    absent for a diffusers pipeline, which onnx.json's source names instead
    onnx.json       {"format": "m3d-onnx-prior", "version": 1, "source": ..., "space": ...}

Score distillation never differentiates the denoiser, so the denoiser alone moves to ONNX
Runtime, which fuses the small U-Net's convolutions and normalizations better than eager torch
on a CPU (bench/onnx_sds.py, docs/performance.md); the rest of the prior, including the
autoencoder that latent SDS differentiates, stays in torch. CUDA runs use ONNX Runtime's CUDA
execution provider when the installed onnxruntime has it, otherwise its CPU one.
"""

import json
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from m3d.errors import InputError

FORMAT, VERSION = "m3d-onnx-prior", 1
FILES = ("denoiser.onnx", "prior.m3d", "onnx.json")


def export_onnx(prior, prior_bytes: bytes | None, source: str, folder: Path) -> None:
    """Write `prior`'s denoiser as ONNX into `folder` (which must exist), with its prior file
    (None for a diffusers pipeline: `source` is then its `diffusers:` value)."""
    import warnings

    denoiser = prior.denoiser
    channels, size = _denoised_shape(prior)
    embedding = prior.encode_prompts(["a red cube"], [""])
    text = torch.cat([embedding.cond, embedding.uncond]).detach().float()
    example = (torch.zeros(2, channels, size, size), torch.tensor([500, 500]), text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            denoiser.eval(), example, str(folder / "denoiser.onnx"),
            input_names=["noisy", "t", "text"], output_names=["eps"],
            dynamic_axes={"noisy": {0: "batch", 2: "height", 3: "width"}, "t": {0: "batch"},
                          "text": {0: "batch", 1: "tokens"}, "eps": {0: "batch"}},
            opset_version=17, dynamo=False,
        )  # fmt: skip
    if prior_bytes is not None:
        (folder / "prior.m3d").write_bytes(prior_bytes)
    manifest = {"format": FORMAT, "version": VERSION, "source": source, "space": prior.space}
    (folder / "onnx.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


class OnnxDenoiser(nn.Module):
    """The denoiser as an ONNX Runtime session, behind the U-Net's call signature (no grad)."""

    def __init__(self, path: Path, device: str = "cpu", threads: int | None = None) -> None:
        super().__init__()
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        # Idle ONNX Runtime threads would spin and steal the cores torch needs next (the
        # autoencoder's backward of a latent SDS step): 0.67x torch's speed instead of 1.3x.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        providers = ["CPUExecutionProvider"]
        if str(device).startswith("cuda") and (
            "CUDAExecutionProvider" in onnxruntime.get_available_providers()
        ):
            providers.insert(0, "CUDAExecutionProvider")
        self.session = onnxruntime.InferenceSession(str(path), options, providers=providers)
        self.providers = self.session.get_providers()

    def forward(self, noisy: Tensor, t: Tensor, text: Tensor) -> Tensor:
        inputs = {
            "noisy": _array(noisy, np.float32),
            "t": _array(t, np.int64),
            "text": _array(text, np.float32),
        }
        (eps,) = self.session.run(["eps"], inputs)
        return torch.from_numpy(eps).to(device=noisy.device, dtype=noisy.dtype)


def load_onnx_prior(folder: str, device: str = "cpu"):
    """The prior of an ONNX prior folder, its denoiser an `OnnxDenoiser`; and its prior file."""
    from m3d.formats.checkpoint import read_checkpoint_file as read_checkpoint
    from m3d.priors.builtin.model import load_builtin_prior

    root = Path(folder)
    if not root.is_dir():
        raise InputError(
            f"--prior onnx:{folder}: no such folder; write one with `m3d prior export-onnx -o DIR`"
        )
    missing = [name for name in FILES if not (root / name).is_file()]
    manifest = {} if "onnx.json" in missing else _manifest(root / "onnx.json")
    source = str(manifest.get("source", ""))
    if source.startswith("diffusers:") and "prior.m3d" in missing:
        missing.remove("prior.m3d")  # the pipeline folder stands in for it
    if missing:
        raise InputError(
            f"--prior onnx:{folder}: not an m3d ONNX prior folder (missing {', '.join(missing)}); "
            "write one with `m3d prior export-onnx -o DIR`"
        )
    if source.startswith("diffusers:"):
        from m3d.priors.diffusers_prior import load_diffusers_prior

        prior, checkpoint = load_diffusers_prior(source[len("diffusers:") :], device), None
    else:
        checkpoint = read_checkpoint(str(root / "prior.m3d"), ("prior",), needed_by="--prior onnx:")
        prior = load_builtin_prior(checkpoint, str(root / "prior.m3d")).to(device)
    prior.denoiser = OnnxDenoiser(root / "denoiser.onnx", device)
    return prior, checkpoint


def _denoised_shape(prior) -> tuple[int, int]:
    """Channels and side of what the denoiser sees: a latent prior's latents, else the image."""
    if prior.space == "latent":
        return prior.latent_shape[0], prior.latent_shape[-1]
    return 3, prior.image_size


def _manifest(path: Path) -> dict:
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise InputError(f"{path}: not valid JSON ({error})") from None
    found = (manifest.get("format"), manifest.get("version")) if isinstance(manifest, dict) else ()
    if found != (FORMAT, VERSION):
        raise InputError(f"{path}: not a version-{VERSION} {FORMAT} manifest; export it again")
    return manifest


def _array(tensor: Tensor, dtype) -> np.ndarray:
    return np.ascontiguousarray(tensor.detach().cpu().numpy().astype(dtype, copy=False))
