#!/usr/bin/env bash
# benchmarks/coral/run.sh — CoRAL's full update (representation + critics + actor +
# temperature + target, CoralAgent::update_sequences) in tch against the same networks,
# losses and update in PyTorch (benchmarks/coral/coral_torch.py, the full-torch venv the
# learner benchmark uses), same thread count, same batch, on this machine. Both sides build
# from the configs coral-bench resolves (the CPU preset and the paper's sizes); the
# parameter count of every module must agree or the run stops.
#
# Env: THREADS (2), SIZES (cpu,paper), VARIANTS (v,p; also r = reconstruction for both),
#      CPU_REPEATS (30), PAPER_REPEATS (6), ROUNDS (1), OMP_WAIT_POLICY (PASSIVE),
#      DEVICE (cpu; cuda:N on a GPU host puts both sides on that GPU, timers read after a
#      device synchronise; the GPU test machine runs it through deploy/device-check.sh).
# The repeats are the timed updates of each side alone and the lock-step pairs.
# OMP_WAIT_POLICY is exported to both sides alike. PASSIVE by default: on a shared machine
# with more runnable threads than cores, libgomp's default spin-waiting of the 2 intra-op
# threads made every update of either side 3-6x slower and its time a lottery (measured
# 2026-12-13, CPU preset, 2 threads: ~750 ms per update spinning, ~130 ms passive).
# Two measurements: each side alone (ROUNDS rounds, alternating, best round's median), and
# lock-step pairs (coral_torch.py drives `coral-bench --lockstep`, one update each in turn),
# whose median per-pair ratio is the headline: on a shared machine both updates of a pair
# meet the same load. The process CPU time per update is reported beside the wall time.
# Ends with: RESULT coral key=value ...
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"
threads="${THREADS:-2}"; sizes="${SIZES:-cpu,paper}"; variants="${VARIANTS:-v,p}"; device="${DEVICE:-cpu}"
rounds="${ROUNDS:-1}"
venv="benchmarks/.venv-learner"
if ! "$venv/bin/python" -c "import torch; assert torch.__version__.startswith('2.11.0')" 2>/dev/null; then
  echo "creating $venv (full torch 2.11.0, ~5 GB)" >&2
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q torch==2.11.0 numpy
fi
cargo build -q --release -p mmrl-learner --bin coral-bench
bench=(target/release/coral-bench --threads "$threads" --sizes "$sizes" --variants "$variants"
       --cpu-repeats "${CPU_REPEATS:-30}" --paper-repeats "${PAPER_REPEATS:-6}" --device "$device")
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
  out="$("$venv/bin/python" -W ignore benchmarks/coral/coral_torch.py --threads "$threads" --device "$device" --configs "$work/configs.json")"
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

echo "== lock-step: single updates alternating between tch and PyTorch, pair by pair =="
lock="$("$venv/bin/python" -W ignore benchmarks/coral/coral_torch.py --threads "$threads" --device "$device" --configs "$work/configs.json" --lockstep "${bench[@]}")"
echo "$lock"

echo
echo "separate runs (each side alone, best of $rounds round(s) of the median update):"
printf '%-9s %-6s %10s %10s %10s %9s %9s %8s %19s %19s\n' case batch params "tch ms" "pt ms" "tch up/s" "pt up/s" "pt/tch" "tch repr+sac ms" "pt repr+sac ms"
for case in $cases; do
  t_ms="$(get "$tch_all" "${case}_update_ms")"; p_ms="$(get "$torch_all" "${case}_update_ms")"
  t_repr="$(get "$tch_all" "${case}_repr_ms")"; t_sac="$(get "$tch_all" "${case}_sac_ms")"
  p_repr="$(get "$torch_all" "${case}_repr_ms")"; p_sac="$(get "$torch_all" "${case}_sac_ms")"
  params="$(first "$tch_all" "${case}_params_total")"; batch="$(first "$tch_all" "${case}_batch")"
  printf '%-9s %-6s %10s %10s %10s %9s %9s %8s %19s %19s\n' "$case" "$batch" "$params" "$t_ms" "$p_ms" \
    "$(per_s "$t_ms")" "$(per_s "$p_ms")" "$(ratio "$p_ms" "$t_ms")" "$t_repr+$t_sac" "$p_repr+$p_sac"
done
echo
echo "lock-step pairs (medians; pt/tch = median of the per-pair ratios):"
printf '%-9s %6s %10s %10s %9s %9s %8s %13s %11s %11s %8s\n' case pairs "tch ms" "pt ms" "tch up/s" "pt up/s" "pt/tch" "pt/tch q1-q3" "tch cpu ms" "pt cpu ms" "cpu pt/tch"
result="RESULT coral device=$device threads=$threads omp_wait_policy=$OMP_WAIT_POLICY"
floor=holds; within_noise=yes
for case in $cases; do
  t_ms="$(first "$lock" "${case}_lockstep_tch_ms")"; p_ms="$(first "$lock" "${case}_lockstep_pt_ms")"
  r="$(first "$lock" "${case}_lockstep_ratio")"; pairs="$(first "$lock" "${case}_lockstep_pairs")"
  t_cpu="$(first "$lock" "${case}_lockstep_tch_cpu_ms")"; p_cpu="$(first "$lock" "${case}_lockstep_pt_cpu_ms")"
  cpu_r="$(first "$lock" "${case}_lockstep_cpu_ratio")"
  q1="$(first "$lock" "${case}_lockstep_ratio_q1")"; q3="$(first "$lock" "${case}_lockstep_ratio_q3")"
  printf '%-9s %6s %10s %10s %9s %9s %8s %13s %11s %11s %8s\n' "$case" "$pairs" "$t_ms" "$p_ms" \
    "$(per_s "$t_ms")" "$(per_s "$p_ms")" "$r" "$q1-$q3" "$t_cpu" "$p_cpu" "$cpu_r"
  if awk -v r="$r" 'BEGIN { exit !(r < 1.0) }'; then floor=fails; fi
  if awk -v r="$q3" 'BEGIN { exit !(r < 1.0) }'; then within_noise=no; fi
  t_best="$(get "$tch_all" "${case}_update_ms")"; p_best="$(get "$torch_all" "${case}_update_ms")"
  result+=" ${case}_ms=$t_ms ${case}_ms_pytorch=$p_ms ${case}_speedup=$r ${case}_speedup_q1=$q1 ${case}_speedup_q3=$q3 ${case}_cpu_speedup=$cpu_r"
  result+=" ${case}_separate_speedup=$(ratio "$p_best" "$t_best") ${case}_params=$(first "$tch_all" "${case}_params_total")"
done
echo "cases: <size>_<variant>, v = V-CoRAL, p = P-CoRAL, r = reconstruction for both"
# The floor holds when every median paired ratio is at least 1; short of that, a case whose
# upper quartile reaches 1 is within the noise of this machine and is said so.
if [ "$floor" = fails ] && [ "$within_noise" = yes ]; then floor=within_noise; fi
echo "floor (tch no slower than PyTorch: median paired ratio >= 1 in every case): $floor"
echo "$result floor=$floor"
