"""How well a pixel prior's samples match their captions: colour and silhouette at the view.

For a sample of "a red cube, front view": the background is estimated from the image border
(world backgrounds are solid colours or vertical gradients), pixels far from it in CIEDE2000 are
the object; the colour most of its pixels show (each matched to the world's colours darkened by
any amount of light between ambient and full) must be the prompted one; and its mask must match
the ground-truth silhouette seen from that view: the best IoU over ground-truth masks rendered
from cameras spread over the view's sector and the coarse stage's distance, focal and elevation
ranges.
"""

import itertools
from dataclasses import dataclass, replace
from functools import cache

import torch
from jaxtyping import Bool, Float
from torch import Tensor

from m3d.render.cameras import Cameras
from m3d.world.appearance import COLORS
from m3d.world.captions import Description, caption, with_view
from m3d.world.color import delta_e
from m3d.world.objects import OBJECTS
from m3d.world.render import render

OBJECT_THRESHOLD = 12.0  # CIEDE2000 from the background model: above it, a pixel is the object
SHADES = (0.35, 0.5, 0.65, 0.8, 1.0)  # how much light a surface gets: ambient 0.3 to fully lit
SECTORS = {"front": (-40.0, 0.0, 40.0), "side": (-90.0, 90.0), "back": (140.0, 180.0, 220.0)}


@dataclass(frozen=True)
class SampleQuality:
    color_right: bool
    silhouette_iou: float


def judge(image: Float[Tensor, "H W 3"], description: Description, view: str) -> SampleQuality:
    """Colour and silhouette of one sample (in [0, 1]) of a caption seen from `view`."""
    mask = object_mask(image)
    color_right = False
    if mask.any():
        wanted = description.color_of(OBJECTS[description.object].main)
        color_right = dominant_color(image[mask]) == wanted
    truths = _silhouettes(description.object, view, image.shape[0])
    ious = (
        (truths & mask).flatten(1).sum(1) / (truths | mask).flatten(1).sum(1).clamp_min(1)
    ).max()
    return SampleQuality(color_right, float(ious))


def dominant_color(pixels: Float[Tensor, "N 3"]) -> str:
    """The world colour most pixels show, allowing each to be that colour darkened by shading."""
    names = list(COLORS)
    palette = torch.tensor([COLORS[n] for n in names])
    shades = torch.tensor(SHADES)[:, None, None] * palette[None]  # (S, K, 3): albedo times light
    n, s, k = pixels.shape[0], *shades.shape[:2]
    distance = delta_e(
        pixels[:, None, None, :].expand(n, s, k, 3).reshape(-1, 3),
        shades.expand(n, s, k, 3).reshape(-1, 3),
    )
    label = distance.view(n, s, k).amin(1).argmin(1)
    return names[int(torch.bincount(label, minlength=k).argmax())]


def object_mask(image: Float[Tensor, "H W 3"]) -> Bool[Tensor, "H W"]:
    """Pixels unlike the background, modelled per row from the left and right border columns."""
    border = torch.stack([image[:, 0], image[:, -1]], 1).median(dim=1).values  # (H, 3): per row
    height, width, _ = image.shape
    background = border[:, None, :].expand(height, width, 3)
    difference = delta_e(image.reshape(-1, 3), background.reshape(-1, 3)).view(height, width)
    return difference > OBJECT_THRESHOLD


@dataclass(frozen=True)
class PatternQuality:
    ink_share: float  # of the main part's pixels, those showing the pattern colour
    transitions: float  # share of neighbouring main-part pixel pairs that change base <-> ink
    shown: bool


INK_SHARE, TRANSITIONS = 0.1, 0.08  # calibrated on ground-truth renders (tests)


def judge_pattern(image: Float[Tensor, "H W 3"], description: Description) -> PatternQuality:
    """Whether a sample shows its caption's pattern: enough pixels in the pattern colour, finely
    interleaved with the base colour (a two-tone object is not a pattern).

    Pixels of the object are matched to the caption's colours under any light level; the main
    part's are the base- or ink-coloured ones. The world evaluator's pattern score needs 3D
    points; a sample has none, so this is its image-space counterpart.
    """
    mask = object_mask(image)
    spec = OBJECTS[description.object]
    base = description.color_of(spec.main)
    ink = description.pattern_color or base
    names = [base, ink] + [c for _, c in description.colors if c not in (base, ink)]
    palette = torch.tensor([COLORS[n] for n in names])
    shades = (torch.tensor(SHADES)[:, None, None] * palette[None]).reshape(-1, 3)
    pixels = image.reshape(-1, 3)
    n, m = pixels.shape[0], shades.shape[0]
    distance = delta_e(
        pixels[:, None].expand(n, m, 3).reshape(-1, 3), shades[None].expand(n, m, 3).reshape(-1, 3)
    )
    label = distance.view(n, len(SHADES), len(names)).amin(1).argmin(1).view(mask.shape)
    label = torch.where(mask, label, torch.full_like(label, -1))
    on_main = (label == 0) | (label == 1)
    count = int(on_main.sum())
    if ink == base or count == 0:
        return PatternQuality(0.0, 0.0, False)
    share = float((label == 1).sum()) / count
    pairs, changes = 0, 0
    for a, b in ((label[:, 1:], label[:, :-1]), (label[1:], label[:-1])):
        both = ((a == 0) | (a == 1)) & ((b == 0) | (b == 1))
        pairs += int(both.sum())
        changes += int((both & (a != b)).sum())
    rate = changes / max(pairs, 1)
    return PatternQuality(share, rate, share >= INK_SHARE and rate >= TRANSITIONS)


@cache
def _silhouettes(name: str, view: str, size: int) -> Tensor:
    """Ground-truth masks over a grid of cameras that the view label covers."""
    azimuths = SECTORS.get(view, (0.0,))
    elevations = (65.0, 77.0, 89.0) if view == "overhead" else (-10.0, 10.0, 30.0, 50.0)
    grid = list(itertools.product(azimuths, elevations, (1.5, 2.0), (0.8, 1.2)))
    a, e, d, f = (torch.tensor(v, dtype=torch.float32) for v in zip(*grid, strict=True))
    cameras = Cameras(e, a, d, f, torch.zeros(len(grid), 3))
    from m3d.world.captions import describe

    masks = render(describe(name), cameras, size, torch.Generator().manual_seed(0), "albedo").masks
    return masks > 0.5


VIEW_CAMERAS = {
    "front": (15.0, 0.0),
    "side": (15.0, 90.0),
    "back": (15.0, 180.0),
    "overhead": (75.0, 0.0),
}
"""(elevation, azimuth) of the camera a camera-aware prior samples each view label from."""


def view_camera(view: str, count: int) -> Tensor:
    """`count` rows of the camera of a view label (distance and focal the middle of the coarse
    stage's ranges), as Cameras.conditioning gives them."""
    elevation, azimuth = VIEW_CAMERAS[view]
    return torch.tensor([[elevation, azimuth, 1.75, 1.0]]).expand(count, 4)


def samples_by_view(
    prior,
    descriptions: list[Description],
    samples: int,
    seed: int = 0,
    steps: int = 50,
    guidance_scale: float | None = None,
):
    """(description, view, image (H, W, 3)) for `samples` samples of every caption x view."""
    from m3d.priors.sample import sample
    from m3d.world.captions import VIEWS, caption, with_view

    generator = torch.Generator().manual_seed(seed)
    for description in descriptions:
        for view in VIEWS:
            prompts = [with_view(caption(description), view)] * samples
            camera = view_camera(view, samples) if prior.camera_aware else None
            images = sample(
                prior, prompts, generator, steps=steps, guidance_scale=guidance_scale, camera=camera
            )
            for image in images.permute(0, 2, 3, 1):
                yield description, view, image


def measure(prior, descriptions: list[Description], samples: int, **options) -> dict:
    """Shares of samples with the right colour and with silhouette IoU >= 0.5 (captions x views).

    `options`: seed, steps, guidance_scale of `samples_by_view`."""
    judged = [
        judge(i, d, v) for d, v, i in samples_by_view(prior, descriptions, samples, **options)
    ]
    count = len(judged)
    return {
        "samples": count,
        "color_right": sum(q.color_right for q in judged) / count,
        "silhouette_ok": sum(q.silhouette_iou >= 0.5 for q in judged) / count,
    }


def measure_patterns(prior, descriptions: list[Description], samples: int, **options) -> dict:
    """Share of samples of patterned captions (every view) that show their pattern."""
    shown = [
        judge_pattern(i, d).shown
        for d, _, i in samples_by_view(prior, descriptions, samples, **options)
    ]
    return {"samples": len(shown), "pattern_shown": sum(shown) / len(shown)}


def ground_truth_patterns(
    descriptions: list[Description], views: int, size: int = 128, seed: int = 0
) -> dict:
    """The judge on the world itself: shares of ground-truth renders of patterned captions
    (`views` coarse-stage cameras each, the prior's training shadings in turn) said to show
    their pattern, and of the same views rendered plain (should be none). The ceiling a
    prior's `measure_patterns` is read against."""
    generator = torch.Generator().manual_seed(seed)
    shown, plain_shown = [], []
    for k, (result, cameras) in enumerate(fixed_renders(size, descriptions, views, generator)):
        plain = replace(descriptions[k], pattern="plain", pattern_color=None)
        twin = render(plain, cameras, size, generator, result.shadings[0]).images
        shown += [judge_pattern(image, descriptions[k]).shown for image in result.images]
        plain_shown += [judge_pattern(image, descriptions[k]).shown for image in twin]
    return {
        "samples": len(shown),
        "pattern_shown": sum(shown) / len(shown),
        "plain_shown": sum(plain_shown) / len(plain_shown),
    }


@torch.no_grad()
def mean_denoising_loss(prior, descriptions: list[Description], views: int = 4, seed: int = 0):
    """The training objective on fixed renders of `descriptions` (lit, coarse-stage cameras),
    averaged with fixed timesteps and noise: a loss comparable across runs and splits."""
    from m3d.priors.protocol import denoising_loss

    generator = torch.Generator().manual_seed(seed)
    losses = []
    for result, cameras in fixed_renders(prior.image_size, descriptions, views, generator):
        images, prompts = result.images.permute(0, 3, 1, 2), list(result.prompts)
        camera = cameras.conditioning()  # read by a camera-aware prior, as in the stages
        losses.append(float(denoising_loss(prior, images, prompts, generator, camera)))
    return sum(losses) / len(losses)


def fixed_renders(size: int, descriptions: list[Description], views: int, generator):
    """Each description from `views` coarse-stage cameras at `size`², lit with the priors'
    training shadings in turn; with its cameras. Lazy: draws interleave with the
    caller's."""
    from m3d.render.cameras import COARSE_CAMERAS, sample_cameras
    from training.pools import PRIOR_SHADINGS

    for k, description in enumerate(descriptions):
        cameras = sample_cameras(views, COARSE_CAMERAS, generator)
        shading = PRIOR_SHADINGS[k % len(PRIOR_SHADINGS)]
        yield render(description, cameras, size, generator, shading), cameras


def prompt_use(
    prior, descriptions: list[Description], timestep: int = 300, views: int = 2, seed: int = 0
) -> dict:
    """How much the denoiser's noise prediction depends on its prompt: the prediction error
    with each render's own caption against the caption of the next description (rotated), at
    one noise level, with fixed cameras and noise. `gain` = 1 − right / wrong: 0 for a prior that
    ignores its prompt, near 1 for one that can hardly denoise without it."""
    generator = torch.Generator().manual_seed(seed)
    images, prompts, others = [], [], []
    renders = fixed_renders(prior.image_size, descriptions, views, generator)
    for k, (result, cameras) in enumerate(renders):
        other = caption(descriptions[(k + 1) % len(descriptions)])
        images.append(result.images.permute(0, 3, 1, 2))
        prompts += list(result.prompts)
        others += [with_view(other, view) for view in cameras.view_labels()]
    right, wrong = _errors(prior, torch.cat(images), prompts, others, timestep, generator)
    return {"timestep": timestep, "error_right": right, "error_wrong": wrong,
            "gain": 1 - right / wrong}  # fmt: skip


def _errors(
    prior,
    images,
    prompts,
    others,
    timestep: int,
    generator,
    cameras=None,
    turned=None,
    references=None,
    swapped=None,
) -> tuple[float, float]:
    """The noise-prediction error of `images` at `timestep` with `prompts` (and `cameras`, and
    `references`' tokens), then with `others` (and `turned`, else the same cameras; `swapped`,
    else the same references), for the same noise."""
    from m3d.priors.protocol import add_noise

    with torch.no_grad():
        x = prior.encode_images(images)
        t = torch.full((len(x),), timestep)
        noise = torch.randn(x.shape, generator=generator)
        noisy = add_noise(prior.schedule, x, noise, t)
        errors = []
        second = (
            others,
            cameras if turned is None else turned,
            references if swapped is None else swapped,
        )
        for texts, camera, seen in ((prompts, cameras, references), second):
            embedding = prior.encode_prompts(texts, [""] * len(texts)).cond
            if seen is None:
                predicted = prior.predict_noise(noisy, t, embedding, camera)
            else:
                tokens = prior.encode_references(seen)
                predicted = prior.predict_noise(noisy, t, embedding, camera, tokens)
            errors.append((predicted - noise).square().mean().item())
    return errors[0], errors[1]


OPPOSITE_VIEW = {"front": "back", "back": "front"}


def view_use(prior, descriptions: list[Description], timestep: int = 300, views: int = 32,
             seed: int = 0) -> dict:  # fmt: skip
    """How much the denoiser's prediction depends on the view word, on objects with a front: the
    prediction error of front and back views with their own view word against the opposite one
    (front <-> back), at one noise level, with fixed cameras and noise. `gain` as in
    `prompt_use`: 0 for a prior that ignores the view, which view-dependent prompts and
    Perp-Neg then cannot turn towards a front."""
    generator = torch.Generator().manual_seed(seed)
    images, prompts, opposite = [], [], []
    renders = fixed_renders(prior.image_size, descriptions, views, generator)
    for description, (result, cameras) in zip(descriptions, renders, strict=True):
        labels = cameras.view_labels()
        keep = [i for i, label in enumerate(labels) if label in OPPOSITE_VIEW]
        images.append(result.images.permute(0, 3, 1, 2)[keep])
        text = caption(description)
        prompts += [with_view(text, labels[i]) for i in keep]
        opposite += [with_view(text, OPPOSITE_VIEW[labels[i]]) for i in keep]
    right, wrong = _errors(prior, torch.cat(images), prompts, opposite, timestep, generator)
    return {"timestep": timestep, "views": len(prompts), "error_right": right,
            "error_opposite": wrong, "gain": 1 - right / wrong}  # fmt: skip


def camera_use(
    prior, descriptions: list[Description], timestep: int = 300, views: int = 32, seed: int = 0
) -> dict:
    """How much a camera-aware denoiser's prediction depends on the view's camera, on objects
    with a front: the prediction error of each view (its own prompt, view word included) with
    its camera against the camera turned half-way round (azimuth + 180°), at one noise level.
    `gain` as in `prompt_use`: 0 for a prior that reads no camera."""
    generator = torch.Generator().manual_seed(seed)
    images, prompts, cameras = [], [], []
    for result, shot in fixed_renders(prior.image_size, descriptions, views, generator):
        images.append(result.images.permute(0, 3, 1, 2))
        prompts += list(result.prompts)
        cameras.append(shot.conditioning())
    cameras = torch.cat(cameras)
    turned = cameras.clone()
    turned[:, 1] = (turned[:, 1] + 360.0) % 360.0 - 180.0  # azimuth + 180°, in [-180, 180)
    right, wrong = _errors(
        prior, torch.cat(images), prompts, prompts, timestep, generator, cameras, turned
    )
    return {
        "timestep": timestep,
        "views": len(prompts),
        "error_right": right,
        "error_turned": wrong,
        "gain": 1 - right / wrong,
    }


def camera_gain(
    prior, descriptions: list[Description], timestep: int = 300, views: int = 8, seed: int = 0
) -> dict:
    """How much a camera-aware denoiser's prediction uses the whole camera (its size in the
    frame as much as its angles): the prediction error of each view with its own camera
    against another view's (the batch's cameras shuffled), its own prompt both times. `gain` as
    in `prompt_use`: 0 for a prior that reads no camera."""
    generator = torch.Generator().manual_seed(seed)
    images, prompts, cameras = [], [], []
    for result, shot in fixed_renders(prior.image_size, descriptions, views, generator):
        images.append(result.images.permute(0, 3, 1, 2))
        prompts += list(result.prompts)
        cameras.append(shot.conditioning())
    cameras = torch.cat(cameras)
    shuffled = cameras[torch.randperm(len(cameras), generator=generator)]
    right, wrong = _errors(
        prior, torch.cat(images), prompts, prompts, timestep, generator, cameras, shuffled
    )
    return {
        "timestep": timestep,
        "views": len(prompts),
        "error_right": right,
        "error_shuffled": wrong,
        "gain": 1 - right / wrong,
    }


def reference_use(
    prior, descriptions: list[Description], timestep: int = 600, views: int = 4, seed: int = 0
) -> dict:
    """How much an image-conditioned denoiser's prediction uses its style reference: the
    prediction error of each view with a reference in its own style (another primitive in its
    colour and pattern, as the recipes draw them: training.pools.style_of) against the reference
    of the next description (rotated), at one noise level, each with its prompt (`gain_joint`)
    and with none (`gain`: what a style image alone says of a shape-only prompt's colour).
    Descriptions without a style are skipped. `gain` as in `prompt_use`: 0 for a prior that
    ignores its reference."""
    from m3d.render.cameras import COARSE_CAMERAS, sample_cameras
    from training.pools import PRIOR_SHADINGS, REFERENCE_RESOLUTION, style_of

    generator = torch.Generator().manual_seed(seed)
    styled = [(d, s) for d in descriptions if (s := style_of(d, generator)) is not None]
    images, prompts, styles = [], [], []
    renders = fixed_renders(prior.image_size, [d for d, _ in styled], views, generator)
    for k, ((description, style), (result, _)) in enumerate(zip(styled, renders, strict=True)):
        shot = sample_cameras(1, COARSE_CAMERAS, generator)
        shading = PRIOR_SHADINGS[k % len(PRIOR_SHADINGS)]
        image = render(style, shot, REFERENCE_RESOLUTION, generator, shading).images
        images.append(result.images.permute(0, 3, 1, 2))
        prompts += [caption(description)] * views
        styles.append(image.permute(0, 3, 1, 2).expand(views, -1, -1, -1))
    images, own = torch.cat(images), torch.cat(styles)
    other = torch.roll(own, shifts=views, dims=0)  # the next description's style
    joint = _errors(prior, images, prompts, prompts, timestep, generator, None, None, own, other)
    empty = [""] * len(prompts)
    alone = _errors(prior, images, empty, empty, timestep, generator, None, None, own, other)
    return {
        "timestep": timestep,
        "views": len(prompts),
        "error_right": alone[0],
        "error_other": alone[1],
        "gain": 1 - alone[0] / alone[1],
        "gain_joint": 1 - joint[0] / joint[1],
    }
