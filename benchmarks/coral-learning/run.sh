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
#      CORAL_OUT (default runs/coral-learning).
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
budget=""
[ -n "${CORAL_MINUTES:-}" ] && budget="run.max_seconds=$((CORAL_MINUTES * 60))"
dirs=()
for variant in $variants; do
  sets="$(switches "$variant")"
  echo "== variant $variant: $sets $budget"
  LEARNING_OUT="$out/$variant" LEARNING_TAG="${variant//_/-}" LEARNING_SET="$sets $budget" benchmarks/learning/run.sh "$config"
  dirs+=("$variant=$out/$variant")
done
.venv/bin/python benchmarks/coral-learning/compare.py "$out" "${dirs[@]}"
