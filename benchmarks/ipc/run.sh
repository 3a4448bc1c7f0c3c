#!/usr/bin/env bash
# benchmarks/ipc/run.sh — the data-plane benchmark (issue "Data plane"): iceoryx2 steps
# from 1 and 2 publisher processes vs memcpy and a Unix socket; 32 MB batch response and
# 30 MB weight broadcast latency. Extra args go to ipc-bench (--steps N, --rounds N).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
cargo build --release --quiet -p mmrl-tests --bin ipc-bench
exec target/release/ipc-bench "$@"
