#!/usr/bin/env bash
# The GPU figures of docs/performance.md ("GPU"), as JSON lines on stdout; logs go to stderr.
#
#   bench/gpu.sh            # from the repository root, with the project's .venv
#   PYTHON=python bench/gpu.sh
#
# 1. the tests marked `gpu` (python -m pytest -m gpu): one `gpu_tests` line;
# 2. the `paper` preset's coarse and refine iterations per second at its batch (32) on CUDA,
#    through the real commands with the builtin priors (bench/gpu_speed.py): one line per stage;
# 3. the hash encoding's forward+backward on CUDA against the naive gather (bench/hashgrid.py);
# 4. image guidance on a real Stable Diffusion with an IP-Adapter (bench/gpu_style.py): coarse
#    and refine with and without --style, when M3D_SD and M3D_IP_ADAPTER name local folders
#    (else one `skipped` line).
# Each part has its own time limit, so the whole stays under 8 minutes on one H100 (10 with
# part 4).
# Exit status: 2 without a CUDA device (one line on stderr), 1 if a part failed, else 0.

set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}

if ! "$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
    echo "bench/gpu.sh: no CUDA device is available to torch ($PY); run it on a machine with one" >&2
    exit 2
fi

status=0
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# 1. The gpu-marked tests (seconds; at most 90).
timeout 90 "$PY" -m pytest -m gpu -q -p no:cacheprovider --junitxml="$work/gpu.xml" >&2
tests=$?
"$PY" - "$work/gpu.xml" "$tests" <<'EOF' || status=1
import json, sys
import xml.etree.ElementTree as ET

path, returncode = sys.argv[1], int(sys.argv[2])
record = {"bench": "gpu_tests", "returncode": returncode}
try:
    suite = ET.parse(path).getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    tests, failures, errors, skipped = (int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped"))
    record |= {"tests": tests, "passed": tests - failures - errors - skipped,
               "failed": failures + errors, "skipped": skipped}
except (OSError, ET.ParseError, AttributeError):
    record["error"] = "no test report (pytest was stopped or did not start)"
print(json.dumps(record, sort_keys=True), flush=True)
sys.exit(0 if returncode == 0 else 1)
EOF

# 2. Coarse and refine at the paper preset (each stage at most 130 s, then stopped and reported).
timeout 300 "$PY" bench/gpu_speed.py --device cuda --preset paper --iters 30 --timeout 130 || status=1

# 3. The hash encoding on CUDA (the paper's and the cpu preset's tables).
timeout 60 "$PY" bench/hashgrid.py --device cuda --repeats 5 || status=1

# 4. Image guidance through an IP-Adapter (each of its four runs at most 40 s).
timeout 200 "$PY" bench/gpu_style.py --device cuda --preset paper --iters 20 --timeout 40 || status=1

exit $status
