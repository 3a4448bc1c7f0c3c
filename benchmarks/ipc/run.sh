#!/usr/bin/env bash
# benchmarks/ipc/run.sh — the data-plane benchmark (issue "Data plane"): iceoryx2 steps
# from 1 and 2 publisher processes vs memcpy and a Unix socket; 32 MB batch response and
# 30 MB weight broadcast latency. Extra args go to ipc-bench (--steps N, --rounds N).
#
# `run.sh idle [RUN_DIR] [--bin DIR] [--label NAME]`: the idle CPU and wake-ups of the real
# replay server and learner with nothing to do (benchmarks/ipc/idle.py), from the resolved
# configs of RUN_DIR (default: the newest `deploy/run.sh --test` run under target/test-runs).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
if [ "${1:-}" = idle ]; then
  shift
  run_dir=""
  if [ $# -gt 0 ] && [ "${1#--}" = "$1" ]; then run_dir="$1"; shift; fi
  if [ -z "$run_dir" ]; then
    run_dir="$(ls -dt target/test-runs/*/ 2>/dev/null | while read -r d; do
      [ -f "$d/spec.toml" ] && [ -f "$d/replay.toml" ] && [ -f "$d/learner.toml" ] && { echo "$d"; break; }
    done)"
  fi
  if [ -z "$run_dir" ]; then
    echo "no run directory with spec.toml, replay.toml and learner.toml: run deploy/run.sh --test first, or name one" >&2
    exit 2
  fi
  cargo build --release --quiet -p mmrl-replay -p mmrl-learner
  exec python3 benchmarks/ipc/idle.py "$run_dir" "$@"
fi
cargo build --release --quiet -p mmrl-tests --bin ipc-bench
exec target/release/ipc-bench "$@"
