#!/usr/bin/env bash
# benchmarks/compare/run.sh [PLAN] — the comparison suite (issue 15): every task × agent ×
# seed of a plan (benchmarks/compare/plans/*.toml; format in plan.py) through the real
# launcher target/release/mmrl with a budget in env frames, finished runs kept and skipped
# (a stopped suite resumes where it stopped), then one results folder with per-run curves,
# IQMs with 95 % stratified bootstrap intervals, the probability of improvement of the
# plan's candidate (MERL) over each baseline, performance profiles and one figure per task
# beside the published DrQ-v2 curve (statistics: stats.py).
# Default PLAN: benchmarks/compare/plans/merl-vs-baselines.toml (or $COMPARE_PLAN).
# Env: COMPARE_PARALLEL=1|2 (runs at a time; default the plan's `parallel`),
#      COMPARE_OUT (results folder; default runs/compare-<plan name>),
#      COMPARE_SUMMARY_ONLY=1 (launch nothing: summarise the finished runs),
#      COMPARE_AGENTS="sac-state ddpg-state" (run only these agents' runs; default all).
# Writes COMPARE_OUT/runs/<id>/ (full run directories), logs/, curves/, summary.{md,txt,json},
# profiles.png, <task>.png. Ends with: RESULT compare key=value ...
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
plan="${1:-${COMPARE_PLAN:-benchmarks/compare/plans/merl-vs-baselines.toml}}"
out=(); [ -n "${COMPARE_OUT:-}" ] && out=(--out "$COMPARE_OUT")
only=(); for agent in ${COMPARE_AGENTS:-}; do only+=(--agent "$agent"); done
deploy/setup.sh >/dev/null
status=0
if [ "${COMPARE_SUMMARY_ONLY:-0}" != 1 ]; then
  cargo build -q --release -p mmrl-deploy -p mmrl-actor -p mmrl-learner -p mmrl-replay
  # Exit 3: some runs are not finished (they run again next time); the summary still comes.
  .venv/bin/python benchmarks/compare/runner.py "$plan" "${out[@]}" "${only[@]}" || status=$?
  [ "$status" = 3 ] || [ "$status" = 0 ] || exit "$status"
fi
.venv/bin/python benchmarks/compare/compare.py "$plan" "${out[@]}"
exit "$status"
