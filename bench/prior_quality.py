"""Held-out quality of a builtin prior: colour, silhouette and (latent prior) pattern rates.

Captions: primitives in one colour that training never showed (held out) and, for comparison,
as many training ones; every view label; `--samples` samples each. For a latent prior, also
patterned captions of both splits: the share of samples showing the prompted pattern. And how
much the denoiser uses its prompt (`prompt_use`: noise-prediction error with the right caption
against another one, at t = 300) and, on the objects with a front, its view word (`view_use`:
front and back views with their own view word against the opposite one) and, for a
camera-aware prior, its camera (`camera_use`: each view's camera against it turned half-way
round) and, for an image-conditioned prior, its style reference (`reference_use`: 16 held-out
primitives with a reference in their own style against another's, no prompt, at t = 300 and
600). `--uses-only` measures the losses and these uses alone, without sampling (a minute).

    .venv/bin/python bench/prior_quality.py [builtin:pixel|builtin:latent|FILE] \
        [--captions 10] [--samples 2] [--guidance-scale G (default: the prior's own)] \
        [--uses-only]

For a latent prior it also judges ground-truth renders of the same patterned captions (8 views
each): the share a perfect prior would reach.
"""

import argparse
import random
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(1, str(Path(__file__).parents[1]))  # the repository root: the training package
from common import emit  # noqa: E402

from m3d.priors.load import load_prior  # noqa: E402
from m3d.priors.sample import sample_guidance  # noqa: E402
from m3d.world.captions import all_descriptions  # noqa: E402
from m3d.world.objects import OBJECTS, PRIMITIVES  # noqa: E402
from training.pools import split  # noqa: E402
from training.quality import (  # noqa: E402
    camera_use,
    ground_truth_patterns,
    mean_denoising_loss,
    measure,
    measure_patterns,
    prompt_use,
    reference_use,
    view_use,
)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("prior", nargs="?", default="builtin:pixel")
    parser.add_argument("--captions", type=int, default=10)
    parser.add_argument("--samples", type=int, default=2)
    parser.add_argument("--steps", type=int, default=50, help="DDIM steps per sample")
    parser.add_argument(
        "--guidance-scale", type=float, default=None, help="default: the prior's own"
    )
    parser.add_argument("--uses-only", action="store_true", help="no sampling")
    args = parser.parse_args()
    prior, _ = load_prior(args.prior, "pixel")
    g = sample_guidance(prior) if args.guidance_scale is None else args.guidance_scale
    primitives = [d for d in all_descriptions() if d.object in PRIMITIVES]
    for name in ("heldout", "train"):
        every = [d for d in all_descriptions() if split(d) == name]
        loss = mean_denoising_loss(prior, random.Random(2).sample(every, 32))
        emit(bench="prior_loss", prior=args.prior, split=name, captions=32, loss=loss)
        used = prompt_use(prior, random.Random(3).sample(every, 8))
        emit(bench="prior_prompt_use", prior=args.prior, split=name, captions=8, **used)
        fronted = [d for d in every if OBJECTS[d.object].front is not None]
        fronts = random.Random(4).sample(fronted, min(6, len(fronted)))
        if fronts:
            used = view_use(prior, fronts)
            emit(bench="prior_view_use", prior=args.prior, split=name, captions=len(fronts), **used)
            if prior.camera_aware:
                used = camera_use(prior, fronts)
                emit(
                    bench="prior_camera_use",
                    prior=args.prior,
                    split=name,
                    captions=len(fronts),
                    **used,
                )
        if prior.image_conditioned and name == "heldout":
            styled = random.Random(6).sample([d for d in primitives if split(d) == name], 16)
            for t in (300, 600):
                used = reference_use(prior, styled, timestep=t)
                emit(bench="prior_reference_use", prior=args.prior, split=name, **used)
        if args.uses_only:
            continue
        plain = [d for d in primitives if split(d) == name and d.pattern == "plain"]
        chosen = random.Random(0).sample(plain, min(args.captions, len(plain)))
        result = measure(prior, chosen, args.samples, steps=args.steps, guidance_scale=g)
        emit(
            bench="prior_quality",
            prior=args.prior,
            split=name,
            captions=len(chosen),
            guidance_scale=g,
            **result,
        )
        if prior.space == "latent":
            patterned = [d for d in primitives if split(d) == name and d.pattern != "plain"]
            chosen = random.Random(1).sample(patterned, min(args.captions, len(patterned)))
            result = measure_patterns(
                prior, chosen, args.samples, steps=args.steps, guidance_scale=g
            )
            emit(
                bench="prior_patterns",
                prior=args.prior,
                split=name,
                captions=len(chosen),
                guidance_scale=g,
                **result,
            )
            truth = ground_truth_patterns(chosen, views=8)
            emit(bench="prior_patterns_ground_truth", split=name, captions=len(chosen), **truth)


if __name__ == "__main__":
    main()
