"""Stage configs: one flat frozen dataclass per stage, presets as plain values.

The docstring under each field is its ``--help`` text (`field_docs`), and a field's bounds and
choices are declared on its type (``Annotated[int, Between(1)]``, ``Annotated[str,
OneOf(...)]``): the commands' options are generated from them (m3d.cli.options) and every
config is checked against them (`check`), from the command line, from Python and when read
back from a checkpoint. The coarse and refine configs extend `CameraDistribution`, so a config
is itself the camera distribution of its stage. A stage records `config_to_dict(cfg)` in its
output's lineage; a later run reads it back with `config_from_dict`, which refuses unknown keys,
wrong types and values out of bounds instead of guessing.

Presets: ``paper`` holds the paper's numbers (GPU, real diffusers priors); ``cpu`` is the same
method scaled for a 2-core CPU and the builtin priors (docs/configs.md, docs/performance.md).
"""

import ast
import dataclasses
import functools
import inspect
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Annotated, Any

from m3d.errors import CheckpointError, InputError
from m3d.render.camera_distribution import CameraDistribution, Range


@dataclass(frozen=True)
class Between:
    """Bounds of a number field (inclusive; None: unbounded)."""

    low: int | float | None = None
    high: int | float | None = None

    def check(self, value: int | float) -> str | None:
        if self.low is not None and value < self.low:
            return f"at least {self.low:g}"
        if self.high is not None and value > self.high:
            return f"at most {self.high:g}"
        return None


@dataclass(frozen=True)
class OneOf:
    """The values a string field takes."""

    choices: tuple[str, ...]

    def check(self, value: str) -> str | None:
        return None if value in self.choices else f"one of {', '.join(self.choices)}"


@dataclass(frozen=True)
class AutoOrNumber:
    """'auto', or a finite number written as a string."""

    def check(self, value: str) -> str | None:
        try:
            ok = value == "auto" or math.isfinite(float(value))
        except ValueError:
            ok = False
        return None if ok else "'auto' or a number, e.g. 1.5"


Count = Annotated[int, Between(1)]
Size = Annotated[int, Between(8, 4096)]
Positive = Annotated[float, Between(0.0)]
Guidance = Annotated[float, Between(0.0)] | None
Weighting = Annotated[str, OneOf(("uniform", "sigma2", "one-minus-alpha-bar"))]


@dataclass(frozen=True)
class CoarseConfig(CameraDistribution):
    """The coarse stage: hash-grid neural field optimized with SDS from a pixel prior."""

    iters: Count = 5000
    """Optimization iterations."""
    batch: Annotated[int, Between(1, 4096)] = 32
    """Views rendered per iteration."""
    resolution: Size = 64
    """Rendered image size in pixels (square)."""
    lr: Positive = 1e-2
    """Adam learning rate."""
    background_lr_scale: Positive = 0.1
    """Learning-rate multiplier of the environment-map background."""
    hash_levels: Annotated[int, Between(1, 32)] = 16
    """Hash-grid levels."""
    hash_log2_size: Annotated[int, Between(4, 24)] = 19
    """log2 of the entries per hash-grid level."""
    hash_features: Annotated[int, Between(1, 8)] = 4
    """Features per hash-grid entry."""
    hash_min_resolution: Annotated[int, Between(1, 65536)] = 16
    """Resolution of the coarsest hash-grid level."""
    hash_max_resolution: Annotated[int, Between(1, 65536)] = 4096
    """Resolution of the finest hash-grid level (levels grow exponentially)."""
    mlp_hidden: Annotated[int, Between(1, 1024)] = 32
    """Hidden units of the density/albedo and normal MLPs."""
    background_hidden: Annotated[int, Between(1, 1024)] = 16
    """Hidden units of the environment-map MLP."""
    bound_radius: Annotated[float, Between(0.01, 1000.0)] = 2.0
    """Radius of the bounding sphere of the scene."""
    density_bias_scale: float = 10.0
    """Scale of the pre-activation density bias: scale * (1 - distance / radius)."""
    density_bias_radius: float = 0.5
    """Radius of the pre-activation density bias."""
    occupancy_resolution: Annotated[int, Between(1, 1024)] = 256
    """Cells per side of the occupancy grid."""
    occupancy_init: float = 20.0
    """Initial density of every occupancy cell."""
    occupancy_update_every: Count = 10
    """Iterations between occupancy-grid updates."""
    occupancy_decay: Annotated[float, Between(0.0, 1.0)] = 0.6
    """Decay of the occupancy densities at each update."""
    samples_per_ray: Annotated[int, Between(1, 65536)] = 1024
    """Ray-marching steps per ray, before empty-space skipping."""
    guidance_scale: Guidance = None
    """Classifier-free guidance scale [default: the prior's own: builtin pixel 2, Stable
    Diffusion 100, DeepFloyd IF 20]."""
    t_range: Range = (0.02, 0.98)
    """SDS timestep range, as fractions of the diffusion schedule."""
    weighting: Weighting = "uniform"
    """SDS weighting w(t): uniform, sigma2 or one-minus-alpha-bar."""
    opacity_weight: Positive = 1e-3
    """Weight of the opacity (sparsity) regularizer (not given by the paper)."""
    albedo_warmup: Annotated[float, Between(0.0, 1.0)] = 0.2
    """Fraction of the iterations rendered albedo-only before shading starts."""
    textureless_prob: Annotated[float, Between(0.0, 1.0)] = 0.5
    """After the warm-up, chance that a view is rendered textureless (else soft-shaded)."""


@dataclass(frozen=True)
class ExtractConfig:
    """Extract: coarse density field to an SDF on a deformable tetrahedral grid."""

    grid: Annotated[int, Between(4, 512)] = 128
    """Tetrahedral grid resolution (cells per side)."""
    threshold: Annotated[str, AutoOrNumber()] = "auto"
    """Density iso-level of the surface: 'auto' or a number."""


@dataclass(frozen=True)
class RefineConfig(CameraDistribution):
    """The fine stage: DMTet mesh optimized with SDS from a latent prior."""

    iters: Count = 3000
    """Optimization iterations."""
    batch: Annotated[int, Between(1, 4096)] = 32
    """Views rendered per iteration."""
    resolution: Size = 512
    """Rendered image size in pixels (square)."""
    lr: Positive = 1e-2
    """Adam learning rate of the SDF and the deformation (not given by the paper)."""
    texture_lr: Positive = 1e-2
    """Adam learning rate of the volume texture (not given by the paper)."""
    guidance_scale: Guidance = None
    """Classifier-free guidance scale [default: the prior's own: builtin latent 5, Stable
    Diffusion 100]."""
    t_range: Range = (0.02, 0.5)
    """SDS timestep range, as fractions of the diffusion schedule."""
    weighting: Weighting = "sigma2"
    """SDS weighting w(t): uniform, sigma2 or one-minus-alpha-bar."""
    normal_consistency_weight: Positive = 10000.0
    """Weight of the angular difference between adjacent faces."""
    focal_range: Range = (1.2, 1.8)
    """Focal length range, as a multiple of the image width (close-ups)."""
    textureless_prob: Annotated[float, Between(0.0, 1.0)] = 0.5
    """Share of views shaded textureless (white albedo); the rest are soft-lit."""


@dataclass(frozen=True)
class EditConfig:
    """Prompt-based editing: fine-tune a coarse field with a new prompt and the latent prior."""

    iters: int = 2000
    """Optimization iterations (not given by the paper)."""
    batch: int = 32
    """Views rendered per iteration."""
    resolution: int = 256
    """Rendered image size in pixels (square; not given by the paper)."""
    guidance_scale: float = 100.0
    """Classifier-free guidance scale."""
    t_range: Range = (0.02, 0.5)
    """SDS timestep range, as fractions of the diffusion schedule."""


@dataclass(frozen=True)
class PersonalizeConfig:
    """DreamBooth fine-tuning of a prior on a few images of one subject."""

    iters: int = 1500
    """Fine-tuning iterations (paper: 1500 for the pixel prior, 800 for the latent prior)."""
    lr: float = 1e-5
    """Adam learning rate (paper: 1e-5 pixel prior, 1e-6 latent prior)."""
    batch: int = 1
    """Images per iteration."""


@dataclass(frozen=True)
class ExportConfig:
    """Export: surface, cleanup, decimation, UV unwrapping and texture baking."""

    texture_size: Annotated[int, Between(16, 8192)] = 1024
    """Side of the baked texture (texels)."""
    faces: Annotated[int, Between(0)] = 50000
    """Decimate to about this many faces (0: keep all)."""
    texture: bool = True
    """Bake the colour into a texture (--no-texture: geometry only, no colours)."""
    vertex_colors: bool = False
    """Colour per vertex instead of a texture."""
    texture_format: Annotated[str, OneOf(("png", "exr"))] = "png"
    """Texture file type (exr: linear half floats, .obj only)."""
    resolution: Annotated[int, Between(16, 512)] = 128
    """Grid cells per side for a field checkpoint's surface."""
    min_component: Annotated[float, Between(0.0, 1.0)] = 0.05
    """Drop loose pieces smaller than this share of the bounding-box diagonal."""


@dataclass(frozen=True)
class Presets:
    """One config per stage."""

    coarse: CoarseConfig
    extract: ExtractConfig
    refine: RefineConfig
    edit: EditConfig
    personalize: PersonalizeConfig
    export: ExportConfig


PRESETS: dict[str, Presets] = {
    "paper": Presets(
        CoarseConfig(),
        ExtractConfig(),
        RefineConfig(),
        EditConfig(),
        PersonalizeConfig(),
        ExportConfig(),
    ),
    "cpu": Presets(
        # cpu: measured by bench/coarse.py (docs/performance.md: mean IoU 0.65 in about 3 minutes).
        CoarseConfig(
            iters=400,
            batch=4,
            resolution=32,
            hash_levels=8,
            hash_log2_size=14,
            hash_features=2,
            hash_max_resolution=256,
            occupancy_resolution=64,
            occupancy_update_every=5,
            samples_per_ray=128,
            # The builtin pixel prior learned lit images only: albedo-only renders are foreign
            # to it (measured on "a red cube": IoU 0.51 with this, 0.36 with the paper's mix).
            albedo_warmup=0.0,
            textureless_prob=0.3,
        ),
        # Measured (docs/performance.md): a 300-iteration refine on a grid of 48 takes 1.5 to 3.5
        # minutes on the 2-core CPU; 128² is the builtin latent prior's resolution.
        ExtractConfig(grid=48),
        # Framed as the coarse stage frames (focal 0.7 to 1.35), not in the paper's close-ups:
        # the builtin latent prior first learned that framing only, and on close-ups it drove
        # plain colours off (a red cube's colour error 8.2 -> 14.4; 8.0 framed so; seed-0
        # fields of bench/refine.py, docs/performance.md). The shipped prior has also learned
        # close-ups (0.7 to 1.8); refine with it is measured at this framing.
        # The texture at 2e-3, not 1e-2: at 1e-2 the builtin latent prior's pull darkened bright
        # colours (docs/performance.md, "Refine on the builtin world"); the coarse colours are
        # already close, and SDS keeps nudging them.
        # The geometry at 3e-3, not 1e-2: the builtin latent prior adds little shape at 128², and
        # at 1e-2 IoU fell by up to 0.012 over the plain benchmark runs (up to 0.008 at 3e-3,
        # about 0.002 of which is the extraction itself; colours unchanged).
        RefineConfig(
            iters=300,
            batch=2,
            resolution=128,
            focal_range=(0.7, 1.35),
            lr=3e-3,
            texture_lr=2e-3,
        ),
        EditConfig(iters=200, batch=2, resolution=128),
        PersonalizeConfig(iters=400),
        ExportConfig(),
    ),
}


def default_preset(device_type: str) -> str:
    """``paper`` on a CUDA device, ``cpu`` otherwise."""
    return "paper" if device_type == "cuda" else "cpu"


def preset_config(preset: str, stage: str) -> Any:
    """The config of `stage` in `preset`; an unknown preset is an InputError."""
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
    return getattr(PRESETS[preset], stage)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready values (tuples become lists), as recorded in a checkpoint's lineage."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()}


def config_from_dict(cls: type, data: Mapping[str, Any], where: str) -> Any:
    """Rebuild a config recorded by `config_to_dict`; refuse unknown, missing or mistyped keys
    and values out of bounds."""
    hints = _hints(cls)
    names = {f.name for f in fields(cls)}
    unknown, missing = sorted(set(data) - names), sorted(names - set(data))
    if unknown or missing:
        problem = f"unknown key '{unknown[0]}'" if unknown else f"no key '{missing[0]}'"
        raise CheckpointError(
            f"{where}: {cls.__name__} has {problem}; was it written by another m3d?"
        )
    try:
        return cls(**{name: coerce(data[name], hints[name], name) for name in sorted(names)})
    except InputError as error:
        raise CheckpointError(f"{where}: {error}") from None


def override(cfg: Any, values: Mapping[str, Any]) -> Any:
    """`cfg` with the given fields replaced (None means "not given"), each checked for its type
    and bounds."""
    hints = _hints(type(cfg))
    given = {k: coerce(v, hints[k], k) for k, v in values.items() if v is not None}
    return replace(cfg, **given)


def check(cfg: Any) -> Any:
    """`cfg` itself, once every field is checked for its type and bounds (InputError if not)."""
    hints = _hints(type(cfg))
    for f in fields(cfg):
        coerce(getattr(cfg, f.name), hints[f.name], f.name)
    return cfg


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def coerce(value: Any, hint: Any, name: str) -> Any:
    """Check `value` against a config field type; ints pass as floats, lists as tuples."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Annotated:
        value = coerce(value, args[0], name)
        for rule in hint.__metadata__:
            problem = rule.check(value)
            if problem:
                raise InputError(f"'{name}' must be {problem}, got {value!r}")
        return value
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        return coerce(value, next(a for a in args if a is not type(None)), name)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:  # any length
        if not isinstance(value, list | tuple):
            raise InputError(f"'{name}' must be a list of numbers, got {value!r}")
        return tuple(coerce(v, args[0], name) for v in value)
    if origin is tuple:
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise InputError(f"'{name}' must be a list of {len(args)} numbers, got {value!r}")
        return tuple(coerce(v, a, name) for v, a in zip(value, args, strict=True))
    ok = isinstance(value, hint) and not (isinstance(value, bool) and hint is not bool)
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok or (hint is float and not math.isfinite(value)):
        raise InputError(f"'{name}' must be {_TYPE_WORDS.get(hint, hint)}, got {value!r}")
    return value


_TYPE_WORDS = {int: "an integer", float: "a finite number", str: "a string", bool: "true or false"}


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass, read from its source."""
    docs = {}
    for base in reversed([c for c in cls.__mro__ if dataclasses.is_dataclass(c)]):
        docs.update(_own_field_docs(base))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    body = ast.parse(inspect.getsource(cls)).body[0].body
    docs = {}
    for node, following in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = inspect.cleandoc(following.value.value)
    return docs
