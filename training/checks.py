"""The campaign's quick checks of a prior while it trains (a few minutes on one core).

A smaller draw of the judges of bench/prior_quality.py, on fixed held-out captions, so that the
numbers of one run's checks are comparable with each other: the denoising loss, how much the
prediction uses the prompt, the whole camera, and (on objects with a front) the view word and
the camera's azimuth (front against back), an image-conditioned prior's style reference, and
the share of samples with the right colour (pixel) or the prompted pattern (latent). The full
acceptance suite is bench/prior_quality.py and bench/sds_colour.py (docs/builtin-priors.md).
"""

import random

from m3d.world.captions import all_descriptions
from m3d.world.objects import OBJECTS, PRIMITIVES
from training.pools import split
from training.quality import (
    camera_gain,
    camera_use,
    mean_denoising_loss,
    measure,
    measure_patterns,
    prompt_use,
    reference_use,
    view_use,
)


def quick_checks(prior, captions: int = 6, samples: int = 1) -> dict[str, float]:
    """Scores of `prior` on held-out captions (keys as `status` shows them)."""
    heldout = [d for d in all_descriptions() if split(d) == "heldout"]
    fronted = [d for d in all_descriptions() if OBJECTS[d.object].front is not None]
    fronts = random.Random(4).sample(fronted, 6)
    scores = {
        "loss": mean_denoising_loss(prior, random.Random(2).sample(heldout, 16)),
        "prompt_use": prompt_use(prior, random.Random(3).sample(heldout, 8))["gain"],
        "view_use": view_use(prior, fronts, views=16)["gain"],
    }
    if prior.camera_aware:
        scores["camera_use"] = camera_use(prior, fronts, views=16)["gain"]
        scores["camera_gain"] = camera_gain(prior, random.Random(5).sample(heldout, 8))["gain"]
    primitives = [d for d in heldout if d.object in PRIMITIVES]
    if prior.image_conditioned:
        styled = random.Random(6).sample(primitives, min(8, len(primitives)))
        scores["reference_use"] = reference_use(prior, styled)["gain"]
    if prior.space == "pixel":
        plain = [d for d in primitives if d.pattern == "plain"]
        chosen = random.Random(0).sample(plain, min(captions, len(plain)))
        scores["color_right"] = measure(prior, chosen, samples, steps=25)["color_right"]
    else:
        patterned = [d for d in primitives if d.pattern != "plain"]
        chosen = random.Random(1).sample(patterned, min(captions, len(patterned)))
        scores["pattern_shown"] = measure_patterns(prior, chosen, samples, steps=25)[
            "pattern_shown"
        ]
    return scores


WATCHED = ("prompt_use", "reference_use", "camera_gain")
"""The checks whose fall says a branch stopped being read (an encoder fallen to constant
tokens: both campaign encoders did, at ten times the recipe's rate, unseen for hours)."""
FALLEN = 0.25
"""A watched check has fallen when it is below this share of its best so far..."""
READ = 0.02
"""...and that best was at least this (a gain that was read at all)."""


def alarms(earlier: list[dict[str, float]], scores: dict[str, float]) -> list[str]:
    """What in `scores` (a check) has fallen against the run's `earlier` checks: one line each,
    naming the check, its best and where it is now."""
    found = []
    for key in WATCHED:
        best = max((c[key] for c in earlier if key in c), default=None)
        if best is not None and best >= READ and key in scores and scores[key] < FALLEN * best:
            found.append(f"{key} fell from {best:.3g} to {scores[key]:.3g}")
    return found
