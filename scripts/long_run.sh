#!/usr/bin/env bash
# The shipped `ours` policy of one environment: `bash scripts/long_run.sh ENV` trains it for
# ${STEPS:-300000} steps in runs/long (resumable: run it again after an interruption) with
# ${THREADS:-2} torch threads (the whole 2-core machine: about twice the speed of one thread, so a
# 300k run fits in one sitting), then ships it to policies/<env>/ours and evaluates it (100
# episodes, with and without its shield, then scripts/eval_variants.sh). The evaluations of the
# policy it replaces are kept as results/eval/<env>_ours<steps/1000>k_*.json (their trained_steps
# tell the rows apart).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
env=$1 steps=${STEPS:-300000}
dynshield experiment --envs "$env" --methods ours --seeds 0 --steps "$steps" --runs runs/long \
  --results runs/long/results --workers 1 --set "torch_threads=${THREADS:-2}"
run=runs/long/$env/ours/0 dst=policies/$env/ours
[ -f "$run/supervisor.pt" ] || { echo "$run has no supervisor.pt: is the run finished?" >&2; exit 1; }
for kind in own noshield; do
  old=results/eval/${env}_ours_${kind}.json
  if [ -f "$old" ]; then
    k=$(python -c "import json,sys; print(int(json.loads(open(sys.argv[1]).read().splitlines()[-1])['trained_steps'])//1000)" "$old")
    [ "$k" -lt $((steps / 1000)) ] && mv "$old" "results/eval/${env}_ours${k}k_${kind}.json"
  fi
done
cp "$run/task.pt" "$run/supervisor.pt" "$run/metrics.csv" "$run/config.json" "$dst/"
dynshield evaluate --policy "$dst" --episodes 100 --out "results/eval/${env}_ours_own.json"
dynshield evaluate --policy "$dst" --episodes 100 --shield none --out "results/eval/${env}_ours_noshield.json"
bash scripts/eval_variants.sh "$env"  # its evaluation variants, then the page
