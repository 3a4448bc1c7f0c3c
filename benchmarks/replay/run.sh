#!/usr/bin/env bash
# Replay benchmark (issue 4): the mmrl table against TorchRL's ReplayBuffer, in one run on
# this machine. 84x84x3 frames, frame stack 3, 42 proprio, 9 actions; batch 256, n-step 3.
#   - ours: replay-server/examples/replay_bench.rs (inserts from 2 actor processes through
#     the mmrl-replay binary over iceoryx2, and transitions/s a learner process receives
#     from it over the sample service; in-process transitions/s with 1 worker and all cores;
#     sequences/s at 32x32; assembly GB/s against a random 21 KB-gather memcpy measured in
#     the same process; resident bytes per stored step against frame + vectors);
#   - TorchRL 0.13.3 (LazyTensorStorage, stacked obs and next obs) in its own venv
#     benchmarks/.venv-replay (torch 2.11.0 from PyPI, the project's pin). 0.13.3 is the
#     newest TorchRL whose C++ extension (and tensordict 0.13's) links against torch
#     2.11.0: 0.14.1's needs libtorch symbols that 2.11.0 does not export.
# Floors: transitions/s >= 2x TorchRL's; memory per stored step <= 1.1x frame + vectors
# and <= 1/5 of TorchRL's per transition.
# Env: BENCH_CAPACITY (50000), BENCH_TORCHRL_CAPACITY (20000), BENCH_SECONDS (3),
# BENCH_ACTOR_STEPS (100000 per actor).
set -euo pipefail
cd "$(dirname "$0")/../.."

cargo build --release -q -p mmrl-replay --example replay_bench --bin mmrl-replay

venv=benchmarks/.venv-replay
if ! "$venv/bin/python" -c "import torch, torchrl; assert torch.__version__.startswith('2.11.0') and torchrl.__version__.startswith('0.13.3')" 2>/dev/null; then
    echo "installing torch 2.11.0 + torchrl 0.13.3 into $venv (once)" >&2
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q torch==2.11.0 torchrl==0.13.3 tensordict==0.13.0
fi

ours=$(target/release/examples/replay_bench)
echo "$ours"
theirs=$("$venv/bin/python" benchmarks/replay/torchrl_bench.py 2>/dev/null)
echo "$theirs"

get() { printf '%s\n' "$ours" "$theirs" | awk -F= -v k="$1" '$1 == k { print $2 }'; }
ratio() { awk -v a="$1" -v b="$2" 'BEGIN { if (b > 0) printf "%.2f", a / b; else print "nan" }'; }

vs_torchrl=$(ratio "$(get transitions_per_s_all)" "$(get torchrl_transitions_per_s)")
vs_torchrl_1w=$(ratio "$(get transitions_per_s_1w)" "$(get torchrl_transitions_per_s)")
memory_vs_torchrl=$(ratio "$(get rss_per_step)" "$(get torchrl_bytes_per_transition)")
floors=$(awk -v s="$vs_torchrl" -v m="$(get memory_ratio)" -v t="$memory_vs_torchrl" \
    'BEGIN { print (s >= 2 && m <= 1.1 && t <= 0.2) ? "pass" : "fail" }')

echo "RESULT replay insert_steps_per_s=$(get insert_steps_per_s)" \
    "insert_steps_per_s_checkpointed=$(get insert_steps_per_s_checkpointed)" \
    "insert_steps_per_s_journaled=$(get insert_steps_per_s_journaled)" \
    "journal_vs_checkpointed=$(get journal_vs_checkpointed)" \
    "paced_steps=$(get paced_steps) paced_lost_checkpointed=$(get paced_lost_checkpointed)" \
    "paced_lost_journaled=$(get paced_lost_journaled)" \
    "paced_server_cpu_us_per_step_checkpointed=$(get paced_server_cpu_us_per_step_checkpointed)" \
    "paced_server_cpu_us_per_step_journaled=$(get paced_server_cpu_us_per_step_journaled)" \
    "transitions_per_s_1w=$(get transitions_per_s_1w)" \
    "transitions_per_s_all=$(get transitions_per_s_all)" \
    "transitions_per_s_ipc=$(get transitions_per_s_ipc)" \
    "sequences_per_s=$(get sequences_per_s)" \
    "assembly_gb_s=$(get assembly_gb_s) gather_gb_s=$(get gather_gb_s)" \
    "assembly_vs_gather=$(get assembly_vs_gather)" \
    "rss_per_step=$(get rss_per_step) step_bytes=$(get step_bytes) memory_ratio=$(get memory_ratio)" \
    "torchrl_transitions_per_s=$(get torchrl_transitions_per_s)" \
    "torchrl_bytes_per_transition=$(get torchrl_bytes_per_transition)" \
    "vs_torchrl=$vs_torchrl vs_torchrl_1w=$vs_torchrl_1w memory_vs_torchrl=$memory_vs_torchrl floors=$floors"
