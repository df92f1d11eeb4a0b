"""Training data for the builtin priors: world renders drawn on the fly or rendered once into a
pool, with a held-out split.

Captions are split by colour x object combination: a fifth of the combinations (and of the
composite recolourings) never appear in training, so that samples for them measure how the prior
generalizes. Each training step draws its scenes, cameras, shading and backgrounds from the
generator the run's loop gives that step (seeded by (seed, step)), so a resumed run sees exactly
the data of an uninterrupted one.
Images are lit and coloured (diffuse or soft shading), like the photographs real priors learn.
"""

import ast
import hashlib
import json
import logging
from dataclasses import asdict, dataclass
from functools import cache
from pathlib import Path

import torch
from jaxtyping import Float
from torch import Tensor

import m3d
from m3d.render.camera_distribution import CameraDistribution
from m3d.render.cameras import COARSE_CAMERAS, Cameras, sample_cameras
from m3d.world.appearance import COLORS
from m3d.world.captions import Description, all_descriptions, article, caption, describe
from m3d.world.objects import OBJECTS, PRIMITIVES
from m3d.world.render import render

log = logging.getLogger("m3d.training")  # through the command line's "m3d: " handler
HELD_OUT_EVERY = 5
# A prior learns what objects look like: lit and coloured. Textureless and albedo-only images are
# augmentations of the renders that SDS scores, not pictures of "a red cube".
PRIOR_SHADINGS = ("diffuse", "soft")


def split(description: Description) -> str:
    """'heldout' for a fifth of the colour x object (or part recolouring) combinations."""
    spec = OBJECTS[description.object]
    changed = [(p, c) for p, c in description.colors if c != spec.colors[p]] or [
        (spec.main, description.colors[0][1])
    ]
    part, color = changed[0]
    code = (
        list(OBJECTS).index(description.object) * 7
        + list(COLORS).index(color)
        + spec.part_names.index(part) * 3
    )
    return "heldout" if code % HELD_OUT_EVERY == 0 else "train"


@dataclass(frozen=True)
class Batch:
    images: Float[Tensor, "B 3 H W"]  # in [0, 1]
    prompts: list[str]  # with view suffixes; "" where the prompt is dropped
    cameras: Float[Tensor, "B 4"]  # each image's camera (Cameras.conditioning)
    references: Float[Tensor, "B 3 r r"] | None = None  # each image's reference (`reference`)
    captions: list[str] | None = None  # with references: each image's own full caption and view


MIXES = ("captions", "objects")
"""How a step draws its scenes: every training caption equally likely (composites are then 8% of
the draws, plain primitives 11%), or every object equally likely, a primitive plain half the
time (composites 55%, plain primitives 23%)."""


def training_batch(
    generator: torch.Generator,
    size: int,
    scenes: int,
    views: int,
    drop: float = 0.1,
    mix: str = "captions",
    references: bool = False,
    shape_only: float = 0.0,
) -> Batch:
    """`scenes` training scenes (drawn as `mix` says, one of MIXES) with `views` cameras each,
    rendered at `size`, all drawn from `generator`; with `references`, a reference image for
    each view (`reference`), and a `shape_only` share of the scenes given a style image
    captioned by their object alone ("a cube, front view"), so that the image is what says
    their colour and pattern (a style image's use: a shape-only prompt beside it)."""
    pool = _training_pool()
    images, prompts, shots, seen, captions = [], [], [], [], []
    for index in _scene_indices(pool, scenes, generator, mix):
        cameras = sample_cameras(views, COARSE_CAMERAS, generator)
        shading = PRIOR_SHADINGS[
            int(torch.randint(0, len(PRIOR_SHADINGS), (), generator=generator))
        ]
        result = render(pool[index], cameras, size, generator, shading)
        images.append(result.images.permute(0, 3, 1, 2))
        shots.append(cameras.conditioning())
        scene_prompts = list(result.prompts)
        if references:
            captions += scene_prompts
            image, styled = drawn_reference(pool[index], cameras, generator)
            seen.append(image)
            if styled and shape_only and torch.rand((), generator=generator) < shape_only:
                scene_prompts = [shape_caption(pool[index], p) for p in scene_prompts]
        prompts += scene_prompts
    dropped = torch.rand(len(prompts), generator=generator) < drop  # for classifier-free guidance
    kept = ["" if d else p for p, d in zip(prompts, dropped.tolist(), strict=True)]
    return Batch(
        torch.cat(images),
        kept,
        torch.cat(shots),
        torch.cat(seen) if seen else None,
        captions if seen else None,
    )


REFERENCE_RESOLUTION = 32
"""Side of the reference images a recipe renders (the reference encoder reads 32²)."""
STYLE_SHARE = 0.5
"""Share of scenes whose reference is a style image (else a content image)."""


def reference(
    description: Description, cameras: Cameras, generator: torch.Generator
) -> Float[Tensor, "V 3 r r"]:
    """A reference image for each of a scene's views (`drawn_reference`)."""
    return drawn_reference(description, cameras, generator)[0]


def drawn_reference(
    description: Description, cameras: Cameras, generator: torch.Generator
) -> tuple[Float[Tensor, "V 3 r r"], bool]:
    """A reference image for each of a scene's views, all drawn from `generator`: a style
    image (another primitive, of the training split, in the scene's colour and pattern, from
    any camera; one for all views) or a content image (the same scene from beside each view's
    camera: azimuth within 30° and elevation within 10° of it, so that the view label stays
    about the same); and whether it is a style image."""
    views = len(cameras)
    style = (
        style_of(description, generator)
        if torch.rand((), generator=generator) < STYLE_SHARE
        else None
    )
    if style is not None:
        shot = sample_cameras(1, COARSE_CAMERAS, generator)
        image = render(style, shot, REFERENCE_RESOLUTION, generator, _shading(generator)).images
        return image.permute(0, 3, 1, 2).expand(views, -1, -1, -1), True
    nearby = sample_cameras(views, COARSE_CAMERAS, generator)
    turn = (torch.rand(views, generator=generator) * 2 - 1) * 30.0
    lift = (torch.rand(views, generator=generator) * 2 - 1) * 10.0
    nearby = Cameras(
        (cameras.elevation + lift).clamp(-10.0, 90.0),
        cameras.azimuth + turn,
        nearby.distance,
        nearby.focal,
        nearby.light_position,
    )
    shading = _shading(generator)
    image = render(description, nearby, REFERENCE_RESOLUTION, generator, shading).images
    return image.permute(0, 3, 1, 2), False


def shape_caption(description: Description, prompt: str) -> str:
    """`prompt` (a render's caption of `description`, with its view suffix) with the caption
    replaced by the object alone: "a red cube, front view" -> "a cube, front view"."""
    return prompt.replace(
        caption(description), f"{article(description.object)} {description.object}"
    )


def style_of(description: Description, generator: torch.Generator) -> Description | None:
    """Another primitive in a scene's style (a primitive's colour and pattern, a composite's main
    colour), drawn from the training split; None when the split holds none."""
    spec = OBJECTS[description.object]
    color = description.color_of(spec.main)
    others = [p for p in PRIMITIVES if p != description.object]
    pattern = (
        (description.pattern, description.pattern_color)
        if description.object in PRIMITIVES
        else ("plain", None)
    )
    styles = [describe(p, color, *pattern) for p in others]
    styles = [d for d in styles if split(d) == "train"]
    if not styles:
        return None
    return styles[int(torch.randint(0, len(styles), (), generator=generator))]


def _shading(generator: torch.Generator) -> str:
    return PRIOR_SHADINGS[int(torch.randint(0, len(PRIOR_SHADINGS), (), generator=generator))]


def _scene_indices(pool, scenes: int, generator: torch.Generator, mix: str) -> list[int]:
    if mix == "captions":
        return torch.randint(0, len(pool), (scenes,), generator=generator).tolist()
    groups = _object_groups(pool)
    indices = []
    for _ in range(scenes):
        group = groups[int(torch.randint(0, len(groups), (), generator=generator))]
        indices.append(group[int(torch.randint(0, len(group), (), generator=generator))])
    return indices


@cache
def _object_groups(pool: tuple[Description, ...]) -> tuple[tuple[int, ...], ...]:
    """Indices into `pool`: one group per composite, two per primitive (plain, patterned); a
    primitive's two groups together weigh as one object."""
    groups: dict[tuple[str, bool], list[int]] = {}
    for i, d in enumerate(pool):
        groups.setdefault((d.object, d.pattern == "plain"), []).append(i)
    weighted = []
    for (obj, _), members in groups.items():
        halves = sum(1 for key in groups if key[0] == obj)  # 2 for a primitive, 1 for a composite
        weighted += [tuple(members)] * (2 // halves)
    return tuple(weighted)


@cache
def _training_pool() -> tuple[Description, ...]:
    return tuple(d for d in all_descriptions() if split(d) == "train")


@dataclass(frozen=True)
class Pool:
    """A fixed set of training renders (uint8, to keep thousands of 128² images small)."""

    images: Tensor  # (N, 3, H, W) uint8
    prompts: tuple[str, ...]
    cameras: Tensor  # (N, 4) float32: each render's camera (Cameras.conditioning)
    references: Tensor | None = None  # (N, 3, r, r) uint8: each render's reference image

    def batch(self, indices: Tensor) -> Float[Tensor, "B 3 H W"]:
        return self.images[indices].float() / 255


def rendered_pool(
    scenes: int,
    views: int,
    size: int,
    seed: int,
    shadings: tuple[str, ...],
    progress=None,
    cameras: CameraDistribution = COARSE_CAMERAS,
    cache: Path | None = None,
    references: bool = False,
) -> Pool:
    """`scenes` training scenes x `views` cameras, rendered once (deterministic for `seed`).

    The recipes whose images are too costly to render at every step (128² for the VAE and the
    latent prior) draw their batches from such a pool. With `cache` (a folder), the pool is
    read from there when an earlier run rendered it with the same arguments and the same world
    and renderer code, and written there otherwise. With `references`, each render also keeps
    its reference image (`reference`, drawn after the scene's render).
    """
    file = None
    if cache is not None:
        file = (
            Path(cache)
            / f"pool-{_pool_key(scenes, views, size, seed, shadings, cameras, references)}"
            ".safetensors"
        )
        kept = _read_pool(file, scenes * views, references)
        if kept is not None:
            if progress is not None:
                progress(scenes, scenes)
            return kept
    generator = torch.Generator().manual_seed(seed * 1_000_003 + 2**40)
    pool = _training_pool()
    images, prompts, shots, seen = [], [], [], []
    for index in range(scenes):
        description = pool[int(torch.randint(0, len(pool), (), generator=generator))]
        shot = sample_cameras(views, cameras, generator)
        shading = shadings[int(torch.randint(0, len(shadings), (), generator=generator))]
        result = render(description, shot, size, generator, shading)
        images.append(_bytes(result.images.permute(0, 3, 1, 2)))
        prompts += list(result.prompts)
        shots.append(shot.conditioning())
        if references:
            seen.append(_bytes(reference(description, shot, generator)))
        if progress is not None:
            progress(index + 1, scenes)
    kept = torch.cat(seen) if seen else None
    rendered = Pool(torch.cat(images), tuple(prompts), torch.cat(shots), kept)
    if file is not None:
        _write_pool(file, rendered)
    return rendered


def _bytes(images: Tensor) -> Tensor:
    return (images * 255).round().to(torch.uint8)


def _pool_key(scenes, views, size, seed, shadings, cameras: CameraDistribution, references) -> str:
    """What a pool depends on: its arguments, this module, and the source of every m3d module
    its renders import (`render_sources`), so that an edit elsewhere in m3d keeps the pool."""
    arguments = [scenes, views, size, seed, list(shadings), asdict(cameras)]
    digest = hashlib.sha256(json.dumps(arguments + ([True] if references else [])).encode())
    package = Path(m3d.__file__).resolve().parent.parent
    for source in render_sources():
        digest.update(source.encode() + (package / source).read_bytes())
    digest.update(Path(__file__).read_bytes())
    return digest.hexdigest()[:24]


RENDER_ROOTS = ("m3d.world.render", "m3d.render.cameras", "m3d.render.camera_distribution")
"""The m3d modules a pool's renders call into (the world's renderer, the cameras)."""


@cache
def render_sources() -> tuple[str, ...]:
    """The files (relative to the repository) of RENDER_ROOTS and of every m3d module they
    import, directly or not: their imports read from the source, not run."""
    root = Path(m3d.__file__).resolve().parent.parent
    found: dict[str, str] = {}
    todo = list(RENDER_ROOTS)
    while todo:
        name = todo.pop()
        if name in found:
            continue
        path = next((p for p in _module_files(root, name) if p.is_file()), None)
        if path is None:  # a name imported from a module, not a module
            found[name] = ""
            continue
        found[name] = str(path.relative_to(root))
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("m3d"):
                todo += [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                todo += [a.name for a in node.names if a.name.startswith("m3d")]
    return tuple(sorted(source for source in found.values() if source))


def _module_files(root: Path, name: str) -> tuple[Path, Path]:
    parts = name.split(".")
    return root.joinpath(*parts).with_suffix(".py"), root.joinpath(*parts, "__init__.py")


def _read_pool(file: Path, count: int, references: bool = False) -> Pool | None:
    """The pool kept in `file`, or None (missing, unreadable or not `count` images)."""
    from safetensors import safe_open

    if not file.is_file():
        return None
    try:
        with safe_open(str(file), framework="pt") as handle:
            images = handle.get_tensor("images")
            cameras = handle.get_tensor("cameras")
            seen = handle.get_tensor("references") if references else None
            prompts = tuple(json.loads((handle.metadata() or {})["prompts"]))
    except Exception as error:  # noqa: BLE001 - a damaged cache is rendered again
        log.warning("ignoring the damaged pool cache %s (%s)", file, error)
        return None
    if (
        images.dtype != torch.uint8
        or len(images) != count
        or len(prompts) != count
        or cameras.shape != (count, 4)
        or (seen is not None and (seen.dtype != torch.uint8 or len(seen) != count))
    ):
        log.warning("ignoring the pool cache %s: it does not hold %d images", file, count)
        return None
    return Pool(images, prompts, cameras.float(), seen)


def _write_pool(file: Path, pool: Pool) -> None:
    """Write the pool atomically (a partial file never takes its name)."""
    from safetensors.torch import save

    from m3d.formats.atomic import atomic_write

    file.parent.mkdir(parents=True, exist_ok=True)
    tensors = {"images": pool.images.contiguous(), "cameras": pool.cameras.contiguous()}
    if pool.references is not None:
        tensors["references"] = pool.references.contiguous()
    data = save(tensors, {"prompts": json.dumps(list(pool.prompts))})
    atomic_write(file, data, overwrite=True)
