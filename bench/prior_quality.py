"""Held-out quality of a builtin pixel prior file: colour right and silhouette IoU >= 0.5 rates.

Captions: the held-out primitives in one colour (combinations the training never showed) and, for
comparison, as many training ones; every view label; `--samples` samples each.

    .venv/bin/python bench/prior_quality.py pixel.prior [--captions 10] [--samples 2]
"""

import argparse
import random
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import emit  # noqa: E402

from m3d.formats.checkpoint import checkpoint_from_bytes  # noqa: E402
from m3d.priors.builtin.data import split  # noqa: E402
from m3d.priors.builtin.model import load_builtin_prior  # noqa: E402
from m3d.priors.builtin.quality import measure  # noqa: E402
from m3d.world.captions import all_descriptions  # noqa: E402
from m3d.world.objects import PRIMITIVES  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("prior")
    parser.add_argument("--captions", type=int, default=10)
    parser.add_argument("--samples", type=int, default=2)
    args = parser.parse_args()
    prior = load_builtin_prior(
        checkpoint_from_bytes(Path(args.prior).read_bytes(), args.prior), args.prior
    )
    plain = [d for d in all_descriptions() if d.object in PRIMITIVES and d.pattern == "plain"]
    for name in ("heldout", "train"):
        pool = [d for d in plain if split(d) == name]
        chosen = random.Random(0).sample(pool, min(args.captions, len(pool)))
        result = measure(prior, chosen, args.samples)
        emit(bench="prior_quality", prior=args.prior, split=name, captions=len(chosen), **result)


if __name__ == "__main__":
    main()
