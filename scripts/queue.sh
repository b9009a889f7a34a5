#!/usr/bin/env bash
# One worker of the results sweep: `bash scripts/queue.sh ENV:METHOD:SEED ...` trains the items in
# order (each one `dynshield experiment` run, ${STEPS:-100000} steps, resumable from runs/ and
# exported to ${EXPORT:-results/runs} as soon as it finishes). Start one worker per core with the
# same list: a worker claims an item (mkdir runs/.claims/<item>, atomic) before training it, so two
# workers never train the same run, and whichever is free takes the next. Claims last one sitting:
# `bash scripts/queue.sh --reset` clears them (do it before starting the workers again after an
# interruption; the runs themselves resume from their last checkpoint).
set -uo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
claims=runs/.claims
if [ "${1:-}" = --reset ]; then rm -rf "$claims"; exit 0; fi
mkdir -p "$claims"
for item in "$@"; do
  IFS=: read -r env method seed <<<"$item"
  mkdir "$claims/$env-$method-$seed" 2>/dev/null || continue
  echo "$(date -u +%FT%TZ) start $env/$method/$seed"
  dynshield experiment --envs "$env" --methods "$method" --seeds "$seed" --steps "${STEPS:-100000}" \
    --runs runs --results runs/results --workers 1 --export "${EXPORT:-results/runs}" \
    || echo "$(date -u +%FT%TZ) FAILED $env/$method/$seed"
  echo "$(date -u +%FT%TZ) end $env/$method/$seed"
done
