#!/bin/bash
# MPC labels as a SLURM array job: each task makes one shard; a dependent job merges and bootstraps.
#   sbatch --array=0-7 pipelines/slurm/drone2d_mpc_array.sbatch
#   sbatch --dependency=afterok:<array job id> pipelines/slurm/drone2d_merge.sbatch
#SBATCH --job-name=reach-mpc
#SBATCH --cpus-per-task=4
#SBATCH --gres=gpu:1
#SBATCH --time=00:30:00
set -euo pipefail
PROFILE=${PROFILE:-paper}
OUT=artifacts/drone2d/$PROFILE
# --shard defaults to $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT
.venv/bin/reach gen-mpc --config pipelines/drone2d.yaml --profile "$PROFILE" --device cuda \
  --out "$OUT/mpc.shard${SLURM_ARRAY_TASK_ID}.h5"
