#!/bin/bash
# A finetune variant against a finished run's curriculum: finetune-TAG.pt and verify-TAG.json beside
# the run's own finetune.pt and verify.json, with the given --set overrides applied to both stages.
#   bash benchmarks/diagnostics/finetune_variant.sh quadrotor cpu-seed1 many "--set finetune.num_states=20000 --set finetune.relabel_every=500"
set -euo pipefail
case_=${1:?case, e.g. quadrotor}; folder=${2:?run folder, e.g. cpu-seed1}; tag=${3:?tag, e.g. many}; sets=${4:-}
cd "$(dirname "$0")/../.."
profile=${folder%%-seed*}
seed=$([[ $folder == *-seed* ]] && echo "--seed ${folder##*-seed}" || true)
d=artifacts/$case_/$folder
gt=$([[ -f $d/groundtruth.h5 ]] && echo "--ground-truth $d/groundtruth.h5" || true)
# shellcheck disable=SC2086
.venv/bin/reach finetune --config pipelines/$case_.yaml --profile "$profile" $seed $sets --checkpoint $d/curriculum.pt --out $d/finetune-$tag.pt
# shellcheck disable=SC2086
.venv/bin/reach verify --config pipelines/$case_.yaml --profile "$profile" $seed $sets --checkpoint $d/finetune-$tag.pt $gt --out $d/verify-$tag.json
