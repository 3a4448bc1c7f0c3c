#!/usr/bin/env bash
# benchmarks/learning/run.sh [CONFIG] — learning evidence: the same run config over several
# seeds, one after the other (each run has the machine to itself), then one figure and one
# table: every seed's evaluation return against environment frames, the random policy's
# return (the evaluator's first round, before any weights) and the published DrQ-v2 curve
# where the task has one.
# Default CONFIG: deploy/configs/merl-cartpole-cpu.toml (MERL, dmc/cartpole-swingup, 30 min).
# Env: LEARNING_SEEDS (default "1 2 3"), LEARNING_OUT (default runs/learning-<config name>);
#      LEARNING_SET: extra --set overrides for every run, space-separated key=value;
#      LEARNING_TAG: a word added to the run ids (<config>-<tag>-s<seed>), so that runs of
#      one config can go at the same time (a run id namespaces the shared memory).
# Writes LEARNING_OUT/<name>-s<seed>/ (full run directories), LEARNING_OUT/learning_curves.png
# and LEARNING_OUT/summary.txt. Ends with: RESULT learning key=value ...
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
config="${1:-deploy/configs/merl-cartpole-cpu.toml}"
name="$(basename "$config" .toml)"
out="${LEARNING_OUT:-runs/learning-$name}"
seeds="${LEARNING_SEEDS:-1 2 3}"
deploy/setup.sh >/dev/null
cargo build -q --release -p mmrl-deploy -p mmrl-actor -p mmrl-learner -p mmrl-replay
mkdir -p "$out"
extra=()
for kv in ${LEARNING_SET:-}; do extra+=(--set "$kv"); done
for seed in $seeds; do
  id="$name${LEARNING_TAG:+-$LEARNING_TAG}-s$seed"
  if [ -f "$out/$id/summary.txt" ]; then echo "== seed $seed: done already ($out/$id)"; continue; fi
  rm -rf "${out:?}/$id"
  echo "== seed $seed: $out/$id"
  target/release/mmrl "$config" --set "run.id=\"$id\"" --set "run.dir=\"$out\"" \
    --set "actor.seed=$seed" --set "learner.run.seed=$seed" --set "replay.seed=$seed" "${extra[@]}" | tee "$out/$id.out" | grep -E "^\[|^final|^random|stopping"
done
dirs=(); for seed in $seeds; do dirs+=("$out/$name${LEARNING_TAG:+-$LEARNING_TAG}-s$seed"); done
.venv/bin/python benchmarks/learning/summarize.py "$out" "${dirs[@]}"
