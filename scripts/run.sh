#!/usr/bin/env bash
# The README's two commands: `bash scripts/run.sh demo [args]` and `bash scripts/run.sh test [args]`.
# Both set up .venv/ first (a no-op when it is up to date).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
what=${1:-demo}
shift || true
case "$what" in
  demo) exec dynshield demo "$@" ;;
  test)
    set +e
    python -m pytest -n "${PYTEST_WORKERS:-2}" -p no:cacheprovider test "$@"
    rc=$?
    [ "$rc" -eq 5 ] && { echo "no tests were collected" >&2; exit 1; }
    exit "$rc" ;;
  *) echo "usage: scripts/run.sh demo|test [args]" >&2; exit 2 ;;
esac
