#!/usr/bin/env bash
# Benchmark: our torch grid HJ solver vs the JAX reference hj_reachability (0.7.0) on drone2d, same grid and
# scheme; prints run times (ours compiled / eager, hj first call with JIT / second call) and |V_ours - V_hj|.
#
#   benchmarks/hj_compare.sh [NZ NVZ NK [float32|float64]]    # default: 101 161 13 float32
#   benchmarks/hj_compare.sh 41 49 3                          # a quick run
#
# hj_reachability, jax and jaxlib live in a throwaway venv, benchmarks/.venv-hj (git-ignored), made on first use;
# our side runs with the project's .venv. HJ_NPZ overrides where the JAX half writes its solution.
set -euo pipefail
cd "$(dirname "$0")/.."

NZ=${1:-101} NVZ=${2:-161} NK=${3:-13} DTYPE=${4:-float32}
NPZ=${HJ_NPZ:-/tmp/hj_drone2d_${NZ}x${NVZ}x${NK}_${DTYPE}.npz}
VENV=benchmarks/.venv-hj
PY=${PYTHON:-python3}

if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c "import hj_reachability, jax" 2>/dev/null; then
    echo "setting up $VENV (jax, jaxlib, hj-reachability, numpy)" >&2
    "$PY" -m venv "$VENV"
    "$VENV/bin/pip" install --quiet --upgrade pip
    "$VENV/bin/pip" install --quiet jax jaxlib "hj-reachability==0.7.0" numpy
fi

"$VENV/bin/python" benchmarks/hj_compare_jax.py --grid "$NZ" "$NVZ" "$NK" --dtype "$DTYPE" --out "$NPZ"
.venv/bin/python benchmarks/hj_compare.py --grid "$NZ" "$NVZ" "$NK" --dtype "$DTYPE" --npz "$NPZ"
