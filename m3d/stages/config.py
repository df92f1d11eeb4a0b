"""Stage configs: one flat frozen dataclass per stage, presets as plain values.

The docstring under each field is its ``--help`` text (`field_docs`), and a field's bounds and
choices are declared on its type (``Annotated[int, Between(1)]``, ``Annotated[str,
OneOf(...)]``; m3d.formats.configs): the commands' options are generated from them
(m3d.cli.options) and every config is checked against them (`check`), from the command line,
from Python and when read back from a checkpoint. The coarse and refine configs extend
`CameraDistribution`, so a config is itself the camera distribution of its stage. A stage
records `config_to_dict(cfg)` in its output's lineage; a later run reads it back with
`config_from_dict`, which refuses unknown keys, wrong types and values out of bounds instead of
guessing.

Presets: ``paper`` holds the paper's numbers (GPU, real diffusers priors); ``cpu`` is the same
method scaled for a 2-core CPU and the builtin priors (docs/configs.md, docs/performance.md).
"""

from dataclasses import dataclass, replace
from typing import Annotated, Any, ClassVar

from m3d.errors import InputError
from m3d.formats.configs import (  # noqa: F401 (the stages' configs are read and written so)
    MAX_COUNT,
    AutoOrCount,
    AutoOrNumber,
    Between,
    EachBetween,
    OneOf,
    Ordered,
    check,
    coerce,
    config_from_dict,
    config_to_dict,
    field_docs,
    override,
)
from m3d.formats.mesh_frames import ORIGINS
from m3d.priors.names import SCORES, WEIGHTINGS
from m3d.render.camera_distribution import CameraDistribution, Range

Count = Annotated[int, Between(1, MAX_COUNT)]
Size = Annotated[int, Between(8, 4096)]
Positive = Annotated[float, Between(0.0)]
Guidance = Annotated[float, Between(0.0)] | None
Weighting = Annotated[str, OneOf(WEIGHTINGS)]
Score = Annotated[str, OneOf(SCORES)]


@dataclass(frozen=True)
class StyleGuidance:
    """How reference images guide an SDS stage (--style, --reference: the paper's extended
    classifier-free guidance, docs/style.md); what the stage records of the images."""

    style_weights: Annotated[tuple[float, float], EachBetween(0.0, 1e4)] = (50.0, 50.0)
    """With --style or --reference: (w_text, w_joint), the paper's weights of the text's
    guidance and of the text-and-image guidance, of its guidance scale 100; each is scaled by
    the run's guidance_scale / 100 (50,50 at a guidance of 5: 2.5 and 2.5) [default: 50,50]."""
    style_below: Annotated[float, Between(0.0, 1.0)] = 0.5
    """With --style or --reference: the image guides only where the noise level is below this
    fraction of the schedule (0: never; 1: at every timestep)."""
    style_image: str = ""
    """The sha256 of the --style image's file (the stage fills it in; empty: none)."""
    reference_images: tuple[str, ...] = ()
    """The --reference images, as VIEW=sha256 of each file (the stage fills it in)."""

    ADDED: ClassVar[tuple[dict[str, Any], ...]] = (
        {"style_weights": None, "style_below": None, "style_image": "", "reference_images": ()},
    )


@dataclass(frozen=True)
class CoarseConfig(StyleGuidance, CameraDistribution):
    """The coarse stage: hash-grid neural field optimized with SDS (pixel or latent prior)."""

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
    random_background: Annotated[float, Between(0.0, 1.0)] = 0.0
    """Chance that a view is rendered over a random solid colour instead of the environment
    map (the map cannot then paint the object in place of the field)."""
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
    """Classifier-free guidance scale [default: the prior's own: builtin pixel 2, builtin latent
    3, Stable Diffusion 100, DeepFloyd IF 20]."""
    t_range: Annotated[Range, Ordered(0, 1)] = (0.02, 0.98)
    """SDS timestep range, as fractions of the diffusion schedule."""
    weighting: Weighting = "uniform"
    """SDS weighting w(t): uniform, sigma2 or one-minus-alpha-bar."""
    opacity_weight: Positive = 1e-3
    """Weight of the opacity (sparsity) regularizer (not given by the paper)."""
    orientation_weight: Positive = 0.0
    """Weight of DreamFusion's orientation loss: predicted normals that face away from the
    camera, weighted by their samples' compositing weights."""
    normal_tie_weight: Positive = 0.0
    """Weight of the tie between the predicted normals and the density's own (its gradient by
    central differences, at samples drawn by compositing weight)."""
    albedo_warmup: Annotated[float, Between(0.0, 1.0)] = 0.2
    """Fraction of the iterations rendered albedo-only before shading starts."""
    textureless_prob: Annotated[float, Between(0.0, 1.0)] = 0.5
    """After the warm-up, chance that a view is rendered textureless (else soft-shaded)."""
    collapse_volume: Annotated[Range, Ordered(0, 1e6)] = (0.01, 3.5)
    """Occupied volume (world units cubed; the builtin world's objects hold 0.09 to 0.9) outside
    which a field has collapsed: empty below the first, filling its bound above the second."""
    collapse_checks: Annotated[Range, Ordered(0, 1)] = (0.25, 0.5)
    """Fractions of the iterations at which the field's volume is checked for a collapse."""
    restarts: Annotated[int, Between(0, 10)] = 2
    """Times a collapsed field starts again, each with a seed derived from the last."""
    keep_collapsed: bool = False
    """Write a field whose last attempt ends collapsed anyway (exit 0), recorded as collapsed
    in its lineage; later stages refuse it (without: exit 1, nothing written)."""

    ADDED: ClassVar[tuple[dict[str, Any], ...]] = (
        *StyleGuidance.ADDED,
        {"orientation_weight": 0.0, "normal_tie_weight": 0.0, "keep_collapsed": False},
    )


@dataclass(frozen=True)
class ExtractConfig:
    """Extract: coarse density field to an SDF on a deformable tetrahedral grid."""

    grid: Annotated[int, Between(4, 512)] = 128
    """Tetrahedral grid resolution (cells per side)."""
    threshold: Annotated[str, AutoOrNumber()] = "auto"
    """Density iso-level of the surface: 'auto' or a number."""


@dataclass(frozen=True)
class RefineConfig(StyleGuidance, CameraDistribution):
    """The fine stage: DMTet mesh optimized with SDS from a latent prior."""

    ADDED: ClassVar[tuple[dict[str, Any], ...]] = (
        {"score": "sds", "interval": None, "inversion_steps": None},
        {"pixel_weight": 0.0, "pixel_guidance_scale": None, "pixel_prior": ""},
        {"random_background": 0.0},
        *StyleGuidance.ADDED,
    )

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
    t_range: Annotated[Range, Ordered(0, 1)] = (0.02, 0.5)
    """SDS timestep range, as fractions of the diffusion schedule."""
    weighting: Weighting = "sigma2"
    """SDS weighting w(t): uniform, sigma2 or one-minus-alpha-bar."""
    pixel_weight: Annotated[float, Between(0.0, 1e6)] = 40.0
    """Weight of a pixel prior's SDS beside the latent prior's (--pixel-prior: the views resized
    to its size, scored with the coarse stage's timesteps and weighting), which holds colours a
    weak latent prior drifts; 0 when no pixel prior comes with the latent one (docs/refine.md)."""
    pixel_guidance_scale: Guidance = None
    """Guidance of that pixel prior's SDS [default: the prior's own beside a latent prior:
    builtin pixel 3]."""
    pixel_prior: str | None = None
    """The pixel prior that scored beside the latent one, as --pixel-prior names it (the stage
    fills it in; empty: none)."""
    score: Score = "sds"
    """Score distillation: sds (fresh noise at every draw, the paper's) or ism (interval score
    matching: the noise comes from the view's own DDIM inversion, so the same surface is pulled
    towards the same detail from draw to draw)."""
    interval: Annotated[int, Between(0, 999)] = 50
    """ism: timesteps between the inverted latent and the scored one."""
    inversion_steps: Annotated[int, Between(1, 100)] = 3
    """ism: DDIM inversion steps from the view up to the inverted latent."""
    normal_consistency_weight: Positive = 10000.0
    """Weight of the angular difference between adjacent faces."""
    focal_range: Annotated[Range, Ordered(0.01, 100)] = (1.2, 1.8)
    """Focal length range, as a multiple of the image width (close-ups)."""
    textureless_prob: Annotated[float, Between(0.0, 1.0)] = 0.5
    """Share of views shaded textureless (white albedo); the rest are soft-lit."""
    random_background: Annotated[float, Between(0.0, 1.0)] = 0.0
    """Chance that a view is rendered over a random solid colour instead of the coarse
    environment map (a prior that learned such backgrounds judges colours against them)."""


@dataclass(frozen=True)
class EditConfig(StyleGuidance, CameraDistribution):
    """Prompt-based editing: fine-tune a coarse field towards a new prompt with SDS (paper §6).

    The paper gives no settings for this step: its SDS settings and framing are those of the
    stage that uses the prior's space (latent: refine's, t in (0.02, 0.5), w(t) = sigma2 and
    the paper's close-ups; pixel: coarse's), its optimizer that of coarse.
    The field's own settings (hash grid, occupancy grid, samples per ray, bound) are the ones of
    its coarse record."""

    iters: Count = 2000
    """Optimization iterations (not given by the paper)."""
    batch: Annotated[int, Between(1, 4096)] = 32
    """Views rendered per iteration."""
    resolution: Size = 256
    """Rendered image size in pixels (square; not given by the paper; views are resized to the
    prior's image size)."""
    lr: Positive = 1e-2
    """Adam learning rate (the coarse stage's)."""
    background_lr_scale: Positive = 0.1
    """Learning-rate multiplier of the environment-map background."""
    guidance_scale: Guidance = None
    """Classifier-free guidance scale [default: the prior's own: builtin latent 5, Stable
    Diffusion 100]."""
    t_range: Annotated[Range, Ordered(0, 1)] | None = None
    """SDS timestep range, as fractions of the diffusion schedule [default: as the stage that
    uses the prior's space scores: latent the refine stage's, pixel the coarse stage's]."""
    weighting: Weighting | None = None
    """SDS weighting w(t): uniform, sigma2 or one-minus-alpha-bar [default: as t_range]."""
    pixel_weight: Annotated[float, Between(0.0, 1e6)] | None = None
    """Weight of a pixel prior's SDS beside the latent prior's, as in refine [default: the
    refine stage's with a latent prior; 0 with a pixel prior, or when no pixel prior comes
    with the latent one]."""
    pixel_guidance_scale: Guidance = None
    """Guidance of that pixel prior's SDS [default: the prior's own beside a latent prior:
    builtin pixel 3]."""
    pixel_prior: str | None = None
    """The pixel prior that scored beside the latent one, as --pixel-prior names it (the stage
    fills it in; empty: none)."""
    opacity_weight: Positive = 1e-3
    """Weight of the opacity (sparsity) regularizer (the coarse stage's)."""
    textureless_prob: Annotated[float, Between(0.0, 1.0)] = 0.5
    """Chance that a view is rendered textureless (else soft-shaded); no albedo-only warm-up."""
    focal_range: Annotated[Range, Ordered(0.01, 100)] | None = None
    """Focal length range, as a multiple of the image width [default: latent the paper's
    fine-stage close-ups (docs/edit.md), pixel the coarse stage's]."""
    keep_geometry: bool = False
    """Keep the density exactly and optimize the appearance only (the albedo rows of the
    density/albedo MLP's output layer and the background)."""
    structure_weight: Annotated[float, Between(0.0)] | None = None
    """Weight of the structure term: the edited field's occupancy held to its input's at random
    points, so that the surface moves only where the prompt pulls harder (0: a free density;
    docs/edit.md) [default: appearance_structure_weight, 10000, when the new prompt changes
    only colour, pattern or material words of the base prompt, else shape_structure_weight,
    100]."""
    appearance_structure_weight: Positive = 10000.0
    """The structure term's weight of an edit that changes only the appearance words."""
    shape_structure_weight: Positive = 100.0
    """The structure term's weight of any other edit (one that may change the shape)."""
    keep_collapsed: bool = False
    """Write an edit whose field ends collapsed anyway (exit 0), recorded as collapsed in its
    lineage; later stages refuse it (without: exit 1, nothing written)."""
    base_prompt: str = ""
    """The prompt of the field that was edited (the stage fills it in)."""

    ADDED: ClassVar[tuple[dict[str, Any], ...]] = (
        {"pixel_weight": 0.0, "pixel_guidance_scale": None, "pixel_prior": ""},
        *StyleGuidance.ADDED,
        {"structure_weight": 0.0, "keep_collapsed": False},
        {"appearance_structure_weight": 10000.0, "shape_structure_weight": 100.0},
    )


def scored_as_its_prior(cfg: EditConfig, space: str) -> EditConfig:
    """`cfg` with the SDS settings and framing it leaves open (None) filled in as the stage
    that uses a prior of `space` has them: latent the refine stage's (the paper's), pixel the
    coarse stage's (which scores with no second prior: pixel_weight 0)."""
    like = RefineConfig() if space == "latent" else CoarseConfig()
    named = ("t_range", "weighting", "focal_range")
    filled = {k: getattr(like, k) for k in named if getattr(cfg, k) is None}
    if cfg.pixel_weight is None:  # the coarse stage scores with no pixel prior beside
        filled["pixel_weight"] = like.pixel_weight if space == "latent" else 0.0
    return replace(cfg, **filled)


@dataclass(frozen=True)
class PersonalizeConfig:
    """DreamBooth fine-tuning of the priors on a few images of one subject (Magic3D §6,
    "personalized text-to-3D")."""

    pixel_iters: Annotated[int, Between(0, MAX_COUNT)] = 1500
    """Fine-tuning iterations of the pixel (coarse) prior (paper: 1500)."""
    pixel_lr: Annotated[float, Between(0.0, 1.0)] = 1e-5
    """Adam learning rate of the pixel prior's denoiser (paper: 1e-5)."""
    latent_iters: Annotated[int, Between(0, MAX_COUNT)] = 800
    """Fine-tuning iterations of the latent (refine) prior (paper: 800)."""
    latent_lr: Annotated[float, Between(0.0, 1.0)] = 1e-6
    """Adam learning rate of the latent prior's denoiser (paper: 1e-6)."""
    token_lr: Annotated[float, Between(0.0, 1.0)] = 5e-3
    """Adam learning rate of the identifier's embedding (a new row of the builtin text
    encoder's vocabulary, or of Stable Diffusion's), textual inversion's rate; the rest of the
    text encoder stays frozen."""
    batch: Annotated[int, Between(1, 64)] = 1
    """Subject images per iteration, and as many class images (paper: 1)."""
    class_images: Annotated[int, Between(0, 10_000)] = 100
    """Images the prior samples of "a WORD" for the prior-preservation loss (cached; 0: none)."""
    prior_weight: Annotated[float, Between(0.0, 100.0)] = 1.0
    """Weight of the prior-preservation loss (DreamBooth's lambda)."""
    empty_prompts: Annotated[float, Between(0.0, 1.0)] = 0.0
    """Share of training prompts left empty, so that the unconditional prediction, which
    guidance and SDS subtract, keeps being trained (the builtin priors learned with 0.1)."""
    lora_rank: Annotated[int, Between(1, 1024)] = 4
    """Rank of the LoRA adapters on a Stable Diffusion U-Net (--prior diffusers:PATH)."""
    lora_lr: Annotated[float, Between(0.0, 1.0)] = 1e-4
    """Adam learning rate of the LoRA adapters (diffusers' DreamBooth LoRA example)."""
    subject_span: Annotated[float, Between(0.0, 1.0)] = 0.6
    """Share of the frame the subject spans in the median cut-out (pictures with alpha): all are
    cropped and scaled by one factor, less where the largest subject would not fit whole (0:
    as they are). The stages' cameras frame an object at 0.5 to 0.8 of their views; a subject
    learned smaller is made smaller."""

    ADDED: ClassVar[tuple[dict[str, Any], ...]] = ({"subject_span": 0.0},)


@dataclass(frozen=True)
class ExportConfig:
    """Export: surface, cleanup, decimation, UV unwrapping and texture baking."""

    texture_size: Annotated[int, Between(16, 8192)] = 1024
    """Side of the baked texture (texels)."""
    faces: Annotated[str, AutoOrCount()] = "auto"
    """Decimation: auto (the fewest faces within --max-error of the full surface), or about
    this many faces (0: keep all)."""
    max_error: Annotated[float, Between(0.0001, 0.1)] = 0.003
    """--faces auto's bound: the largest distance between the decimated and the full surface,
    as a share of the bounding-box diagonal."""
    face_budget: Annotated[int, Between(200, MAX_COUNT)] = 20000
    """--faces auto's most faces: a surface too rough to keep within --max-error in that many
    is decimated to about this many (--faces N asks for more)."""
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
    origin: Annotated[str, OneOf(ORIGINS)] = "bottom"
    """Where the file's origin lies: bottom (the object stands on the ground, centred on the
    vertical axis) or center (of its bounding box)."""
    embed: bool = False
    """.gltf: one file, its buffer and texture embedded as data URIs, instead of .bin and .png
    files beside it."""


@dataclass(frozen=True)
class TurntableConfig:
    """A turntable of an object (`m3d render`, a batch job's turntable)."""

    views: Annotated[int, Between(1, 720)] | None = None
    """Views around the object [default: 8 for .png, 48 for .gif and .mp4]."""
    size: Annotated[int, Between(16, 2048)] = 256
    """Side of each view (pixels)."""
    elevation: Annotated[float, Between(-89.0, 89.0)] = 15.0
    """Camera elevation (degrees)."""
    fps: Annotated[float, Between(1.0, 120.0)] = 12.0
    """Frames per second of .gif and .mp4."""
    background: Annotated[str, OneOf(("white", "environment"))] = "white"
    """Behind the object: white, or a checkpoint's learned environment map."""


@dataclass(frozen=True)
class EvalConfig:
    """Scoring a mesh against the builtin world (`m3d eval`, a batch job's scores)."""

    resolution: Annotated[int, Between(16, 256)] = 64
    """Voxels per side for IoU."""
    samples: Annotated[int, Between(100, 1_000_000)] = 20000
    """Surface samples for Chamfer, colour and pattern scores."""


@dataclass(frozen=True)
class BatchConfig:
    """Where `m3d batch` runs its jobs (besides --ray ADDRESS)."""

    jobs: Annotated[int, Between(1, 256)] = 1
    """Jobs at a time on this machine (its cores divided among them)."""
    cpus: Annotated[float, Between(0.5)] = 1.0
    """With --ray: CPUs each job asks for."""
    gpus: Annotated[float, Between(0.0)] = 0.0
    """With --ray: GPUs each job asks for."""
    shared: bool = False
    """With --ray: OUTDIR is one path on all nodes; workers write there."""
    max_jobs: Annotated[int, Between(1, 100_000)] = 1000
    """The most jobs a job file may make (sweeps expanded); a larger file is refused unread."""


PREVIEW_VIEWS = 8
"""Views in a stage's --preview turntable grid."""
PREVIEW_SIZES = {"coarse": 96, "edit": 96, "refine": 128}
"""Pixels a view of each optimizing command's --preview."""
BATCH_TURNTABLE = TurntableConfig(views=6, size=128)
"""A batch job's turntable of its first file."""
BATCH_EVAL = EvalConfig(samples=5000)
"""A batch job's scores (builtin-world captions)."""
RAY_CONNECT_S = 5.0
"""Seconds `m3d batch --ray ADDRESS` waits for the cluster at ADDRESS to answer."""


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
    "cpu": Presets(  # why each value: docs/configs.md, "The cpu preset"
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
            albedo_warmup=0.0,
            textureless_prob=0.3,
            random_background=0.5,
        ),
        ExtractConfig(grid=48),
        RefineConfig(
            iters=300,
            batch=2,
            resolution=128,
            focal_range=(0.7, 1.35),
            lr=3e-3,
            texture_lr=2e-3,
            random_background=0.5,
        ),
        EditConfig(iters=200, batch=2, resolution=64),
        PersonalizeConfig(pixel_iters=400, latent_iters=300, latent_lr=1e-5, class_images=48),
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
