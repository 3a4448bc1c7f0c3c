#!/usr/bin/env bash
# benchmarks/interop/run.sh — checkpoints that load in PyTorch (issue 18): trains a tiny
# MERL run (the test mode: real processes, real libtorch), records the Rust policy's
# actions on a few observations of a fresh episode (`mmrl eval --record`), loads the run's
# agent.safetensors into the PyTorch networks of benchmarks/learner/merl_torch.py
# (deploy/load_policy.py) and compares the actions, for MERL (image + proprio) and for
# DrQ-v2-style settings (image only, plain MLP). Needs a Python with full PyTorch, which
# the project venv does not have (it carries only libtorch): its own venv,
# benchmarks/.venv-interop (torch 2.11.0 + safetensors, ~5 GB, made once).
# Ends with: RESULT interop max_abs_diff_merl=… max_abs_diff_drqv2=… tolerance=1e-4 ok=yes|no
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
venv="benchmarks/.venv-interop"
if ! "$venv/bin/python" -c "import torch, safetensors; assert torch.__version__.startswith('2.11.0')" 2>/dev/null; then
  echo "creating $venv (full torch 2.11.0 + safetensors 0.8.0, ~5 GB)" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q torch==2.11.0 numpy==2.1.3 safetensors==0.8.0
fi
cargo build -q --release --workspace --bins
runs="target/interop-runs"
rm -rf "$runs"
results=()
ok=yes
for variant in merl drqv2; do
  sets=(--set "run.dir=\"$runs\"" --set "run.id=\"interop-$variant\"")
  if [ "$variant" = drqv2 ]; then
    sets+=(--set 'learner.agent.network.modalities=["image"]' --set learner.agent.network.mlp.layer_norm=false
           --set learner.agent.network.mlp.layers=3 --set learner.agent.ddpg.target_includes_fusion=true)
  fi
  echo "== $variant: a tiny training run (mmrl --test)"
  target/release/mmrl --test "${sets[@]}" | tail -3
  dir="$runs/interop-$variant"
  target/release/mmrl eval "$dir" --episodes 1 --videos 0 --record 5 --out "$dir/evals/interop"
  out="$("$venv/bin/python" deploy/load_policy.py "$dir" --check "$dir/evals/interop/record.json")" || ok=no
  echo "$out"
  diff="$(echo "$out" | sed -n 's/.*max |torch − rust| = \([^ ]*\).*/\1/p')"
  results+=("max_abs_diff_$variant=${diff:-none}")
done
echo "RESULT interop ${results[*]} tolerance=1e-4 ok=$ok"
[ "$ok" = yes ]
