"""The builtin priors' acceptance suite: the fast judgement of a candidate pair before any full
benchmark (about 10 minutes on the project's 2-core CPU).

On held-out captions: the pixel prior's samples of plain primitives (colour right, silhouette)
and of composites, its denoising loss, and how much it uses the view word and (camera-aware) the
camera; the latent prior's patterned samples (the pattern shown, and in its roles: the base
colour and the pattern's covering the body in the world's shares; and the same judge on the
world's own renders, what a perfect prior reaches), its plain colours and loss; then where
score distillation settles each world colour (bench/sds_colour.py) in the coarse stage (the
pixel prior) and in refine (the latent prior with the pixel prior beside it).

    .venv/bin/python bench/prior_acceptance.py [--pixel builtin:pixel|FILE] \
        [--latent builtin:latent|FILE] [--jobs 2] [--skip-sds] [--smoke]

`--smoke` judges one caption of each kind (a check that the suite runs, as training/gpu.sh's
CPU run does; its figures mean nothing).

One JSON line per measure (`acceptance`), then `acceptance_summary` with the figures the
priors' goals are stated in (docs/builtin-priors.md).
"""

import argparse
import random
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(1, str(Path(__file__).parents[1]))  # the repository root: the training package
from common import emit  # noqa: E402
from sds_colour import measure as settle  # noqa: E402

COLOURS = ("red", "green", "blue", "yellow", "orange", "purple", "white", "pink", "brown")
"""The world's colours but black, whose albedo scale has no brightness to settle."""
ROLE_SHARES = {"dots": (0.0, 0.35), "stripes": (0.2, 0.8), "checks": (0.2, 0.8)}
"""The pattern colour's share of the main part's pixels where base and pattern are in their
roles (ground-truth renders of held-out captions: dots 0.11, stripes 0.49, checks 0.52 on
average); a swap shows as dots of the base colour on a body of the pattern's."""


def in_role(quality, pattern: str) -> bool:
    low, high = ROLE_SHARES[pattern]
    return quality.shown and low <= quality.ink_share <= high


def samples(args) -> dict:
    """Sample judgements of one prior (a process of its own)."""
    import torch

    from m3d.priors.load import load_prior
    from m3d.world.captions import all_descriptions
    from m3d.world.objects import OBJECTS, PRIMITIVES
    from training.pools import split
    from training.quality import (
        camera_gain,
        camera_use,
        fixed_renders,
        judge,
        judge_pattern,
        mean_denoising_loss,
        samples_by_view,
        view_use,
    )

    space, name, smoke = args
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    few = (lambda n: 1) if smoke else (lambda n: n)
    prior, _ = load_prior(name, space)
    heldout = [d for d in all_descriptions() if split(d) == "heldout"]
    plain = [d for d in heldout if d.object in PRIMITIVES and d.pattern == "plain"]
    fronted = [d for d in heldout if OBJECTS[d.object].front is not None]
    fronts = random.Random(4).sample(fronted, few(min(6, len(fronted))))
    out = {
        "prior": name,
        "space": space,
        "loss": mean_denoising_loss(prior, random.Random(2).sample(heldout, few(32))),
        "view_use": view_use(prior, fronts)["gain"],
        "camera_use": camera_use(prior, fronts)["gain"] if prior.camera_aware else None,
        "camera_gain": (
            camera_gain(prior, random.Random(5).sample(heldout, few(16)))["gain"]
            if prior.camera_aware
            else None
        ),
    }
    count = few(10 if space == "pixel" else 5)
    chosen = random.Random(0).sample(plain, min(count, len(plain)))
    judged = [judge(i, d, v) for d, v, i in samples_by_view(prior, chosen, 2)]
    out["samples_right"] = sum(q.color_right and q.silhouette_iou >= 0.5 for q in judged) / len(
        judged
    )
    out["color_right"] = sum(q.color_right for q in judged) / len(judged)
    if space == "pixel":
        composites = [d for d in heldout if d.object not in PRIMITIVES]
        chosen = random.Random(5).sample(composites, few(min(6, len(composites))))
        judged = [judge(i, d, v) for d, v, i in samples_by_view(prior, chosen, 1)]
        out["composites_right"] = sum(
            q.color_right and q.silhouette_iou >= 0.5 for q in judged
        ) / len(judged)
    else:
        patterned = [d for d in heldout if d.object in PRIMITIVES and d.pattern != "plain"]
        chosen = random.Random(1).sample(patterned, few(min(20, len(patterned))))
        judged = [(judge_pattern(i, d), d) for d, _, i in samples_by_view(prior, chosen, 1)]
        out["pattern_shown"] = sum(q.shown for q, _ in judged) / len(judged)
        out["pattern_in_role"] = sum(in_role(q, d.pattern) for q, d in judged) / len(judged)
        truth = [
            (judge_pattern(image, chosen[k]), chosen[k])
            for k, (result, _) in enumerate(fixed_renders(prior.image_size, chosen, 4, g))
            for image in result.images
        ]
        out["ground_truth_pattern_in_role"] = sum(in_role(q, d.pattern) for q, d in truth) / len(
            truth
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--pixel", default="builtin:pixel")
    parser.add_argument("--latent", default="builtin:latent")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--skip-sds", action="store_true", help="samples and losses only")
    parser.add_argument("--smoke", action="store_true", help="one caption of each kind")
    args = parser.parse_args()
    with ProcessPoolExecutor(args.jobs) as pool:
        tasks = [("pixel", args.pixel, args.smoke), ("latent", args.latent, args.smoke)]
        judged = list(pool.map(samples, tasks))
        settled = []
        if not args.skip_sds:
            tasks = [(args.pixel, c, "coarse") for c in COLOURS]
            tasks += [(args.latent, c, "refine") for c in COLOURS]
            settled = list(
                pool.map(
                    settle,
                    *zip(*tasks, strict=True),
                    *([[None] * len(tasks)] * 2),  # the stage's own guidance and timesteps
                    ["cube"] * len(tasks),
                    ["sds"] * len(tasks),
                    *([[None] * len(tasks)] * 4),  # weight, guidance, environment, background
                    [args.pixel if stage == "refine" else None for _, _, stage in tasks],
                )
            )
    for result in judged:
        emit(bench="acceptance", **result)
    for result in settled:
        emit(bench="acceptance_sds_colour", **result)
    pixel, latent = judged
    summary = {
        "pixel": args.pixel,
        "latent": args.latent,
        "samples_right": pixel["samples_right"],
        "composites_right": pixel["composites_right"],
        "view_use": pixel["view_use"],
        "camera_use": pixel["camera_use"],
        "camera_gain": pixel["camera_gain"],
        "latent_pattern_in_role": latent["pattern_in_role"],
        "ground_truth_pattern_in_role": latent["ground_truth_pattern_in_role"],
        "latent_camera_use": latent["camera_use"],
    }
    for stage in ("coarse", "refine"):
        scales = {r["colour"]: r["fixed_scale"] for r in settled if r["stage"] == stage}
        if scales:
            summary[f"{stage}_settles"] = scales
            inside = [s is not None and 0.85 <= s <= 1.15 for s in scales.values()]
            summary[f"{stage}_colours_within_15pct"] = sum(inside)
            off = [abs(1 - s) if s is not None else 1.0 for s in scales.values()]
            summary[f"{stage}_median_off"] = round(statistics.median(off), 3)
    emit(bench="acceptance_summary", **summary)


if __name__ == "__main__":
    main()
