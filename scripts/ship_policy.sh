#!/usr/bin/env bash
# Ship a finished training run: `bash scripts/ship_policy.sh RUN ENV METHOD` copies RUN's task.pt
# (and supervisor.pt), metrics.csv and config.json to policies/<env>/<method> and evaluates it into
# results/eval (${EPISODES:-100} episodes with its own shield; ours and mpc_tuned also without one).
# A shipped policy trained for more steps than RUN is kept (RUN is not shipped); the evaluations
# of one trained for fewer steps (with its own shield, without one, and the variants) are kept as
# results/eval/<env>_<method><k>k_*.json (k: their trained_steps / 1000).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
run=$1 env=$2 method=$3 dst=policies/$2/$3
[ -f "$run/task.pt" ] || { echo "$run has no task.pt: is the run finished?" >&2; exit 1; }
trained() {  # exits (set -e) where the folder has no metrics.csv with a step
  python -c "import sys; from dynshield_ros.cli.report import policy_steps; s = policy_steps(sys.argv[1])
sys.exit(f'{sys.argv[1]} has no metrics.csv with a step') if s is None else print(s)" "$1"
}
new=$(trained "$run")
if [ -f "$dst/metrics.csv" ]; then
  old=$(trained "$dst")
  if [ "$old" -gt "$new" ]; then
    echo "$dst was trained for $old steps, $run for $new: $dst is kept, $run is not shipped" >&2
    exit 0
  fi
  if [ "$old" -lt "$new" ]; then  # keep the replaced policy's evaluations (own, noshield, variants)
    python -c "import sys; from dynshield_ros.cli.report import keep_replaced_evaluations as k; k('results', *sys.argv[1:])" \
      "$env" "$method" "$dst"
  fi
fi
mkdir -p "$dst"
cp "$run/task.pt" "$run/metrics.csv" "$run/config.json" "$dst/"
[ -f "$run/supervisor.pt" ] && cp "$run/supervisor.pt" "$dst/"
dynshield manifest "$dst" >/dev/null
episodes=${EPISODES:-100}
dynshield evaluate --policy "$dst" --episodes "$episodes" --out "results/eval/${env}_${method}_own.json"
case $method in ours|mpc_tuned)
  dynshield evaluate --policy "$dst" --episodes "$episodes" --shield none \
    --out "results/eval/${env}_${method}_noshield.json" ;;
esac
