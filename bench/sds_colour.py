"""Where score distillation pulls each world colour: the fixed point of an albedo scale.

For each colour word, ground-truth renders of a plain primitive (`--object`, a cube unless
told) are soft-shaded as the stage shades its lit views (over the world renders' random
backgrounds), with the albedo scaled by k (the render is linear in the albedo: a render with
the colour and one in black give every k exactly; unclamped, so at 1.2 bright colours pass 1,
which an albedo cannot). The stage's score-distillation gradient with respect to k (SDS, or
interval score matching with `--score ism`), averaged over the same views, timesteps and noise
at every k, says which way the stage would move the true colour: the k where it changes sign
is where the colour settles. 1 is a prior that keeps the colour, below 1 one that darkens it
(0.5: half as bright). A cheap stand-in for refining true fields, to compare priors and
settings. Refine and edit add the pixel prior that comes with the latent one (the builtin pixel
prior, a personalized file's pixel part) at the stage's `pixel_weight` (`--pixel-weight 0`: the
latent prior alone); `--stage coarse` scores with a pixel prior alone, at the coarse stage's
resolution and settings. `--environment CKPT` puts the views over that checkpoint's environment
map instead, as refine and edit render them, except a `--random-background` share of them, which
keep the world's backgrounds (refine's `random_background`; default: the `cpu` preset's, 0.5).

    .venv/bin/python bench/sds_colour.py [--prior builtin:latent] [--prior FILE ...] \
        [--stage refine|edit|coarse] [--score sds|ism] [--pixel-weight W] \
        [--pixel-guidance-scale G] [--guidance-scale G] [--t-range LOW HIGH] [--object cube] \
        [--environment CKPT [--random-background P]] [--colour yellow ...] [--jobs 2]

One JSON line per prior and colour (`fixed_scale`; null when the gradient does not turn from
brightening to darkening between 0.4 and 1.2), then one per prior with the median and the worst
|1 - fixed_scale| (a null counted as 1).
"""

import argparse
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from itertools import pairwise
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

SCALES = (0.4, 0.6, 0.8, 1.0, 1.2)
VIEWS, ROUNDS = 16, 12  # views per round; rounds (each its own cameras, timesteps and noise)


def fixed_point(scales, gradients) -> float | None:
    """The first scale where the gradient turns from negative (brighten) to positive, linearly
    interpolated."""
    for (k0, g0), (k1, g1) in pairwise(zip(scales, gradients, strict=True)):
        if g0 <= 0 < g1:
            return k0 + (k1 - k0) * -g0 / (g1 - g0)
    return None


def measure(
    prior_name: str,
    colour: str,
    stage: str,
    guidance: float | None,
    t_range: tuple | None,
    obj: str,
    score: str,
    pixel_weight: float | None,
    pixel_guidance: float | None,
    environment: str | None = None,
    random_background: float | None = None,
    companion: str | None = None,
) -> dict:
    """The fixed point of one colour (module docstring); `companion` is the pixel prior beside
    a latent one (default: the one that comes with it, m3d.priors.load.pixel_companion)."""
    import torch

    from m3d.priors.load import load_prior, pixel_companion
    from m3d.priors.protocol import view_prompts
    from m3d.priors.sds import sds
    from m3d.render.cameras import sample_cameras
    from m3d.stages.config import PRESETS, check, scored_as_its_prior
    from m3d.stages.sds_loop import SCORES, pixel_scoring, sds_config, with_guidance
    from m3d.world.captions import caption, describe
    from m3d.world.render import render

    torch.set_num_threads(1)
    space = "pixel" if stage == "coarse" else "latent"
    prior, _ = load_prior(prior_name, space)
    cfg = getattr(PRESETS["cpu"], stage)
    cfg = scored_as_its_prior(cfg, "latent") if stage == "edit" else cfg
    chosen = {"t_range": t_range} if t_range else {}
    chosen |= {"score": score} if stage == "refine" else {}  # edit has SDS only (main checks)
    chosen |= {"pixel_weight": pixel_weight} if pixel_weight is not None else {}
    if random_background is not None:
        chosen |= {"random_background": random_background}
    cfg = check(replace(cfg, guidance_scale=guidance, **chosen))
    own = prior.coarse_guidance_scale if stage == "coarse" else prior.guidance_scale
    cfg = with_guidance(cfg, "guidance_scale", own)
    scoring, weight, pixel = sds_config(cfg), getattr(cfg, "pixel_weight", 0.0), None
    if weight and (companion := companion or pixel_companion(prior_name)):
        pixel, _ = load_prior(companion, "pixel")
        beside = pixel_scoring(
            pixel.beside_guidance_scale if pixel_guidance is None else pixel_guidance
        )
    weight = weight if pixel is not None else 0.0
    truth = describe(obj, colour)
    black = replace(truth, colors=tuple((p, "#000000") for p, _ in truth.colors))
    prompt = caption(truth)
    behind = environment_map(environment) if environment else None
    share = getattr(cfg, "random_background", 0.0) if behind is not None else None
    generator = torch.Generator().manual_seed(0)
    sums = [0.0] * len(SCALES)
    for r in range(ROUNDS):
        cameras = sample_cameras(VIEWS, cfg, generator)
        seed = int(torch.randint(0, 2**31, (), generator=generator))
        lit, dark = (  # equal seeds: equal shading mixes and backgrounds
            render(d, cameras, cfg.resolution, torch.Generator().manual_seed(seed), "soft")
            for d in (truth, black)
        )
        prompts = view_prompts(prompt, cameras.view_labels())
        backdrop = dark.images  # the black object shows its background alone
        if behind is not None:  # the map behind the views the stage would not give a colour
            size = cfg.resolution
            with torch.no_grad():
                sky = behind(cameras.rays(size, size).directions.reshape(-1, 3))
            sky = (1 - lit.masks[..., None]) * sky.view(VIEWS, size, size, 3)
            kept = torch.rand(VIEWS, generator=torch.Generator().manual_seed(2000 + r)) < share
            backdrop = torch.where(kept[:, None, None, None], dark.images, sky)
        for i, k in enumerate(SCALES):
            scale = torch.tensor(k, requires_grad=True)
            images = backdrop + scale * (lit.images - dark.images)
            noise = torch.Generator().manual_seed(1000 + r)  # the same t and noise at every k
            views = images.permute(0, 3, 1, 2)
            shot = cameras.conditioning()  # as the stages give them to camera-aware priors
            loss = SCORES[scoring.score](prior, views, prompts, scoring, noise, None, 0, shot).loss
            if pixel is not None:  # as the stage adds it: after the latent score's draws
                loss = loss + weight * sds(pixel, views, prompts, beside, noise, None, 0, shot).loss
            loss.backward()
            sums[i] += float(scale.grad) / ROUNDS
    return {
        "prior": prior_name,
        "colour": colour,
        "object": obj,
        "stage": stage,
        "score": scoring.score,
        "pixel_weight": weight,
        "pixel_guidance": beside.guidance_scale if pixel is not None else None,
        "guidance": cfg.guidance_scale,
        "t_range": list(cfg.t_range),
        "environment": environment,
        "random_background": share,
        "gradients": dict(zip(map(str, SCALES), (round(g, 3) for g in sums), strict=True)),
        "fixed_scale": fixed_point(SCALES, sums),
    }


def environment_map(path: str):
    """The environment map of a field or dmtet checkpoint (directions to colours)."""
    from m3d.formats.checkpoint import read_checkpoint_file
    from m3d.stages.surfaces import dmtet_model, field_modules

    checkpoint = read_checkpoint_file(path, ("field", "dmtet"))
    if checkpoint.manifest.kind == "dmtet":
        return dmtet_model(checkpoint, path).background
    return field_modules(checkpoint, path)[2]


def main() -> None:
    from m3d.world.appearance import COLORS
    from m3d.world.objects import PRIMITIVES

    parser = argparse.ArgumentParser()
    parser.add_argument("--prior", action="append", help="default: builtin:latent")
    parser.add_argument("--stage", choices=("refine", "edit", "coarse"), default="refine")
    parser.add_argument("--pixel-weight", type=float, help="default: the stage's")
    parser.add_argument("--pixel-guidance-scale", type=float, help="default: the pixel prior's")
    parser.add_argument("--guidance-scale", type=float, help="default: the prior's own")
    parser.add_argument("--t-range", type=float, nargs=2, help="default: the stage's")
    parser.add_argument("--colour", action="append", help="default: every world colour")
    parser.add_argument("--object", default="cube", choices=PRIMITIVES)
    parser.add_argument("--score", choices=("sds", "ism"), default="sds", help="refine only")
    parser.add_argument("--environment", help="a checkpoint: the views over its environment map")
    parser.add_argument(
        "--random-background",
        type=float,
        help="with --stage refine and --environment; default: the cpu preset's",
    )
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    if args.score != "sds" and args.stage != "refine":
        parser.error(f"--score {args.score}: only the refine stage chooses its score")
    if args.environment and args.stage == "coarse":
        parser.error("--environment: the coarse stage learns its own map; refine and edit only")
    if args.random_background is not None and (args.stage != "refine" or not args.environment):
        parser.error("--random-background: only with --stage refine and --environment")
    if args.random_background is not None and not 0 <= args.random_background <= 1:
        parser.error("--random-background: a share, from 0 to 1")
    if args.stage == "coarse" and args.pixel_weight is not None:
        parser.error("--pixel-weight: the coarse stage scores with its pixel prior alone")
    priors = args.prior or ["builtin:pixel" if args.stage == "coarse" else "builtin:latent"]
    colours = args.colour or list(COLORS)
    t_range = tuple(args.t_range) if args.t_range else None
    tasks = [
        (
            p,
            c,
            args.stage,
            args.guidance_scale,
            t_range,
            args.object,
            args.score,
            args.pixel_weight,
            args.pixel_guidance_scale,
            args.environment,
            args.random_background,
        )
        for p in priors
        for c in colours
    ]
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(measure, *zip(*tasks, strict=True)))
    for r in results:
        emit(bench="sds_colour", **r)
    for p in priors:
        off = [
            abs(1 - r["fixed_scale"]) if r["fixed_scale"] is not None else 1.0
            for r in results
            if r["prior"] == p
        ]
        worst = max(zip(off, colours, strict=True))
        emit(
            bench="sds_colour_summary",
            prior=p,
            stage=args.stage,
            score=args.score,
            object=args.object,
            environment=args.environment,
            median_off=round(statistics.median(off), 3),
            worst_off=round(worst[0], 3),
            worst_colour=worst[1],
        )


if __name__ == "__main__":
    main()
