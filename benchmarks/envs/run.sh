#!/usr/bin/env bash
# Environment throughput, Rust (mmrl-actor) against dm_control's own Python environments,
# both pinned to one core and rendering 84x84 through the same EGL (Mesa llvmpipe on CPU).
#   per task: env steps/s (physics + render + proprio), the bare mj_step + render loop of the
#   same model (env/bare floor 0.9), physics steps/s, frames/s; dm_control's env steps/s with
#   pixels at the same render settings (floor 1.2x), without rendering (floor 2x), and both
#   sides at their own default settings.
# Env: ENV_BENCH_SECONDS (per measurement, default 1), ENV_BENCH_TASKS (default: all 11).
set -euo pipefail
cd "$(dirname "$0")/../.."
SECS=${ENV_BENCH_SECONDS:-1}
TASKS=${ENV_BENCH_TASKS:-"dmc/cheetah-run dmc/walker-walk dmc/walker-run dmc/reacher-easy dmc/cartpole-swingup dmc/ball_in_cup-catch dmc/quadruped-walk dmc/quadruped-run dmc/humanoid-stand dmc/humanoid-walk dmc/humanoid-run"}
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
CORE=$(( $(nproc) - 1 ))
echo "== building (release)"
cargo build --release -q -p mmrl-actor --example env_bench
echo "== dm_control venv"
benchmarks/envs/setup_dm_control.sh
echo "== mmrl-actor on core $CORE"
# shellcheck disable=SC2086
taskset -c "$CORE" target/release/examples/env_bench "$SECS" $TASKS > "$OUT/rust.jsonl" 2> "$OUT/rust.err" \
  || { cat "$OUT/rust.err"; exit 1; }
echo "== dm_control on core $CORE"
# shellcheck disable=SC2086
MUJOCO_GL=egl PYOPENGL_PLATFORM=egl taskset -c "$CORE" benchmarks/.venv-envs/bin/python \
  benchmarks/envs/dm_control_bench.py "$SECS" $TASKS > "$OUT/dm.jsonl" 2> "$OUT/dm.err" \
  || { tail -20 "$OUT/dm.err"; exit 1; }
python3 benchmarks/envs/report.py "$OUT/rust.jsonl" "$OUT/dm.jsonl"
