#!/usr/bin/env bash
# The GPU check, one script: every CUDA test (the `cuda` marker; CI has no GPU and skips them),
# then the benchmarks on the CUDA device, each under its own time limit, and one summary at the
# end (exit status and the lines that carry each figure). Meant to finish in under 10 minutes on
# one H100; issue 12's GPU targets are >= 3,000 steps/s at 44,649 particles with multi-level
# vorticity, >= 150 steps/s at 1M particles and a neighbour build < 0.5 ms at 44,649.
#
#   bash benchmarks/gpu.sh            # PYTHON=... to choose the interpreter (default .venv/bin/python)
#   OUT=/some/folder bash benchmarks/gpu.sh   # also keeps every log there
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
OUT=${OUT:-$(mktemp -d)}
mkdir -p "$OUT"
"$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: run this on a GPU machine')" || exit 2
"$PY" -c "import torch; print('device:', torch.cuda.get_device_name(0), '| torch', torch.__version__)" | tee "$OUT/device.txt"

names=()
codes=()
# run NAME SECONDS CMD...: runs CMD with a time limit, keeps its log, records its exit status.
run() {
  local name=$1 limit=$2
  shift 2
  echo "== $name (limit ${limit} s): $*"
  timeout "$limit" "$@" >"$OUT/$name.log" 2>&1
  local rc=$?
  tail -n 15 "$OUT/$name.log"
  names+=("$name")
  codes+=("$rc")
}

run check_kernels 120 "$PY" -m torchsph check-kernels --device cuda
run cuda_tests 240 "$PY" -m pytest -q -m cuda -rs -p no:cacheprovider
run neighbors 60 "$PY" benchmarks/neighbors.py --device cuda --sizes 44649 1000000 --repeats 11 --torch-max 44649
run step_plain 60 "$PY" -m torchsph bench --scene dam_break --steps 50 --warmup 10 --device cuda --json
run step_multilevel 60 "$PY" -m torchsph bench --scene dam_break --steps 50 --warmup 10 --device cuda --vorticity multilevel --json
run step_1m 90 "$PY" -m torchsph bench --scene dam_break --particles 100x100x100 --spacing 0.0165 --steps 10 --warmup 3 --device cuda --no-stages --json
run vorticity 60 "$PY" benchmarks/vorticity.py --device cuda --steps 16 --warmup 4
run generate 90 "$PY" benchmarks/generate.py --device cuda --frames 11 --repeats 1 --skip-3d --json

echo
echo "== summary (logs in $OUT)"
cat "$OUT/device.txt"
status=0
for i in "${!names[@]}"; do
  rc=${codes[$i]}
  verdict=ok
  [ "$rc" -eq 124 ] && verdict="TIMED OUT"
  [ "$rc" -ne 0 ] && [ "$rc" -ne 124 ] && verdict="FAILED (exit $rc)"
  [ "$rc" -ne 0 ] && status=1
  printf '%-16s %s\n' "${names[$i]}" "$verdict"
  grep -E "passed|failed|FAILED|DIFFERS|steps_per_s|step_s|ms|trajectories|overhead" "$OUT/${names[$i]}.log" | tail -n 4 | sed 's/^/    /'
done
exit $status
