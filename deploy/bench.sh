#!/usr/bin/env bash
# deploy/bench.sh <name> — the one entry point for benchmarks.
#
# Each benchmark lives in benchmarks/<name>/run.sh, prints its figures as a table and ends
# with one line `RESULT <name> key=value ...` (headline figures and ratios against a
# baseline measured in the same run).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
list() { for d in benchmarks/*/; do [ -x "$d/run.sh" ] && basename "$d"; done; }
if [ $# -lt 1 ] || [ ! -x "benchmarks/$1/run.sh" ]; then
  echo "usage: deploy/bench.sh <name> [args...]" >&2
  echo "benchmarks: $(list | tr '\n' ' ')" >&2
  exit 2
fi
name="$1"; shift
deploy/setup.sh
exec "benchmarks/$name/run.sh" "$@"
