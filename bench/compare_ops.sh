#!/usr/bin/env bash
# Side-by-side benchmark of parl_dat::ops (fast kernels), Candle's own ops and PyTorch on the
# same networks, same batch, same thread count, interleaved in one run (docs/perf-ops.md).
#
#   bench/compare_ops.sh [PYTHON]      (PYTHON: a venv python with torch; default python3)
#
# ONLY_STEPS=1 skips the GEMM / per-layer tables and the (slow) Candle-ops baseline.
# OTHER_BUILD=DIR also runs the `gemm_bench` and `ops_bench` found in DIR (another build's
# release examples, e.g. before a feature change), interleaved with this build's.
# PARL_GEMM=gemm measures the `gemm` crate where OpenBLAS is installed (a fresh machine).
#
# Builds the release examples first. Prints RESULT lines; quote medians.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${1:-python3}"
cargo build --release -p parl-dat --example ops_bench --example gemm_bench >&2
T="${CARGO_TARGET_DIR:-target}/release/examples"
echo "## uptime: $(uptime)"
if [ -z "${ONLY_STEPS:-}" ]; then
  echo "## GEMM"
  "$T/gemm_bench"
  if [ -n "${OTHER_BUILD:-}" ]; then echo "## GEMM, $OTHER_BUILD"; "$OTHER_BUILD/gemm_bench"; fi
  echo "## per-layer (2 threads)"
  "$T/ops_bench" layers
fi
run() { # net steps repeats warmup
  "$PY" bench/torch_reference.py "$1" --steps "$2" --repeats "$3" --warmup "$4" --threads "$THREADS" 2>/dev/null | grep RESULT
  RAYON_NUM_THREADS=$THREADS "$T/ops_bench" step "$1" --backend fast --steps "$2" --repeats "$3" --warmup "$4" 2>/dev/null
  if [ -n "${OTHER_BUILD:-}" ]; then
    echo "# $OTHER_BUILD"
    RAYON_NUM_THREADS=$THREADS "$OTHER_BUILD/ops_bench" step "$1" --backend fast --steps "$2" --repeats "$3" --warmup "$4" 2>/dev/null
  fi
}
for THREADS in 2 1; do
  echo "## steps, $THREADS thread(s); uptime: $(uptime)"
  run pilot 20 3 3
  run gen 3 3 1
  run gen_d 2 3 1
done
if [ -n "${ONLY_STEPS:-}" ]; then echo "## done: $(uptime)"; exit 0; fi
echo "## Candle's own ops, 2 threads"
RAYON_NUM_THREADS=2 "$T/ops_bench" step pilot --backend candle --steps 5 --repeats 3 --warmup 1 2>/dev/null
RAYON_NUM_THREADS=2 "$T/ops_bench" step gen --backend candle --steps 1 --repeats 3 --warmup 1 2>/dev/null
RAYON_NUM_THREADS=2 "$T/ops_bench" step gen_d --backend candle --steps 1 --repeats 3 --warmup 1 2>/dev/null
echo "## done: $(uptime)"
