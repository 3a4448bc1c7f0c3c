#!/usr/bin/env bash
# benchmarks/coral-learning/run.sh [CONFIG] — CoRAL's learning evidence (issue 10): the
# representation variants of the paper on one occluded task, several seeds each, at equal
# env steps. Each variant is CONFIG plus its switches (below), run over the seeds by
# benchmarks/learning/run.sh (full run directories, one figure per variant); then
# compare.py puts every variant's mean curve in one figure and compares them at the
# largest env-step count every run reached.
# Default CONFIG: deploy/configs/coral-cartpole-cpu.toml (V-CoRAL, occluded cartpole-swingup).
# Env: CORAL_VARIANTS (default "v_coral p_coral img_only concat"), LEARNING_SEEDS ("1 2 3"),
#      CORAL_MINUTES (wall minutes per run; default: the config's run.max_seconds),
#      CORAL_OUT (default runs/coral-learning), CORAL_SET (extra key=value overrides for every
#      run, e.g. learner.run.threads=1), CORAL_PARALLEL=1: the variants of one seed run at
#      the same time (each gets an equal share of the machine; seeds one after the other),
#      so an interrupted benchmark still holds whole seeds of every variant.
# Writes CORAL_OUT/<variant>/..., CORAL_OUT/variants.png, CORAL_OUT/variants.txt.
# Ends with: RESULT coral_learning key=value ...
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
config="${1:-deploy/configs/coral-cartpole-cpu.toml}"
out="${CORAL_OUT:-runs/coral-learning}"
variants="${CORAL_VARIANTS:-v_coral p_coral img_only concat}"
switches() {
  case "$1" in
    v_coral) echo 'learner.agent.objective="variational"' ;;
    p_coral) echo 'learner.agent.objective="predictive"' ;;
    img_only) echo 'learner.agent.network.modalities=["image"]' ;;
    concat) echo 'learner.agent.network.modalities=["image"] learner.agent.network.concat_proprio=true' ;;
    same_loss) echo 'learner.agent.proprio_loss="contrastive"' ;;
    reconstruction) echo 'learner.agent.image_loss="reconstruction" env.dmc.render.height=64 env.dmc.render.width=64' ;;
    *) echo "coral-learning: unknown variant $1 (v_coral p_coral img_only concat same_loss reconstruction)" >&2; return 2 ;;
  esac
}
mkdir -p "$out"
# Once here, so that the runs started side by side find everything built.
deploy/setup.sh >/dev/null
cargo build -q --release -p mmrl-deploy -p mmrl-actor -p mmrl-learner -p mmrl-replay
budget=""
[ -n "${CORAL_MINUTES:-}" ] && budget="run.max_seconds=$((CORAL_MINUTES * 60))"
run_variant() { # variant seeds
  local sets
  sets="$(switches "$1")"
  echo "== variant $1 seeds $2: $sets $budget ${CORAL_SET:-}"
  LEARNING_SEEDS="$2" LEARNING_OUT="$out/$1" LEARNING_TAG="${1//_/-}" \
    LEARNING_SET="$sets $budget ${CORAL_SET:-}" benchmarks/learning/run.sh "$config"
}
seeds="${LEARNING_SEEDS:-1 2 3}"
dirs=()
for variant in $variants; do switches "$variant" >/dev/null; dirs+=("$variant=$out/$variant"); done
if [ "${CORAL_PARALLEL:-0}" = 1 ]; then
  for seed in $seeds; do
    pids=()
    for variant in $variants; do
      run_variant "$variant" "$seed" > "$out/$variant-s$seed.log" 2>&1 &
      pids+=($!)
    done
    for pid in "${pids[@]}"; do wait "$pid"; done
    for variant in $variants; do tail -n 2 "$out/$variant-s$seed.log"; done
  done
  # Each run above summarised its own seed: one summary per variant over all the seeds.
  for variant in $variants; do
    runs=(); for seed in $seeds; do runs+=("$out/$variant/$(basename "$config" .toml)-${variant//_/-}-s$seed"); done
    .venv/bin/python benchmarks/learning/summarize.py "$out/$variant" "${runs[@]}" | tail -n 1
  done
else
  for variant in $variants; do run_variant "$variant" "$seeds"; done
fi
.venv/bin/python benchmarks/coral-learning/compare.py "$out" "${dirs[@]}"
