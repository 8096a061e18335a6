#!/bin/bash
# The finetune with boundary starts (finetune.boundary_fraction) against a finished run's curriculum:
# finetune-edge.pt and verify-edge.json beside the run's own finetune.pt and verify.json.
#   bash benchmarks/diagnostics/boundary_finetune.sh pubsub cpu-seed1 "--set finetune.num_states=6000"
# (the 2026-12-15 measurement: fraction 0.5, band 0.3, 6,000 rollout starts; benchmarks/LOG.md, "Fourth quality runs")
set -euo pipefail
case_=${1:?case, e.g. pubsub}; folder=${2:?run folder, e.g. cpu-seed1}; extra=${3:-}
exec bash "$(dirname "$0")/finetune_variant.sh" "$case_" "$folder" edge \
  "--set finetune.boundary_fraction=${FRACTION:-0.5} --set finetune.boundary_band=${BAND:-0.3} $extra"
