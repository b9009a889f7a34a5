#!/usr/bin/env bash
# After a finished sweep run: `bash scripts/after_run.sh ENV METHOD [SEED]`.
# Seed 0's policy is shipped in policies/<env>/<method> (with its config and metrics) and evaluated
# (100 episodes, its own shield; ours and mpc_tuned also without a shield) into results/eval; then
# the figure, summary and docs/results.md are regenerated from results/runs.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
env=$1 method=$2 seed=${3:-0}
run=runs/$env/$method/$seed
[ -f "$run/task.pt" ] || { echo "$run has no task.pt: is the run finished?" >&2; exit 1; }
mkdir -p "results/runs/$env/$method/$seed"
cp "$run/metrics.csv" "$run/config.json" "results/runs/$env/$method/$seed/"
if [ "$seed" = 0 ]; then
  dst=policies/$env/$method
  mkdir -p "$dst"
  cp "$run/task.pt" "$run/metrics.csv" "$run/config.json" "$dst/"
  [ -f "$run/supervisor.pt" ] && cp "$run/supervisor.pt" "$dst/"
  dynshield evaluate --policy "$dst" --episodes 100 --out "results/eval/${env}_${method}_own.json"
  case $method in ours|mpc_tuned)
    dynshield evaluate --policy "$dst" --episodes 100 --shield none --out "results/eval/${env}_${method}_noshield.json" ;;
  esac
fi
dynshield plot results/runs --out results/figure.png --ablation results/ablation.png
dynshield report
