#!/usr/bin/env bash
# benchmarks/ipc/run.sh — the data-plane benchmark (issue "Data plane"): iceoryx2 steps
# from 1 and 2 publisher processes vs memcpy and a Unix socket; 32 MB batch response and
# 30 MB weight broadcast latency. Extra args go to ipc-bench (--steps N, --rounds N).
#
# `run.sh idle [RUN_DIR] [--bin DIR] [--label NAME]`: the idle CPU and wake-ups of the real
# replay server and learner with nothing to do (benchmarks/ipc/idle.py), from the resolved
# configs of RUN_DIR (default: the newest `deploy/run.sh --test` run under target/test-runs).
# `run.sh latency [BASELINE_DIR]`: step→stored latency p50/p99/max (medians of 3 rounds).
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
if [ "${1:-}" = latency ]; then
  # `run.sh latency [BASELINE_DIR]`: step→stored latency through the real server
  # (`replay_bench latency`), this build against the build in BASELINE_DIR (a target
  # profile folder with `mmrl-replay` and `examples/replay_bench`), 3 interleaved rounds.
  shift
  cargo build --release --quiet -p mmrl-replay --example replay_bench --bin mmrl-replay
  builds=(target/release ${1:+"$1"})
  for round in 1 2 3; do
    for build in "${builds[@]}"; do
      "$build/examples/replay_bench" latency | sed "s|^|round=$round build=$build |"
    done
  done | tee /dev/stderr | awk '
    { split($3, kv, "="); key = kv[1]; value = kv[2]; b = $2
      if (key ~ /^latency_us_/) { n[b, key]++; v[b, key, n[b, key]] = value; builds[b] = 1 } }
    function median(b, key,   i, j, t, m) {
      m = n[b, key]; for (i = 1; i <= m; i++) a[i] = v[b, key, i]
      for (i = 1; i <= m; i++) for (j = i + 1; j <= m; j++) if (a[j] < a[i]) { t = a[i]; a[i] = a[j]; a[j] = t }
      return a[int((m + 1) / 2)] }
    END { for (b in builds) {
            line = "RESULT latency " b
            for (k = 1; k <= 3; k++) { key = (k == 1 ? "latency_us_p50" : k == 2 ? "latency_us_p99" : "latency_us_max")
              line = line " " key "=" median(b, key) }
            print line } }' 2>&1
  exit 0
fi
cargo build --release --quiet -p mmrl-tests --bin ipc-bench
exec target/release/ipc-bench "$@"
