"""A diffusers pipeline folder, found and checked before anything in it is loaded.

A folder is refused, with the file it is about, when
- any file in it (recursively; symlinked folders inside are not followed, but every component
  folder m3d opens is searched wherever it lives) is a pickle (.bin, .pt, .pth, .ckpt, .pkl):
  m3d never loads one, and refusing the folder means no library can fall back to one;
- `model_index.json` maps a component m3d loads to a class other than the known ones for it
  (the index chooses each component's class, so it must not choose a model for the tokenizer);
- a component's `.safetensors` file is not a readable safetensors file.
"""

import json
import os
import re
from pathlib import Path

from m3d.errors import InputError
from m3d.formats import json_text

LATENT_PIPELINES = ("StableDiffusionPipeline",)
PIXEL_PIPELINES = ("IFPipeline",)
NEEDS = {
    "latent": ("unet", "vae", "text_encoder", "tokenizer", "scheduler"),
    "pixel": ("unet", "text_encoder", "tokenizer", "scheduler"),
}
SCHEDULERS = (
    "DDPMScheduler",
    "DDIMScheduler",
    "PNDMScheduler",
    "EulerDiscreteScheduler",
    "EulerAncestralDiscreteScheduler",
    "HeunDiscreteScheduler",
    "DPMSolverMultistepScheduler",
    "DPMSolverSinglestepScheduler",
    "KDPM2DiscreteScheduler",
    "KDPM2AncestralDiscreteScheduler",
    "UniPCMultistepScheduler",
    "DEISMultistepScheduler",
    "LCMScheduler",
)
CLASSES = {  # component: (library, the classes m3d loads it as)
    "unet": ("diffusers", ("UNet2DConditionModel",)),
    "vae": ("diffusers", ("AutoencoderKL",)),
    "text_encoder": ("transformers", ("CLIPTextModel", "T5EncoderModel")),
    "tokenizer": (
        "transformers",
        ("CLIPTokenizer", "CLIPTokenizerFast", "T5Tokenizer", "T5TokenizerFast"),
    ),
    "scheduler": ("diffusers", SCHEDULERS),
}
WEIGHTS = ("unet", "vae", "text_encoder")  # the components with tensors, all safetensors
PICKLES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")
_COMPONENT = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")  # a folder name, never .. or a path


def resolve_folder(target: str, allow_download: bool = False) -> Path:
    """The pipeline folder `target` names: a path, or a Hugging Face id in the cache."""
    path = Path(target).expanduser()
    if path.exists():
        if not path.is_dir():
            raise InputError(f"--prior diffusers:{target}: is a file; give a pipeline folder")
        return path
    if target.startswith((".", "/", "~")) or target.count("/") != 1:
        raise InputError(
            f"--prior diffusers:{target}: no such folder (and not a Hugging Face id org/name)"
        )
    from huggingface_hub import constants, snapshot_download

    try:
        return Path(snapshot_download(target, local_files_only=not allow_download))
    except Exception as error:  # the hub raises several types for a cache miss
        raise InputError(
            f"--prior diffusers:{target}: not in the offline Hugging Face cache "
            f"({constants.HF_HUB_CACHE}; {type(error).__name__}). On a machine with internet run "
            f"`huggingface-cli download {target}` and copy the cache folder here, or pass "
            "--allow-download"
        ) from None


def pipeline_space(folder: Path, name: str) -> tuple[str, dict]:
    """`pixel` or `latent` for the pipeline in `folder`, and its model_index.json, once the
    folder has passed every check above."""
    index_file = folder / "model_index.json"
    if not index_file.is_file():
        raise InputError(
            f"--prior diffusers:{name}: {folder} is not a diffusers pipeline folder "
            "(no model_index.json)"
        )
    try:
        index = json_text.loads(index_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{index_file}: not valid JSON ({error})") from None
    kind = index.get("_class_name", "?") if isinstance(index, dict) else "?"
    if kind in LATENT_PIPELINES:
        space = "latent"
    elif kind in PIXEL_PIPELINES:
        space = "pixel"
    else:
        raise InputError(
            f"--prior diffusers:{name}: a {kind}, which m3d cannot use as a prior; use a Stable "
            "Diffusion 1.x/2.x pipeline (latent: refine, edit) or DeepFloyd IF stage I (pixel: "
            "coarse)"
        )
    missing = [c for c in NEEDS[space] if not (folder / c).is_dir() or c not in index]
    if missing:
        raise InputError(
            f"--prior diffusers:{name}: the {kind} in {folder} lacks its {', '.join(missing)} "
            "component; download the whole pipeline"
        )
    refuse_pickles(folder, [folder / c for c in NEEDS[space]])
    for component in NEEDS[space]:
        check_class(index_file, component, index[component])
    for component in WEIGHTS:
        if component in NEEDS[space]:
            check_weights(folder / component)
    return space, index


def pipeline_identity(folder: Path, name: str) -> str:
    """The sha256 of what identifies the pipeline in `folder`: its model_index.json and the
    names and sizes of the files in the component folders the index names (one level each).
    Nothing else is looked at: a folder without model_index.json (`diffusers:/`) is refused
    before any listing."""
    import hashlib

    index_file = folder / "model_index.json"
    if not index_file.is_file():
        raise InputError(
            f"--prior diffusers:{name}: {folder} is not a diffusers pipeline folder "
            "(no model_index.json)"
        )
    raw = index_file.read_bytes()
    try:
        index = json_text.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{index_file}: not valid JSON ({error})") from None
    named = index if isinstance(index, dict) else {}
    components = sorted(k for k in named if _COMPONENT.fullmatch(k) and (folder / k).is_dir())
    listing = [
        (f"{component}/{entry.name}", entry.stat().st_size)
        for component in components
        for entry in sorted((folder / component).iterdir())
        if entry.is_file()
    ]
    return hashlib.sha256(raw + json.dumps(listing).encode()).hexdigest()


def refuse_pickles(folder: Path, components: list[Path]) -> None:
    """Refuse `folder` if it, or a component folder m3d opens, holds a pickle file."""
    for top in [folder, *components]:
        for parent, _, files in os.walk(top, followlinks=False):
            for file in sorted(files):
                if file.lower().endswith(PICKLES):
                    raise InputError(
                        f"{Path(parent) / file}: a pickle file in a diffusers folder; m3d never "
                        "loads pickles: remove it, or convert it to safetensors (diffusers' or "
                        "transformers' save_pretrained(safe_serialization=True))"
                    )


def check_class(index_file: Path, component: str, entry) -> None:
    """The class model_index.json gives `component` must be one m3d knows for it."""
    library, known = CLASSES[component]
    if not (isinstance(entry, list) and len(entry) == 2 and entry[0] == library) or (
        entry[1] not in known
    ):
        raise InputError(
            f"{index_file}: the {component} component is {entry!r}; m3d loads it only as "
            f"{library} {' or '.join(known)}"
        )


def check_weights(component: Path) -> None:
    """A component with tensors has safetensors weights, each with a readable header."""
    files = sorted(component.glob("*.safetensors"))
    if not files:
        raise InputError(
            f"{component}: no .safetensors weights; m3d never loads pickled weights "
            "(.bin, .ckpt): convert them with diffusers' or transformers' save_pretrained"
            "(safe_serialization=True)"
        )
    from safetensors import SafetensorError, safe_open

    for file in files:
        try:
            with safe_open(file, "pt") as opened:
                opened.keys()
        except (SafetensorError, OSError) as error:
            raise InputError(
                f"{file}: not a readable safetensors file ({error}); download or convert the "
                "weights again"
            ) from None
