"""Which prior a `--prior` value means, and loading it.

    (nothing)        the builtin prior of the stage's space (pixel for coarse, latent for refine)
    builtin          the same, spelled out; builtin:pixel and builtin:latent pick one
    PATH             a prior file (`prior` checkpoint) from the builtin recipes, or from
                     personalize (its part of the stage's space: m3d.priors.personal)
    diffusers:PATH   a diffusers pipeline folder or offline Hugging Face cache entry
                     (m3d.priors.diffusers_prior: Stable Diffusion, DeepFloyd IF stage I)
    onnx:DIR         a prior whose denoiser runs in ONNX Runtime (`m3d prior export-onnx`)

The builtin priors' weights ship inside the package (m3d/priors/builtin/weights, safetensors in
float16, written by `python -m training.ship`) and load in a fraction of a second.

A stage takes a `LoadedPrior` (`open_prior`): the prior with the `--prior` value that names it
and what a checkpoint records of it.

`--resume` loads the prior given on its command line, or the one its checkpoint records only when
that is a builtin prior with the recorded weights (`resume_prior`): a checkpoint never makes m3d
open a file or folder it names.
"""

import hashlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from m3d.errors import InputError
from m3d.formats.checkpoint import read_checkpoint_file
from m3d.formats.manifest import PriorRef
from m3d.priors.builtin.model import BuiltinPrior, load_builtin_prior
from m3d.priors.builtin.text import vocabulary
from m3d.priors.diffusers_folder import pipeline_identity
from m3d.priors.diffusers_prior import load_diffusers_prior, parse_options
from m3d.priors.ip_adapter import adapter_files
from m3d.priors.onnx_prior import load_onnx_prior
from m3d.priors.personal import is_personal, load_personal, parts_of
from m3d.priors.protocol import Prior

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


def prior_ref(value: str | None, space: str) -> PriorRef:
    """What a checkpoint records of the prior it was made with: its id and weights' hash (a
    pipeline folder's `pipeline_identity`; None for what is not here to hash, such as a
    Hugging Face id). Only the files a prior of its kind holds are read: a folder given as a
    prior file, an ONNX folder without its denoiser and a folder that is no pipeline are
    InputErrors, found without walking them."""
    spec = parse_prior(value, space)
    path = shipped_weights(spec.target) if spec.backend == "builtin" else Path(spec.target)
    if spec.backend == "diffusers":
        target, _, adapter = parse_options(spec.target)
        folder = Path(target).expanduser()
        digest = pipeline_identity(folder, spec.target) if folder.is_dir() else None
        if digest is not None and adapter is not None:  # the IP-Adapter's files too
            both = digest + adapter_files(adapter).identity()
            digest = hashlib.sha256(both.encode()).hexdigest()
        return PriorRef(spec.describe(), digest)
    if spec.backend == "onnx" and path.is_dir():
        path = path / "denoiser.onnx"
        if not path.is_file():
            raise InputError(
                f"--prior {spec.describe()}: not an m3d ONNX prior folder (no denoiser.onnx); "
                "write one with `m3d prior export-onnx -o DIR`"
            )
    if spec.backend == "file" and path.is_dir():
        raise InputError(
            f"--prior {value}: is a folder, not a prior file (a pipeline folder is "
            "diffusers:PATH, an exported ONNX prior onnx:DIR)"
        )
    digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
    return PriorRef(spec.describe(), digest)


BUILTIN_IDS = ("builtin", "builtin:pixel", "builtin:latent")
STAGES = {"pixel": "coarse", "latent": "refine"}


def resume_prior(
    recorded: PriorRef | None, given: str | None, space: str, option: str = "--prior"
) -> str | None:
    """The `--prior` value a `--resume` run loads, or None for the builtin prior of `space`.

    `recorded` is the checkpoint's PriorRef (or None), `given` the command line's `option`
    (--prior; --pixel-prior for the pixel prior beside a latent one). A
    checkpoint never chooses what m3d opens: a given prior is loaded if its weights' hash is the
    recorded one (or none is recorded); without one, only a recorded builtin prior of `space`
    whose shipped weights are the recorded ones is reloaded. A recorded file, onnx: or diffusers:
    prior is refused with a message saying to pass --prior."""
    if given is not None:
        if recorded is not None and recorded.sha256 is not None:
            _check_same_weights(recorded, given, space, f"{option} {given}")
        return given
    if recorded is None:
        return None
    if recorded.id not in BUILTIN_IDS:
        raise InputError(
            f"--resume: the run was made with the prior {recorded.id!r}; m3d does not open a "
            f"prior because a checkpoint names it: pass {option} explicitly to continue the run "
            "(the same prior, if you trust it)"
        )
    wanted = parse_prior(recorded.id, space).target
    if wanted != space:
        raise InputError(
            f"--resume: the run was made with {recorded.id}, but {STAGES[space]} needs a "
            f"{space} prior; pass {option} explicitly to continue it"
        )
    if recorded.sha256 is not None:
        _check_same_weights(recorded, recorded.id, space, f"this installation's {recorded.id}")
    return recorded.id


def _check_same_weights(recorded: PriorRef, value: str, space: str, named: str) -> None:
    """Refuse to continue a run with weights other than the recorded ones."""
    spec = parse_prior(value, space)
    if spec.backend == "file" and not Path(spec.target).is_file():
        return  # loading it says what is wrong
    try:
        digest = prior_ref(value, space).sha256
    except InputError:  # a folder that is no prior of its kind: no weights to compare
        digest = None
    if digest != recorded.sha256:
        raise InputError(
            f"--resume: the run was made with {recorded.id} (weights sha256 "
            f"{recorded.sha256[:12]}…), but {named} has "
            f"{'no weights file to compare' if digest is None else f'weights {digest[:12]}…'}; "
            "continue it with the prior it was made with, or start a new run"
        )


def load_prior(value: str | None, space: str, device: str = "cpu"):
    """The prior `--prior value` names, on `device`; errors are InputError/CheckpointError."""
    spec = parse_prior(value, space)
    if spec.backend == "onnx":
        return load_onnx_prior(spec.target, device)
    if spec.backend == "diffusers":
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
    if is_personal(checkpoint):  # m3d personalize: one file, a part for each space
        return load_personal(checkpoint, source, space, device), checkpoint
    prior = load_builtin_prior(checkpoint, source)
    return prior.to(device), checkpoint


@dataclass(frozen=True)
class LoadedPrior:
    """A prior as a stage takes it: the model, the `--prior` value that named it (None: the
    builtin prior of its space) and what a checkpoint records of it."""

    model: Prior
    value: str | None
    ref: PriorRef

    @property
    def name(self) -> str:
        """How messages name it, as `--prior` does."""
        return self.value or "builtin"


def open_prior(value: str | None, space: str, device: str = "cpu") -> LoadedPrior:
    """The prior `--prior value` names (`space`: the stage's, for no value), on `device`."""
    model, _ = load_prior(value, space, device)
    return LoadedPrior(model, value, prior_ref(value, space))


def pixel_companion(value: str | None) -> str | None:
    """The `--prior` value of the pixel prior that comes with the latent prior `value`: the
    builtin pixel prior for the builtin latent one, a personalized file's own pixel part; None
    for any other prior (a diffusers, ONNX or builtin-recipe latent prior, or a pixel prior)."""
    spec = parse_prior(value, "latent")
    if spec.backend == "builtin":
        return "builtin:pixel" if spec.target == "latent" else None
    if spec.backend != "file" or not Path(spec.target).is_file():
        return None
    checkpoint = read_checkpoint_file(spec.target, ("prior",), needed_by="--prior")
    pixel = is_personal(checkpoint) and "pixel" in parts_of(checkpoint, spec.target)
    return spec.target if pixel else None


def describe(prior, checkpoint, source: str) -> dict:
    """What `m3d prior info` reports of a loaded prior: kind, space, resolution, parameter
    count, and for a prior file its training steps and vocabulary (None: free text)."""
    backend = parse_prior(source, prior.space).backend
    record = checkpoint.manifest.lineage[-1] if checkpoint is not None else None
    parameters = sum(p.numel() for m in prior.modules().values() for p in m.parameters())
    tokens = prior.config.tokens if isinstance(prior, BuiltinPrior) else ()  # identifiers added
    return {
        "prior": source,
        "kind": {"file": "builtin"}.get(backend, backend),
        "space": prior.space,
        "resolution": prior.image_size,
        "parameters": parameters,
        "trained_steps": record.iterations if record else None,
        "vocabulary": [*vocabulary()[1:], *tokens] if record or tokens else None,
    }
