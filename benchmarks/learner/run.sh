#!/usr/bin/env bash
# benchmarks/learner/run.sh — the learner's update time in tch against the same networks
# and update in PyTorch (benchmarks/learner/merl_torch.py, own venv with torch 2.11.0,
# the version tch 0.24 binds and the GPU test machine's),
# same thread count and batch, on this machine; plus the augmentation's share of the
# update and the batch parse time. On a GPU host, run with DEVICE=cuda:0 for GPU figures (both sides on that GPU;
# timers read after a device synchronise). The GPU test machine runs this through
# deploy/device-check.sh (docs/gpu.md).
#
# Env: THREADS (default 2), PAPER_REPEATS (5), CPU_REPEATS (30), ROUNDS (2), DEVICE (cpu).
# Ends with: RESULT learner key=value ...
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
threads="${THREADS:-2}"; paper="${PAPER_REPEATS:-5}"; cpu="${CPU_REPEATS:-30}"; device="${DEVICE:-cpu}"
venv="benchmarks/.venv-learner"
if ! "$venv/bin/python" -c "import torch; assert torch.__version__.startswith('2.11.0')" 2>/dev/null; then
  echo "creating $venv (full torch 2.11.0, ~5 GB)" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q torch==2.11.0 numpy
fi
cargo build -q --release -p mmrl-learner --bin learner-bench
args=(--threads "$threads" --paper-repeats "$paper" --cpu-repeats "$cpu" --device "$device")
rounds="${ROUNDS:-2}"
# The two sides alternate, round after round, and each figure is the best round's: other
# work on a shared machine then slows both sides alike instead of whichever ran second.
tch_all=""; torch_all=""
for round in $(seq 1 "$rounds"); do
  echo "== round $round: tch (mmrl-learner) =="
  out="$(target/release/learner-bench "${args[@]}")"; echo "$out"; tch_all+="$out"$'\n'
  echo "== round $round: PyTorch (merl_torch.py) =="
  out="$("$venv/bin/python" -W ignore benchmarks/learner/merl_torch.py "${args[@]}")"; echo "$out"; torch_all+="$out"$'\n'
done
# best (smallest) value of key $2 over the rounds in $1
get() { grep -o "$2=[0-9.e+-]*" <<<"$1" | cut -d= -f2 | sort -g | head -1; }
t_paper="$(get "$tch_all" paper_update_ms)"; p_paper="$(get "$torch_all" paper_update_ms)"
t_cpu="$(get "$tch_all" cpu_update_ms)"; p_cpu="$(get "$torch_all" cpu_update_ms)"
t_aug="$(get "$tch_all" paper_aug_ms)"; t_grid="$(get "$tch_all" paper_grid_sample_aug_ms)"
p_aug="$(get "$torch_all" paper_aug_ms)"
parse="$(get "$tch_all" paper_parse_ms)"
share="$(awk -v a="$t_aug" -v b="$t_paper" 'BEGIN { printf "%.4f", a / b }')"
cpu_share="$(get "$tch_all" cpu_aug_share)"
ratio() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.3f", a / b }'; }
echo
printf '%-28s %12s %12s %8s\n' "figure" "tch" "pytorch" "pt/tch"
printf '%-28s %12s %12s %8s\n' "paper update ms (B256)" "$t_paper" "$p_paper" "$(ratio "$p_paper" "$t_paper")"
printf '%-28s %12s %12s %8s\n' "cpu preset update ms (B128)" "$t_cpu" "$p_cpu" "$(ratio "$p_cpu" "$t_cpu")"
echo "augmentation (crop, obs+next): tch ${t_aug} ms (PyTorch ${p_aug} ms) = share ${share} of the paper update (cpu preset ${cpu_share}); DrQ-v2 grid_sample formulation ${t_grid} ms"
echo "batch parse (paper size, bytes -> tensors): ${parse} ms"
echo "batch wait with the replay server feeding: not measured here (needs the multi-process harness)"
echo "RESULT learner device=$device threads=$threads paper_update_ms=$t_paper paper_update_ms_pytorch=$p_paper paper_speedup=$(ratio "$p_paper" "$t_paper") cpu_update_ms=$t_cpu cpu_update_ms_pytorch=$p_cpu cpu_speedup=$(ratio "$p_cpu" "$t_cpu") aug_share=$share aug_share_cpu=$cpu_share grid_sample_aug_ms=$t_grid parse_ms=$parse"
