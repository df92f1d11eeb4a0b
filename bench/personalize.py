"""Personalized text-to-3D on the builtin world: `m3d personalize`, then the pipeline with `[V]`.

Two subjects no caption of the world can name, each rendered as 6 RGBA PNG views with the
world's renderer (256², framed as photographs are: the whole subject in view, from around and
above; each view shaded as the world's pictures are, one of the renderer's four shadings at
random, or, with `--shading diffuse`, every view lit as a photograph is):

- a mug with a red body and a blue handle (class word "mug");
- a teal cube, sRGB (0, 128, 128), outside the world's ten colours (class word "cube").

For each: `m3d personalize VIEWS --token "[V]" --class-word WORD -o S.prior` (timed, `cpu`
preset), then `m3d coarse "a [V] WORD" --prior S.prior | m3d refine --prior S.prior |
m3d export -o S.glb`, and without personalization `m3d coarse "a WORD" | m3d refine |
m3d export -o base.glb` (seed 0). Both meshes are scored against the subject's own description
(the evaluator's Python API: IoU, colour error). Language drift: 16 samples of "a WORD" (4 of
each view) from each personalized prior and from the base prior, from the same noise; a sample
is the class's default appearance when the quality judge finds the class's silhouette (IoU >=
0.5) in the class's default colour (the mug: white), or, for a cube (whose captions always name
a colour), in a colour that is not the subject's (further than the threshold from it).

Goals: IoU >= 0.6 and colour error < 8.1 (the colour-word threshold) for "a [V] WORD"; colour
error > 8.1 for "a WORD"; >= 80% of the personalized samples of "a WORD" the class's default
appearance; `m3d personalize` <= 10 minutes.

    .venv/bin/python bench/personalize.py [--keep DIR] [--only mug|cube] [--shading diffuse] \
        [-- PERSONALIZE ARGS]
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent))
from common import COLOR_WORDS_APART, M3D, emit  # noqa: E402

SUBJECTS = {
    "mug": (("body", "red"), ("handle", "blue")),
    "cube": (("body", "#008080"),),
}


def _photos():
    """Cameras as a user photographs a subject: all of it in the frame, from around and above
    (the coarse stage's widest focal lengths at its farthest distances)."""
    from dataclasses import replace

    from m3d.render.camera_distribution import COARSE_CAMERAS

    return replace(
        COARSE_CAMERAS,
        elevation_range=(0.0, 45.0),
        distance_range=(1.8, 2.0),
        focal_range=(0.7, 0.8),
    )


PHOTOS = _photos()


def write_views(
    description, folder: Path, shading: str, views: int = 6, size: int = 256
) -> list[Path]:
    """The subject's RGBA views as PNG files."""
    import numpy as np
    import torch

    from m3d.formats.images import write_image
    from m3d.render.cameras import sample_cameras
    from m3d.world.render import render

    generator = torch.Generator().manual_seed(7)
    cameras = sample_cameras(views, PHOTOS, generator)
    shot = render(description, cameras, size, generator, shading)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, label in enumerate(cameras.view_labels()):
        rgba = torch.cat([shot.images[i], shot.masks[i][..., None]], -1).numpy()
        paths.append(folder / f"view{i}-{label}.png")
        write_image(paths[-1], np.ascontiguousarray(rgba))
    return paths


def pipeline(prompt: str, prior: Path | None, out: Path) -> float:
    """coarse | refine | export to `out` (seed 0); seconds."""
    extra = ["--prior", str(prior)] if prior else []
    start = time.perf_counter()
    field, mesh = out.with_suffix(".field.m3d"), out.with_suffix(".mesh.m3d")
    if not field.exists():
        subprocess.run([M3D, "-q", "coarse", prompt, *extra, "-o", str(field)], check=True)
    if not mesh.exists():
        subprocess.run([M3D, "-q", "refine", str(field), *extra, "-o", str(mesh)], check=True)
    subprocess.run([M3D, "-q", "export", str(mesh), "-o", str(out), "--overwrite"], check=True)
    return time.perf_counter() - start


def scores(path: Path, description) -> dict:
    from m3d.stages.scores import file_surface
    from m3d.world.evaluate import evaluate

    graded = evaluate(file_surface(str(path)), description)
    return {"iou": round(graded.iou, 3), "color_error": round(graded.color_error, 2)}


def drift(prior_file: Path, word: str, subject, samples: int = 16) -> dict:
    """Share of samples of "a WORD" judged the class's default appearance, per prior part:
    the class's silhouette from the prompted view (the quality judge: IoU >= 0.5) in a colour
    that is the class's default where the world gives it one (a mug: white), and for a class
    whose captions always name a colour (a cube) one that is not the subject's (further than
    the colour-word threshold from it)."""
    import torch

    from m3d.priors.load import load_prior
    from m3d.priors.sample import sample
    from m3d.stages.class_images import class_prompts
    from m3d.world.appearance import rgb
    from m3d.world.captions import VIEWS, describe
    from m3d.world.color import delta_e
    from m3d.world.objects import OBJECTS, PRIMITIVES
    from training.quality import judge, object_mask

    prompts = class_prompts(word, samples)
    main_color = torch.tensor(rgb(subject.color_of(OBJECTS[word].main)))
    out = {}
    for space in ("pixel", "latent"):
        shares = {}
        for name in ("base", "personalized"):
            prior, _ = load_prior(f"builtin:{space}" if name == "base" else str(prior_file), space)
            images = sample(prior, prompts, torch.Generator().manual_seed(11)).permute(0, 2, 3, 1)
            good = 0
            for i, image in enumerate(images):
                quality = judge(image, describe(word), VIEWS[i % len(VIEWS)])
                if word in PRIMITIVES:
                    mask = object_mask(image)
                    color = image[mask].median(0).values if mask.any() else image.mean((0, 1))
                    kept = delta_e(color[None], main_color[None]).item() > COLOR_WORDS_APART
                else:
                    kept = quality.color_right
                good += int(quality.silhouette_iou >= 0.5 and kept)
            shares[name] = round(good / samples, 3)
        out[space] = shares
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--keep", type=Path, default=None, help="Keep (and reuse) files here.")
    parser.add_argument("--only", choices=sorted(SUBJECTS), default=None)
    parser.add_argument(
        "--shading",
        choices=("random", "diffuse"),
        default="random",
        help="The views' shading: as the world's pictures (random), or lit (diffuse).",
    )
    parser.add_argument("extra", nargs="*", help="More `m3d personalize` arguments.")
    args = parser.parse_args()
    from m3d.world.captions import Description

    root = args.keep or Path(tempfile.mkdtemp(prefix="m3d-personalize-"))
    for word, colors in SUBJECTS.items():
        if args.only and word != args.only:
            continue
        subject = Description(word, colors)
        folder = root / args.shading / word
        views = write_views(subject, folder / "views", args.shading)
        prior = folder / f"{word}.prior"
        seconds = None
        if not prior.exists():
            start = time.perf_counter()
            subprocess.run(
                [
                    M3D,
                    "personalize",
                    *map(str, views),
                    "--token",
                    "[V]",
                    "--class-word",
                    word,
                    "-o",
                    str(prior),
                    *args.extra,
                ],
                check=True,
            )
            seconds = round(time.perf_counter() - start, 1)
        personal = folder / "personal.glb"
        personal_seconds = pipeline(f"a [V] {word}", prior, personal)
        plain = folder / "plain.glb"
        plain_seconds = pipeline(f"a {word}", None, plain)
        emit(
            subject=word,
            shading=args.shading,
            personalize_seconds=seconds,
            personalized=scores(personal, subject),
            plain=scores(plain, subject),
            pipeline_seconds={
                "personalized": round(personal_seconds),
                "plain": round(plain_seconds),
            },
            drift=drift(prior, word, subject),
            threshold=COLOR_WORDS_APART,
        )


if __name__ == "__main__":
    main()
