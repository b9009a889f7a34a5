#!/usr/bin/env bash
# The evaluation variants of a shipped `ours` policy: `bash scripts/eval_variants.sh ENV` writes
# results/eval/<env>_ours_own_<variant>.json (100 episodes each, the same episode seeds as the
# policy's own rows): the fixed default weights in place of the supervisor, two solver starts,
# the supervisor's weights smoothed (two settings), and sampled instead of mean actions.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
env=$1 dst=policies/$1/ours
[ -f "$dst/supervisor.pt" ] || { echo "$dst has no supervisor.pt" >&2; exit 1; }
variant() {
  local name=$1; shift
  dynshield evaluate --policy "$dst" --episodes 100 "$@" --out "results/eval/${env}_ours_own_$name.json"
}
variant default_weights --supervisor default
variant nstarts2 --set shield.n_starts=2 --set shield.n_polish=0
variant smooth05 --set shield.weight_smoothing=0.5
variant smooth08 --set shield.weight_smoothing=0.8
variant sampled --stochastic
dynshield report
