#!/usr/bin/env bash
# benchmarks/coral/run.sh — CoRAL's full update (representation + critics + actor +
# temperature + target, CoralAgent::update_sequences) in tch against the same networks,
# losses and update in PyTorch (benchmarks/coral/coral_torch.py, the full-torch venv the
# learner benchmark uses), same thread count, same batch, on this machine. Both sides build
# from the configs coral-bench resolves (the CPU preset and the paper's sizes); the
# parameter count of every module must agree or the run stops.
#
# Env: THREADS (2), SIZES (cpu,paper), VARIANTS (v,p; also r = reconstruction for both),
#      CPU_REPEATS (10), PAPER_REPEATS (3), ROUNDS (2).
# Ends with: RESULT coral key=value ...
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
threads="${THREADS:-2}"; sizes="${SIZES:-cpu,paper}"; variants="${VARIANTS:-v,p}"
rounds="${ROUNDS:-2}"
venv="benchmarks/.venv-learner"
if ! "$venv/bin/python" -c "import torch; assert torch.__version__.startswith('2.13.0')" 2>/dev/null; then
  echo "creating $venv (full torch 2.13.0, ~5 GB)" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q torch==2.13.0 numpy
fi
cargo build -q --release -p mmrl-learner --bin coral-bench
bench=(target/release/coral-bench --threads "$threads" --sizes "$sizes" --variants "$variants"
       --cpu-repeats "${CPU_REPEATS:-10}" --paper-repeats "${PAPER_REPEATS:-3}")
work="$(mktemp -d)"; trap 'rm -rf "$work"' EXIT
"${bench[@]}" --dump-configs "$work/configs.json"
cases="$("$venv/bin/python" -c "import json, sys; print(' '.join(json.load(open(sys.argv[1]))))" "$work/configs.json")"

# The two sides alternate, round after round, and each figure is the best round's: other
# work on a shared machine then slows both sides alike instead of whichever ran second.
tch_all=""; torch_all=""
for round in $(seq 1 "$rounds"); do
  echo "== round $round: tch (coral-bench) =="
  out="$("${bench[@]}")"; echo "$out"; tch_all+="$out"$'\n'
  echo "== round $round: PyTorch (coral_torch.py) =="
  out="$("$venv/bin/python" -W ignore benchmarks/coral/coral_torch.py --threads "$threads" --configs "$work/configs.json")"
  echo "$out"; torch_all+="$out"$'\n'
done

# value of key $2 in $1: the smallest over the rounds (or the first, for non-numbers)
get() { grep -o "\b$2=[^ ]*" <<<"$1" | cut -d= -f2 | sort -g | head -1; }
first() { grep -o "\b$2=[^ ]*" <<<"$1" | cut -d= -f2 | head -1; }
ratio() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.3f", a / b }'; }
per_s() { awk -v a="$1" 'BEGIN { printf "%.2f", 1000 / a }'; }

for case in $cases; do
  t="$(first "$tch_all" "${case}_params")"; p="$(first "$torch_all" "${case}_params")"
  if [ -z "$t" ] || [ "$t" != "$p" ]; then
    echo "FAIL: $case parameter counts differ (the two sides do not build the same networks):" >&2
    echo "  tch:     $t" >&2
    echo "  pytorch: $p" >&2
    exit 1
  fi
done

echo
printf '%-9s %-6s %10s %10s %10s %9s %9s %8s %19s %19s\n' case batch params "tch ms" "pt ms" "tch up/s" "pt up/s" "pt/tch" "tch repr+sac ms" "pt repr+sac ms"
result="RESULT coral threads=$threads"
floor=holds
for case in $cases; do
  t_ms="$(get "$tch_all" "${case}_update_ms")"; p_ms="$(get "$torch_all" "${case}_update_ms")"
  t_repr="$(get "$tch_all" "${case}_repr_ms")"; t_sac="$(get "$tch_all" "${case}_sac_ms")"
  p_repr="$(get "$torch_all" "${case}_repr_ms")"; p_sac="$(get "$torch_all" "${case}_sac_ms")"
  params="$(first "$tch_all" "${case}_params_total")"; batch="$(first "$tch_all" "${case}_batch")"
  r="$(ratio "$p_ms" "$t_ms")"
  printf '%-9s %-6s %10s %10s %10s %9s %9s %8s %19s %19s\n' "$case" "$batch" "$params" "$t_ms" "$p_ms" \
    "$(per_s "$t_ms")" "$(per_s "$p_ms")" "$r" "$t_repr+$t_sac" "$p_repr+$p_sac"
  if awk -v r="$r" 'BEGIN { exit !(r < 1.0) }'; then floor=fails; fi
  result+=" ${case}_ms=$t_ms ${case}_ms_pytorch=$p_ms ${case}_speedup=$r ${case}_params=$params"
done
echo "cases: <size>_<variant>, v = V-CoRAL, p = P-CoRAL, r = reconstruction for both; ms = best round's median full update"
echo "floor (tch no slower than PyTorch in every case): $floor"
echo "$result floor=$floor"
