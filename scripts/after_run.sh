#!/usr/bin/env bash
# After a finished sweep run: `bash scripts/after_run.sh ENV METHOD [SEED]`.
# Seed 0's policy is shipped and evaluated (scripts/ship_policy.sh: kept where a longer-trained one
# is shipped); then the figure, summary and docs/results.md are regenerated from results/runs.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
env=$1 method=$2 seed=${3:-0}
run=runs/$env/$method/$seed
[ -f "$run/task.pt" ] || { echo "$run has no task.pt: is the run finished?" >&2; exit 1; }
mkdir -p "results/runs/$env/$method/$seed"
cp "$run/metrics.csv" "$run/config.json" "results/runs/$env/$method/$seed/"
[ "$seed" = 0 ] && bash scripts/ship_policy.sh "$run" "$env" "$method"
dynshield plot results/runs --out results/figure.png --ablation results/ablation.png
dynshield report
