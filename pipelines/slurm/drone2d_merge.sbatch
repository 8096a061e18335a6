#!/bin/bash
# Joins the shards of drone2d_mpc_array.sbatch (identical to an unsharded run) and bootstraps them.
#SBATCH --job-name=reach-merge
#SBATCH --cpus-per-task=2
#SBATCH --time=00:10:00
set -euo pipefail
PROFILE=${PROFILE:-paper}
OUT=artifacts/drone2d/$PROFILE
.venv/bin/reach merge "$OUT"/mpc.shard*.h5 --out "$OUT/mpc.h5"
.venv/bin/reach bootstrap --config pipelines/drone2d.yaml --profile "$PROFILE" --input "$OUT/mpc.h5" --out "$OUT/boot.h5"
