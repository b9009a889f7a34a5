#!/usr/bin/env bash
# A one-core training queue for the results sweep: `bash scripts/queue.sh ENV:METHOD:SEED ...`.
# Each item is one `dynshield experiment` run (100k steps, resumable from runs/ and exported to
# results/runs as soon as it finishes); start two queues for a 2-core machine.
set -uo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
for item in "$@"; do
  IFS=: read -r env method seed <<<"$item"
  echo "$(date -u +%FT%TZ) start $env/$method/$seed"
  dynshield experiment --envs "$env" --methods "$method" --seeds "$seed" --steps "${STEPS:-100000}" \
    --runs runs --workers 1 --export results/runs || echo "$(date -u +%FT%TZ) FAILED $env/$method/$seed"
  echo "$(date -u +%FT%TZ) end $env/$method/$seed"
done
