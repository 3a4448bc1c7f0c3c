#!/usr/bin/env bash
# Environment throughput, Rust (mmrl-actor) against dm_control's own Python environments,
# both pinned to one core and rendering 84x84 through the same EGL (Mesa llvmpipe on CPU).
#   per task: env steps/s (physics + render + proprio), the bare mj_step + render loop of the
#   same model (env/bare floor 0.9), physics steps/s, frames/s; dm_control's env steps/s with
#   pixels at the same render settings (floor 1.2x), without rendering (floor 2x), and both
#   sides at their own default settings; agent steps/s at action repeat 8 through the run's
#   wrappers (only the seen frame rendered) against every inner frame rendered.
# The two sides run alternately, task by task, for ENV_BENCH_ROUNDS rounds; each figure is the
# best round (other processes on a shared machine only ever slow a run down).
# Env: ENV_BENCH_SECONDS (per measurement, default 1), ENV_BENCH_ROUNDS (default 2),
#      ENV_BENCH_TASKS (default: all 11 DMC and the 5 Jaco tasks; the Jaco tasks have no
#      dm_control twin, so their dm_control columns stay empty).
set -euo pipefail
cd "$(dirname "$0")/../.."
SECS=${ENV_BENCH_SECONDS:-1}
ROUNDS=${ENV_BENCH_ROUNDS:-2}
TASKS=${ENV_BENCH_TASKS:-"dmc/cheetah-run dmc/walker-walk dmc/walker-run dmc/reacher-easy dmc/cartpole-swingup dmc/ball_in_cup-catch dmc/quadruped-walk dmc/quadruped-run dmc/humanoid-stand dmc/humanoid-walk dmc/humanoid-run jaco/reach-duplo jaco/move-box jaco/lift-box jaco/push-box-with-obstacle jaco/pick-and-stack"}
OUT=$(mktemp -d)
trap 'rm -rf "$OUT"' EXIT
CORE=$(( $(nproc) - 1 ))
echo "== building (release)"
cargo build --release -q -p mmrl-actor --example env_bench
echo "== dm_control venv"
benchmarks/envs/setup_dm_control.sh
echo "== $ROUNDS rounds on core $CORE, mmrl-actor and dm_control alternating per task"
for round in $(seq "$ROUNDS"); do
  for task in $TASKS; do
    taskset -c "$CORE" target/release/examples/env_bench "$SECS" "$task" >> "$OUT/rust.jsonl" 2>> "$OUT/rust.err" \
      || { tail -20 "$OUT/rust.err"; exit 1; }
    MUJOCO_GL=egl PYOPENGL_PLATFORM=egl taskset -c "$CORE" benchmarks/.venv-envs/bin/python \
      benchmarks/envs/dm_control_bench.py "$SECS" "$task" >> "$OUT/dm.jsonl" 2>> "$OUT/dm.err" \
      || { tail -20 "$OUT/dm.err"; exit 1; }
  done
  echo "   round $round done"
done
python3 benchmarks/envs/report.py "$OUT/rust.jsonl" "$OUT/dm.jsonl"
