#!/usr/bin/env bash
# The shipped `ours` policy of one environment: `bash scripts/long_run.sh ENV` trains it for
# ${STEPS:-300000} steps in runs/long (resumable: run it again after an interruption) with
# ${THREADS:-2} torch threads (the whole 2-core machine: about twice the speed of one thread, so a
# 300k run fits in one sitting), then ships and evaluates it (scripts/ship_policy.sh: the
# evaluations of the policy it replaces are kept) and runs scripts/eval_variants.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
env=$1 steps=${STEPS:-300000}
dynshield experiment --envs "$env" --methods ours --seeds 0 --steps "$steps" --runs runs/long \
  --results runs/long/results --workers 1 --set "torch_threads=${THREADS:-2}"
run=runs/long/$env/ours/0
bash scripts/ship_policy.sh "$run" "$env" ours
bash scripts/eval_variants.sh "$env"  # its evaluation variants, then the page
