"""Which prior a `--prior` value means, and loading it.

    (nothing)        the builtin prior of the stage's space (pixel for coarse, latent for refine)
    builtin          the same, spelled out; builtin:pixel and builtin:latent pick one
    PATH             a prior file (`prior` checkpoint) from the builtin recipes or personalize
    diffusers:PATH   a diffusers pipeline folder or offline Hugging Face cache entry
                     (m3d.priors.diffusers_prior: Stable Diffusion, DeepFloyd IF stage I)
    onnx:DIR         a prior whose denoiser runs in ONNX Runtime (`m3d prior export-onnx`)

The builtin priors' weights ship inside the package (m3d/priors/builtin/weights, safetensors in
float16, written by `python -m training.ship`) and load in a fraction of a second.
"""

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from m3d.errors import InputError

SPACES = ("pixel", "latent")


@dataclass(frozen=True)
class PriorSpec:
    """A parsed `--prior` value."""

    backend: str  # builtin, file, diffusers, onnx
    target: str  # the builtin's space, or the path

    def describe(self) -> str:
        """The `--prior` value that names this prior again (a checkpoint records it)."""
        return self.target if self.backend == "file" else f"{self.backend}:{self.target}"


def parse_prior(value: str | None, space: str) -> PriorSpec:
    """The prior a `--prior` value names; `space` is what the stage needs by default."""
    if value in (None, "", "builtin"):
        return PriorSpec("builtin", space)
    if value.startswith("builtin:"):
        wanted = value.split(":", 1)[1]
        if wanted not in SPACES:
            raise InputError(
                f"--prior {value}: no such builtin prior; use builtin:pixel or builtin:latent"
            )
        return PriorSpec("builtin", wanted)
    for backend in ("diffusers", "onnx"):
        if value.startswith(f"{backend}:"):
            return PriorSpec(backend, value.split(":", 1)[1])
    return PriorSpec("file", value)


def shipped_weights(space: str) -> Path:
    """The path of the builtin prior's weights inside the installed package."""
    return Path(str(resources.files("m3d.priors.builtin") / "weights" / f"{space}.safetensors"))


def prior_ref(value: str | None, space: str):
    """What a checkpoint records of the prior it was made with: its id and weights' hash."""
    import hashlib

    from m3d.formats.manifest import PriorRef

    spec = parse_prior(value, space)
    path = shipped_weights(spec.target) if spec.backend == "builtin" else Path(spec.target)
    if spec.backend == "onnx":
        path = path / "denoiser.onnx"
    digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
    return PriorRef(spec.describe(), digest)


def load_prior(value: str | None, space: str, device: str = "cpu"):
    """The prior `--prior value` names, on `device`; errors are InputError/CheckpointError."""
    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.priors.builtin.model import load_builtin_prior

    spec = parse_prior(value, space)
    if spec.backend == "onnx":
        from m3d.priors.onnx_prior import load_onnx_prior

        return load_onnx_prior(spec.target, device)
    if spec.backend == "diffusers":
        from m3d.priors.diffusers_prior import load_diffusers_prior

        return load_diffusers_prior(spec.target, device), None
    if spec.backend == "builtin":
        path = shipped_weights(spec.target)
        if not path.is_file():
            raise InputError(
                f"the builtin {spec.target} prior's weights are missing from this installation "
                f"({path}); reinstall m3d, or pass --prior FILE"
            )
        source = spec.describe()
    else:
        path, source = spec.target, spec.target
    checkpoint = read_checkpoint_file(path, ("prior",), needed_by="--prior")
    prior = load_builtin_prior(checkpoint, source)
    return prior.to(device), checkpoint


def describe(prior, checkpoint, source: str) -> dict:
    """What `m3d prior info` reports of a loaded prior: kind, space, resolution, parameter
    count, and for a prior file its training steps and vocabulary (None: free text)."""
    from m3d.priors.builtin.text import vocabulary

    backend = parse_prior(source, prior.space).backend
    record = checkpoint.manifest.lineage[-1] if checkpoint is not None else None
    parameters = sum(p.numel() for m in prior.modules().values() for p in m.parameters())
    return {
        "prior": source,
        "kind": {"file": "builtin"}.get(backend, backend),
        "space": prior.space,
        "resolution": prior.image_size,
        "parameters": parameters,
        "trained_steps": record.iterations if record else None,
        "vocabulary": list(vocabulary()[1:]) if record else None,
    }
