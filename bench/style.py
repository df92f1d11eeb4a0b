"""Images as guidance on the builtin world (`cpu` preset): style, its ablations, content, cost.

Every reference image is a render of the world itself (m3d.world.render, as the builtin priors'
recipes render theirs: 32², diffuse shading, a random background), written as PNG and given to
the real commands (`m3d coarse --style IMAGE`, `--reference VIEW=IMAGE`); each field is judged
by `m3d eval` against world captions. Parts (`--part`, repeatable; default all):

- `style`: five pairs of a shape-only prompt ("a cube") and a style image of another object in
  a colour (two with a pattern), each run with and without --style. A run takes the style
  when its colour error against the prompt's shape in the style's colour is below 8.1, and
  keeps its shape when its IoU with the prompt's shape is at least 0.5 and above its IoU with
  the style image's shape. Goal: 4 of 5 with --style; none of the runs without it.
- `ablation`: the first pair with w_joint swept (w_text 50) and the threshold swept (50,50):
  colour error, IoU with the prompt's shape and with the style's; the plot `--plot PNG`.
- `content`: "a mug" with front, side and back renders of the mug as --reference, and without,
  over `--seeds` seeds. Goal: front_score above 0.5 (the handle on its side) in 2 of 3.
- `prior`: how much the prior's prediction moves with the style image, against how much it moves
  with the prompt, on renders of the first pair's prompt shape at the timesteps below the
  threshold: median of |eps(text, image) - eps(text)| / |eps(text) - eps()| (the image term's
  share of the guidance at equal weights; what the other parts can take from the prior).
- `cost`: one SDS step on the cpu preset's coarse batch with and without a style image (the
  extended guidance's one more denoiser batch; median of `--repeats`), and the whole pipeline
  (coarse, refine with the latent prior beside the pixel prior, export) with and without
  --style, wall time. Goal: at most 1.6 times.

Runs go `--jobs` at a time, each with one thread (OMP_NUM_THREADS=1). One JSON line per run,
then one per summary.

    .venv/bin/python bench/style.py --prior PIXEL.prior --latent-prior LATENT.prior
        [--part style|ablation|content|cost] [--jobs 2] [--seeds 3] [--iters N]
        [--keep DIR] [--plot docs/style-ablation.png]
    .venv/bin/python bench/style.py --prior P --plot docs/style-ablation.png --from LINES.jsonl
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import COLOR_WORDS_APART, M3D, emit, m3d_eval, median_seconds  # noqa: E402

from m3d.formats.images import write_image  # noqa: E402
from m3d.render.cameras import COARSE_CAMERAS, Cameras, sample_cameras  # noqa: E402
from m3d.world.captions import caption, describe  # noqa: E402
from m3d.world.render import render  # noqa: E402

PAIRS = [  # (prompt's shape, the style: its object, colour, pattern, pattern colour)
    ("cube", ("torus", "red", "plain", None)),
    ("sphere", ("cone", "blue", "plain", None)),
    ("torus", ("cylinder", "yellow", "plain", None)),
    ("cylinder", ("cube", "green", "stripes", "white")),
    ("cone", ("sphere", "purple", "dots", "yellow")),
]
JOINT = (0.0, 25.0, 50.0, 100.0, 200.0)  # w_joint of the ablation, beside w_text 50
BELOW = (0.0, 0.25, 0.5, 0.75, 1.0)  # the ablation's thresholds, at 50,50
SHAPE_KEPT = 0.5  # IoU with the prompt's shape
FRONT_RIGHT = 0.5  # front_score above it: the feature on its side, not mirrored
VIEWS = {"front": 0.0, "side": 90.0, "back": 180.0}
REFERENCE_SIZE = 32
COLOUR_AXIS = 60.0  # the plot's colour-error axis


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--prior", required=True, help="An image-conditioned pixel prior file.")
    parser.add_argument("--latent-prior", default=None, help="Its latent prior (cost: refine).")
    parser.add_argument("--part", action="append", choices=list(PARTS))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--iters", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--keep", default=None)
    parser.add_argument("--plot", default=None, help="Where to draw the ablation (PNG).")
    parser.add_argument("--from", dest="lines", default=None, help="Draw --plot from these lines.")
    args = parser.parse_args()
    if args.lines:  # the plot of an ablation run before, from its JSON lines
        lines = Path(args.lines).read_text().splitlines()
        table = [json.loads(line) for line in lines if '"style_ablation"' in line]
        plot(table, Path(args.plot))
        return
    folder = Path(args.keep or tempfile.mkdtemp())
    folder.mkdir(parents=True, exist_ok=True)
    parts = args.part or list(PARTS)
    for part in parts:
        PARTS[part](folder, args)


# --- the reference images -------------------------------------------------------------------


def picture(description, cameras: Cameras, path: Path, seed: int) -> Path:
    """The first view of a render of `description`, as the priors' recipes render references."""
    generator = torch.Generator().manual_seed(seed)
    shot = render(description, cameras, REFERENCE_SIZE, generator, "diffuse")
    write_image(path, shot.images[0].numpy())
    return path


def style_image(style, folder: Path, seed: int = 0) -> Path:
    obj, color, pattern, ink = style
    description = describe(obj, color, pattern, ink)
    cameras = sample_cameras(1, COARSE_CAMERAS, torch.Generator().manual_seed(seed))
    name = caption(description).replace(" ", "-")
    return picture(description, cameras, folder / f"style-{name}.png", seed)


def view_images(description, folder: Path, seed: int = 0) -> dict[str, Path]:
    """Renders of `description` from its front, side and back (elevation 15°)."""
    drawn = sample_cameras(1, COARSE_CAMERAS, torch.Generator().manual_seed(seed))
    found = {}
    for view, azimuth in VIEWS.items():
        cameras = Cameras(
            torch.tensor([15.0]),
            torch.tensor([azimuth]),
            drawn.distance,
            drawn.focal,
            drawn.light_position,
        )
        path = folder / f"{caption(description).replace(' ', '-')}-{view}.png"
        found[view] = picture(description, cameras, path, seed)
    return found


# --- runs -------------------------------------------------------------------------------------


def coarse(prompt: str, out: Path, args, seed: int = 0, extra: tuple[str, ...] = ()) -> float:
    """Seconds of `m3d coarse PROMPT` with the pixel prior (one thread)."""
    command = [M3D, "coarse", prompt, "--prior", args.prior, "--seed", str(seed), "-q"]
    command += ["--iters", str(args.iters)] if args.iters else []
    command += [*extra, "-o", str(out), "--overwrite"]
    return _timed(command)


def _timed(command: list[str]) -> float:
    start = time.perf_counter()
    done = subprocess.run(command, env=_one_thread(), capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"bench/style.py: {' '.join(command)}: {done.stderr.strip()}")
    return time.perf_counter() - start


def _one_thread() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def judged(field: Path, shape: str, style) -> dict:
    """The field's colour error against `shape` in the style's colour, its IoU with `shape` and
    with the style's object, and for a patterned style its pattern score."""
    obj, color, pattern, ink = style
    plain = m3d_eval(field, caption(describe(shape, color)))
    other = m3d_eval(field, caption(describe(obj, color)))
    scores = {"color_error": plain["color_error"], "iou": plain["iou"], "iou_style": other["iou"]}
    if pattern != "plain":
        scores["pattern_score"] = m3d_eval(field, caption(describe(shape, color, pattern, ink)))[
            "pattern_score"
        ]
    taken = scores["color_error"] is not None and scores["color_error"] < COLOR_WORDS_APART
    kept = scores["iou"] >= SHAPE_KEPT and scores["iou"] > scores["iou_style"]
    return {**scores, "colour_taken": taken, "shape_kept": kept}


def _pool(jobs, work, args) -> list:
    with ThreadPoolExecutor(args.jobs) as pool:
        return list(pool.map(work, jobs))


# --- parts ------------------------------------------------------------------------------------


def style_part(folder: Path, args) -> None:
    images = {shape: style_image(style, folder) for shape, style in PAIRS}

    def work(job):
        (shape, style), styled = job
        prompt = f"a {shape}"
        out = folder / f"{shape}-{'styled' if styled else 'plain'}.field.m3d"
        extra = ("--style", str(images[shape])) if styled else ()
        seconds = coarse(prompt, out, args, extra=extra)
        record = {"bench": "style", "prompt": prompt, "style": caption(describe(*style))}
        record |= {"with_style": styled, "seconds": round(seconds, 1), **judged(out, shape, style)}
        emit(**record)
        return record

    runs = _pool([(pair, styled) for pair in PAIRS for styled in (True, False)], work, args)
    for styled in (True, False):
        mine = [r for r in runs if r["with_style"] == styled]
        emit(
            bench="style_summary",
            with_style=styled,
            colour_taken=sum(r["colour_taken"] for r in mine),
            colour_and_shape=sum(r["colour_taken"] and r["shape_kept"] for r in mine),
            runs=len(mine),
            median_color_error=statistics.median(r["color_error"] for r in mine),
            median_iou=statistics.median(r["iou"] for r in mine),
            median_seconds=statistics.median(r["seconds"] for r in mine),
        )


def ablation_part(folder: Path, args) -> None:
    shape, style = PAIRS[0]
    image = style_image(style, folder)
    jobs = [("joint", (50.0, j), 0.5) for j in JOINT] + [("below", (50.0, 50.0), b) for b in BELOW]
    done: dict = {}

    def work(job):
        weights, below = job[1], job[2]
        key = (weights, below)
        out = folder / f"ablation-{weights[1]:g}-{below:g}.field.m3d"
        flags = ("--style", str(image), "--style-weights", f"{weights[0]:g},{weights[1]:g}")
        seconds = coarse(f"a {shape}", out, args, extra=(*flags, "--style-below", f"{below:g}"))
        done[key] = {"seconds": round(seconds, 1), **judged(out, shape, style)}
        return key

    unique = list(dict.fromkeys((w, b) for _, w, b in jobs))  # 50,50 at 0.5 is in both sweeps
    _pool([(None, w, b) for w, b in unique], work, args)
    table = []
    for sweep, weights, below in jobs:
        record = {"bench": "style_ablation", "sweep": sweep, "w_text": weights[0]}
        record |= {"w_joint": weights[1], "below": below, **done[(weights, below)]}
        emit(**record)
        table.append(record)
    if args.plot:
        plot(table, Path(args.plot))


def content_part(folder: Path, args) -> None:
    mug = describe("mug")
    images = view_images(mug, folder)
    flags = tuple(f for view, path in images.items() for f in ("--reference", f"{view}={path}"))

    def work(job):
        seed, referenced = job
        out = folder / f"mug-{seed}-{'refs' if referenced else 'words'}.field.m3d"
        seconds = coarse("a mug", out, args, seed, flags if referenced else ())
        scores = m3d_eval(out, "a mug")
        record = {"bench": "content", "seed": seed, "references": referenced}
        record |= {"front_score": scores["front_score"], "iou": scores["iou"]}
        record |= {"color_error": scores["color_error"], "seconds": round(seconds, 1)}
        emit(**record)
        return record

    jobs = [(seed, r) for seed in range(args.seeds) for r in (True, False)]
    runs = _pool(jobs, work, args)
    for referenced in (True, False):
        mine = [r for r in runs if r["references"] == referenced]
        right = sum((r["front_score"] or 0) > FRONT_RIGHT for r in mine)
        emit(bench="content_summary", references=referenced, front_right=right, seeds=len(mine))


def cost_part(folder: Path, args) -> None:
    from dataclasses import replace

    from m3d.formats.images import read_picture
    from m3d.priors.load import open_prior
    from m3d.priors.references import References
    from m3d.priors.sds import sds
    from m3d.stages.config import PRESETS
    from m3d.stages.guidance import picture_tensor
    from m3d.stages.sds_loop import sds_config

    torch.set_num_threads(1)
    prior = open_prior(args.prior, "pixel").model
    cfg = replace(PRESETS["cpu"].coarse, guidance_scale=prior.coarse_guidance_scale)
    size = (cfg.batch, 3, cfg.resolution, cfg.resolution)
    images = torch.rand(size, generator=torch.Generator().manual_seed(0)).requires_grad_()
    prompts = [f"a {PAIRS[0][0]}, front view"] * cfg.batch
    picture = picture_tensor(read_picture(style_image(PAIRS[0][1], folder)))
    tokens = References.encode(prior, {"style": picture}).tokens.expand(cfg.batch, -1, -1)

    def step(config, reference):
        def once():
            generator = torch.Generator().manual_seed(0)
            out = sds(prior, images, prompts, config, generator, None, 0, None, reference)
            out.loss.backward()

        return once

    without = median_seconds(step(sds_config(cfg), None), args.repeats)
    styled = median_seconds(step(sds_config(cfg, guided=True), tokens), args.repeats)
    record = {"bench": "style_sds_step", "batch": cfg.batch, "seconds_without": round(without, 4)}
    emit(**record, seconds_with=round(styled, 4), ratio=round(styled / without, 2))
    if args.latent_prior:
        image = style_image(PAIRS[0][1], folder)
        seconds = {s: pipeline(folder, args, image if s else None) for s in (False, True)}
        emit(
            bench="style_pipeline",
            seconds_without=round(seconds[False], 1),
            seconds_with=round(seconds[True], 1),
            ratio=round(seconds[True] / seconds[False], 2),
        )


def prior_part(folder: Path, args) -> None:
    from m3d.formats.images import read_picture
    from m3d.priors.load import open_prior
    from m3d.priors.protocol import add_noise
    from m3d.stages.guidance import picture_tensor

    prior = open_prior(args.prior, "pixel").model
    shape, style = PAIRS[0]
    picture = picture_tensor(read_picture(style_image(style, folder)))
    generator = torch.Generator().manual_seed(0)
    cameras = sample_cameras(16, COARSE_CAMERAS, generator)
    shot = render(describe(shape, "white"), cameras, prior.image_size, generator, "diffuse")
    x = prior.encode_images(shot.images.permute(0, 3, 1, 2))
    prompts = [f"a {shape}, {view} view" for view in cameras.view_labels()]
    embedding = prior.encode_prompts(prompts, [""] * len(prompts))
    with torch.no_grad():
        tokens = prior.encode_references(picture).expand(len(x), -1, -1)
        shares = {}
        for fraction in (0.1, 0.25, 0.4):
            t = torch.full((len(x),), int(fraction * prior.schedule.steps))
            noise = torch.randn(x.shape, generator=generator)
            noisy = add_noise(prior.schedule, x, noise, t)
            empty = prior.predict_noise(noisy, t, embedding.uncond)
            text = prior.predict_noise(noisy, t, embedding.cond)
            both = prior.predict_noise(noisy, t, embedding.cond, None, tokens)
            image = (both - text).flatten(1).norm(dim=1)
            shares[fraction] = float((image / (text - empty).flatten(1).norm(dim=1)).median())
    emit(bench="style_prior", image_share={f"t={k:g}": round(v, 3) for k, v in shares.items()})


def pipeline(folder: Path, args, image: Path | None) -> float:
    """Seconds of coarse, refine and export of the first pair's prompt, with `image` as style."""
    name = "styled" if image else "plain"
    field, mesh = folder / f"pipe-{name}.field.m3d", folder / f"pipe-{name}.mesh.m3d"
    extra = ("--style", str(image)) if image else ()
    total = coarse(f"a {PAIRS[0][0]}", field, args, extra=extra)
    refine = [M3D, "refine", str(field), "--prior", args.latent_prior, "--pixel-prior", args.prior]
    refine += ["--iters", str(args.iters)] if args.iters else []
    total += _timed([*refine, *extra, "-q", "-o", str(mesh), "--overwrite"])
    total += _timed(
        [M3D, "export", str(mesh), "-q", "-o", str(folder / f"{name}.glb"), "--overwrite"]
    )
    return total


PARTS = {
    "style": style_part,
    "ablation": ablation_part,
    "content": content_part,
    "prior": prior_part,
    "cost": cost_part,
}


# --- the plot ---------------------------------------------------------------------------------


def plot(table: list[dict], path: Path) -> None:
    """Two panels, w_joint and the threshold: colour error (against the style's colour, lower
    is taken) and IoU with the prompt's shape and with the style's, as lines."""
    from PIL import Image, ImageDraw

    width, height, margin = 900, 380, 60
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    panels = [("joint", "w_joint (w_text 50)", "w_joint"), ("below", "threshold (50,50)", "below")]
    series = [("color_error", COLOUR_AXIS, (200, 40, 40)), ("iou", 1.0, (40, 90, 200))]
    series += [("iou_style", 1.0, (120, 120, 120))]
    side = (width - 3 * margin) // 2
    for p, (sweep, title, key) in enumerate(panels):
        rows = sorted((r for r in table if r["sweep"] == sweep), key=lambda r: r[key])
        left, top, bottom = margin + p * (side + margin), 40, height - margin
        draw.rectangle([left, top, left + side, bottom], outline="black")
        draw.text((left, 12), title, fill="black")
        for share in (0.0, 0.5, 1.0):  # the axes: colour error 0 to COLOUR_AXIS, IoU 0 to 1
            y = bottom - (bottom - top) * share
            draw.text((left - 26, y - 6), f"{COLOUR_AXIS * share:g}", fill=(200, 40, 40))
            draw.text((left + side + 4, y - 6), f"{share:g}", fill=(40, 90, 200))
        xs = [r[key] for r in rows]
        low, high = min(xs), max(xs) or 1.0
        cut = top + (bottom - top) * (1 - COLOR_WORDS_APART / COLOUR_AXIS)
        draw.line([left, cut, left + side, cut], fill=(230, 170, 170))
        for name, scale, colour in series:
            points = [
                (
                    left + side * (r[key] - low) / ((high - low) or 1.0),
                    bottom - (bottom - top) * min(1.0, (r[name] or 0.0) / scale),
                )
                for r in rows
            ]
            draw.line(points, fill=colour, width=2)
            for x, y in points:
                draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colour)
        for r in rows:
            x = left + side * (r[key] - low) / ((high - low) or 1.0)
            draw.text((x - 8, bottom + 6), f"{r[key]:g}", fill="black")
    legend = "red: colour error (left axis; pale line: 8.1, the colour taken below it)   "
    legend += "blue: IoU with the prompt's shape   grey: IoU with the style image's shape (right)"
    draw.text((margin, height - 22), legend, fill="black")
    image.save(path)


if __name__ == "__main__":
    main()
