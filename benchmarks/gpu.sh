#!/usr/bin/env bash
# Every CUDA test (the `cuda` marker; CI has no GPU and skips them, counting them at the end of
# its run). Run on a machine with a CUDA device: bash benchmarks/gpu.sh [extra pytest args]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
"$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: run this on a GPU machine')"
exec "$PY" -m pytest -q -m cuda -rs "$@"
