#!/usr/bin/env bash
# A refactor changes no number: the smoke pipelines at a revision and at the working tree, artifact for artifact.
#
#   benchmarks/equivalence.sh --before REV [--cases "drone2d quadrotor pubsub dubins3d f1tenth"]
#                             [--extra "drone2d-compare drone2d-ablation"] [--slurm "drone2d"] [--keep]
#                             [--new-config-keys mpc.k,verify.k]   (a change that adds config keys: numbers alone)
#
# Each side runs in a worktree of its own (the working tree's side is `git stash create`'s snapshot of the tracked
# files, or HEAD when clean: untracked files are not in it), one thread, `make PROFILE=smoke` for every case (with
# its ground truth where it has one, the plots and F1TENTH's filter) and the extra targets (the comparison and the
# ablation), and `reach slurm --dry-run --shards 2` of the --slurm cases in a folder of its own (the DAG's jobs run
# here: gen-mpc shards and their merge, curriculum segments and refine jobs); then benchmarks/compare_artifacts.py
# compares the artifact folders bit for bit, leaving out wall times, dates, commits and the stamps of the machinery
# that ran them. Exit 1 on any difference. The venv is this checkout's.
set -euo pipefail

before=""
cases="drone2d quadrotor pubsub dubins3d f1tenth"
extra="drone2d-compare drone2d-ablation"
slurm="drone2d"
newkeys=""
keep=0
while [ $# -gt 0 ]; do
  case "$1" in
    --before) before="$2"; shift 2 ;;
    --cases) cases="$2"; shift 2 ;;
    --extra) extra="$2"; shift 2 ;;
    --slurm) slurm="$2"; shift 2 ;;
    --new-config-keys) newkeys="$2"; shift 2 ;;
    --keep) keep=1; shift ;;
    *) echo "equivalence.sh: unknown argument $1 (see the header)" >&2; exit 2 ;;
  esac
done
[ -n "$before" ] || { echo "equivalence.sh: --before REV is required" >&2; exit 2; }
root=$(git rev-parse --show-toplevel)
cd "$root"
git rev-parse --verify -q "$before^{commit}" > /dev/null || { echo "equivalence.sh: --before $before: no such revision" >&2; exit 2; }
[ -x .venv/bin/reach ] || { echo "equivalence.sh: no .venv here: run make install first" >&2; exit 2; }
after=$(git stash create)
after=${after:-HEAD}
work=$(mktemp -d "${TMPDIR:-/tmp}/reach-equivalence.XXXXXX")
cleanup() {
  if [ "$keep" = 1 ]; then
    echo "equivalence.sh: kept $work (git worktree prune after removing it)" >&2
    return
  fi
  git worktree remove --force "$work/before" 2> /dev/null || true
  git worktree remove --force "$work/after" 2> /dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT
for side in before after; do
  rev=$before
  [ "$side" = after ] && rev=$after
  git worktree add -q --detach "$work/$side" "$rev"
  ln -s "$root/.venv" "$work/$side/.venv"
  echo "== $side: $(git rev-parse --short "$rev"): make PROFILE=smoke $cases $extra"
  (cd "$work/$side" && PYTHONPATH="$work/$side" OMP_NUM_THREADS=1 REACH_NO_PROGRESS=1 \
    make -s -o .venv/.installed PROFILE=smoke $cases $extra > "$work/$side.log" 2>&1) \
    || { echo "equivalence.sh: the $side side failed; its log: $work/$side.log" >&2; keep=1; exit 1; }
  mkdir -p "$work/$side-slurm"
  ln -s "$work/$side/pipelines" "$work/$side/examples" "$work/$side-slurm/"
  for case in $slurm; do
    echo "== $side: reach slurm --dry-run --shards 2 for $case"
    config=pipelines/$case.yaml
    [ -f "$work/$side/$config" ] || config=examples/$case.yaml
    (cd "$work/$side-slurm" && PYTHONPATH="$work/$side" OMP_NUM_THREADS=1 REACH_NO_PROGRESS=1 \
      "$root/.venv/bin/reach" slurm --config "$config" --profile smoke --shards 2 --dry-run >> "$work/$side-slurm.log" 2>&1) \
      || { echo "equivalence.sh: the $side side's slurm dry run failed; its log: $work/$side-slurm.log" >&2; keep=1; exit 1; }
  done
done
rc=0
keys=()
[ -n "$newkeys" ] && keys=(--new-config-keys "$newkeys")
.venv/bin/python benchmarks/compare_artifacts.py "$work/before/artifacts" "$work/after/artifacts" ${keys[@]+"${keys[@]}"} || rc=1
if [ -n "$slurm" ]; then
  echo "== the slurm dry runs"
  .venv/bin/python benchmarks/compare_artifacts.py "$work/before-slurm/artifacts" "$work/after-slurm/artifacts" \
    ${keys[@]+"${keys[@]}"} || rc=1
fi
exit $rc
