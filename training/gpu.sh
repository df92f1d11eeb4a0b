#!/usr/bin/env bash
# The builtin priors' campaign runs on one CUDA GPU, sized for about 8 minutes of an H100:
# the pixel run and the latent run continued from the repository's resume points
# (training/resume/, else as training/campaign.toml begins them) with large batches in
# bfloat16 (python -m training.accelerated), then the acceptance suite of both results.
#
#   OUT=out training/gpu.sh            # from the repository root, with the project's .venv
#   DEVICE=cpu SMOKE=1 OUT=out training/gpu.sh   # a few steps on the CPU (a test runs this)
#
# Writes OUT/pixel.prior and OUT/latent.prior (training files: continue them on the CPU by
# copying each to the campaign's state, STATE/NAME/run.prior, or ship them with
# `python -m training.ship`) and OUT/acceptance.jsonl (bench/prior_acceptance.py), and logs to
# stderr. Exit status: 2 without the device (one line on stderr), 1 if a part failed, else 0.

set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
OUT=${OUT:-out}
DEVICE=${DEVICE:-cuda}
SMOKE=${SMOKE:-0}
export PYTHONPATH=.

if [ "$DEVICE" = cuda ] && ! "$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    echo "training/gpu.sh: no CUDA device is available to torch ($PY); run it on a machine with one, or DEVICE=cpu SMOKE=1" >&2
    exit 2
fi
mkdir -p "$OUT"
status=0
if [ "$SMOKE" = 1 ]; then
    pixel=(--minutes 5 --max-steps 2 --batch 8 --workers 0)
    latent=(--minutes 5 --max-steps 2 --batch 8 --workers 0 --pool-scenes 4)
    acceptance=(--skip-sds --jobs 1 --smoke)
else
    pixel=(--minutes 3.5 --batch 1024)
    latent=(--minutes 2.5 --batch 256)
    acceptance=(--jobs 12)
fi

# 1. The pixel run (its batches rendered on the CPU by the other cores).
timeout 330 "$PY" -m training.accelerated pixel --device "$DEVICE" "${pixel[@]}" -o "$OUT/pixel.prior" || status=1
# 2. The latent run (its pool rendered first, in parallel).
timeout 300 "$PY" -m training.accelerated latent --device "$DEVICE" "${latent[@]}" -o "$OUT/latent.prior" || status=1
# 3. The acceptance suite of what they reached (on the CPU cores).
if [ -f "$OUT/pixel.prior" ] && [ -f "$OUT/latent.prior" ]; then
    timeout 150 "$PY" bench/prior_acceptance.py --pixel "$OUT/pixel.prior" --latent "$OUT/latent.prior" \
        "${acceptance[@]}" > "$OUT/acceptance.jsonl" || status=1
else
    status=1
fi
exit $status
