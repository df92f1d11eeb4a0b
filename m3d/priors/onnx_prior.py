"""Denoisers run by ONNX Runtime: `m3d prior export-onnx` writes them, `--prior onnx:DIR` loads.

The folder's files and its onnx.json live in m3d.formats.onnx_folder.

Score distillation never differentiates the denoiser, so the denoiser alone moves to ONNX
Runtime, which fuses the small U-Net's convolutions and normalizations better than eager torch
on a CPU (bench/onnx_sds.py, docs/performance.md); the rest of the prior, including the
autoencoder that latent SDS differentiates, stays in torch. CUDA runs use ONNX Runtime's CUDA
execution provider when the installed onnxruntime has it, otherwise its CPU one.
"""

import io
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from m3d.errors import InputError
from m3d.formats.onnx_folder import check_denoiser, invalid_model, manifest_bytes, read_onnx_folder
from m3d.priors.builtin.reference import REFERENCE_SIZE


def onnx_files(value: str | None) -> dict[str, bytes]:
    """The ONNX prior folder's files (name: bytes) for the prior `--prior value` names."""
    from m3d.priors.load import load_prior, parse_prior, shipped_weights

    spec = parse_prior(value, "pixel")
    if spec.backend == "onnx":
        raise InputError(f"--prior {value}: is already an ONNX prior")
    prior, _ = load_prior(value, "pixel")
    prior_bytes = None  # a diffusers folder stays where it is; onnx.json names it
    if spec.backend != "diffusers":
        source = shipped_weights(spec.target) if spec.backend == "builtin" else Path(spec.target)
        prior_bytes = source.read_bytes()
    return export_onnx(prior, prior_bytes, spec.describe())


def export_onnx(prior, prior_bytes: bytes | None, source: str) -> dict[str, bytes]:
    """The ONNX prior folder's files (name: bytes) for `prior`'s denoiser, with its prior file
    (None for a diffusers pipeline: `source` is then its `diffusers:` value)."""
    import warnings

    denoiser = prior.denoiser
    channels, size = _denoised_shape(prior)
    embedding = prior.encode_prompts(["a red cube"], [""])
    text = torch.cat([embedding.cond, embedding.uncond]).detach().float()
    example = (torch.zeros(2, channels, size, size), torch.tensor([500, 500]), text)
    names = ["noisy", "t", "text"]
    axes = {
        "noisy": {0: "batch", 2: "height", 3: "width"},
        "t": {0: "batch"},
        "text": {0: "batch", 1: "tokens"},
        "eps": {0: "batch"},
    }
    if prior.camera_aware or prior.image_conditioned:  # later inputs: rows of zeros are none
        example, names, axes = (*example, COARSE_EXAMPLE), [*names, "camera"], axes | CAMERA_AXES
    if prior.image_conditioned:
        images = torch.rand(2, 3, REFERENCE_SIZE, REFERENCE_SIZE)
        tokens = prior.encode_references(images).detach()
        example, names = (*example, tokens), [*names, "reference"]
        axes |= {"reference": {0: "batch"}}
    onnx = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            denoiser.eval(),
            example,
            onnx,
            input_names=names,
            output_names=["eps"],
            dynamic_axes=axes,
            opset_version=17,
            dynamo=False,
        )
    files = {"denoiser.onnx": onnx.getvalue()}
    if prior_bytes is not None:
        files["prior.m3d"] = prior_bytes
    files["onnx.json"] = manifest_bytes(source, prior.space)
    return files


COARSE_EXAMPLE = torch.tensor([[30.0, 0.0, 1.75, 1.0], [30.0, 90.0, 1.75, 1.0]])
"""Two cameras the export traces a camera-aware denoiser with."""
CAMERA_AXES = {"camera": {0: "batch"}}


class OnnxDenoiser(nn.Module):
    """The denoiser as an ONNX Runtime session, behind the U-Net's call signature (no grad).

    A file that is no ONNX model, or whose external data lies outside its folder, is an
    InputError naming it, raised before ONNX Runtime reads anything else."""

    def __init__(self, path: Path, device: str = "cpu", threads: int | None = None) -> None:
        super().__init__()
        import onnxruntime

        check_denoiser(path)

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
        try:
            self.session = onnxruntime.InferenceSession(str(path), options, providers=providers)
        except _load_errors() as error:
            raise invalid_model(Path(path), error) from None
        self.providers = self.session.get_providers()
        self.inputs = {i.name: i for i in self.session.get_inputs()}

    def forward(
        self,
        noisy: Tensor,
        t: Tensor,
        text: Tensor,
        camera: Tensor | None = None,
        reference: Tensor | None = None,
    ) -> Tensor:
        inputs = {
            "noisy": _array(noisy, np.float32),
            "t": _array(t, np.int64),
            "text": _array(text, np.float32),
        }
        if "camera" in self.inputs:  # no camera: rows at distance 0
            camera = torch.zeros(len(noisy), 4) if camera is None else camera
            inputs["camera"] = _array(camera, np.float32)
        if "reference" in self.inputs:  # no reference: rows of zeros
            _, tokens, width = self.inputs["reference"].shape
            reference = torch.zeros(len(noisy), tokens, width) if reference is None else reference
            inputs["reference"] = _array(reference, np.float32)
        (eps,) = self.session.run(["eps"], inputs)
        return torch.from_numpy(eps).to(device=noisy.device, dtype=noisy.dtype)


def load_onnx_prior(folder: str, device: str = "cpu"):
    """The prior of an ONNX prior folder, its denoiser an `OnnxDenoiser`; and its prior file."""
    from m3d.formats.checkpoint import read_checkpoint_file as read_checkpoint
    from m3d.priors.builtin.model import load_builtin_prior

    found = read_onnx_folder(folder)
    if found.pipeline is not None:
        from m3d.priors.diffusers_prior import load_diffusers_prior

        prior, checkpoint = load_diffusers_prior(found.pipeline, device), None
    else:
        checkpoint = read_checkpoint(str(found.prior_file), ("prior",), needed_by="--prior onnx:")
        prior = load_builtin_prior(checkpoint, str(found.prior_file)).to(device)
    denoiser = OnnxDenoiser(found.denoiser, device)
    for name, needed in (("camera", prior.camera_aware), ("reference", prior.image_conditioned)):
        if (name in denoiser.inputs) != needed and (name != "camera" or needed):
            has = "has" if name in denoiser.inputs else "has no"
            raise InputError(
                f"{found.denoiser}: {has} {name} input, unlike its prior; export the folder "
                "again with `m3d prior export-onnx`"
            )
    prior.denoiser = denoiser
    return prior, checkpoint


def _load_errors() -> tuple[type[Exception], ...]:
    """What ONNX Runtime raises for a model file it cannot load (not for a failing device)."""
    from onnxruntime.capi import onnxruntime_pybind11_state as state

    names = ("Fail", "InvalidArgument", "InvalidGraph", "InvalidProtobuf", "NoModel")
    names += ("NoSuchFile", "NotImplemented")
    return tuple(getattr(state, name) for name in names if hasattr(state, name))


def _denoised_shape(prior) -> tuple[int, int]:
    """Channels and side of what the denoiser sees: a latent prior's latents, else the image."""
    if prior.space == "latent":
        return prior.latent_shape[0], prior.latent_shape[-1]
    return 3, prior.image_size


def _array(tensor: Tensor, dtype) -> np.ndarray:
    return np.ascontiguousarray(tensor.detach().cpu().numpy().astype(dtype, copy=False))
