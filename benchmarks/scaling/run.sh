#!/usr/bin/env bash
# benchmarks/scaling/run.sh — how the whole system scales on this host, measured through the
# real launcher (`mmrl`) with real processes, in one run:
#   A_n  env steps/s with n actor processes while the learner is idle (its rate limiter's
#        min size is never reached, so it only waits), n = 1, 2, 4, ... up to the core count;
#   B    learner updates/s alone (one actor held back by the rate limiter: 64000 samples per
#        insert lets it insert one step per 1000 updates of batch 64);
#   C_n  learner and n actors both free-running (min-size limiter only): updates/s, env
#        steps/s, the learner's share of time waiting for batches, and the policy lag in
#        versions (learner version when an episode ends − version that acted).
# Each phase runs SCALING_SECONDS (default 60); figures use the window after the first
# SCALING_WARMUP_S seconds (default 20: process start, model build, first batches).
# Floor (issue 8): A_2 / A_1 >= 1.6 on a 2-core host.
# Env: SCALING_CONFIG (default deploy/configs/merl-reach-duplo-cpu.toml, the default CPU run),
#      SCALING_SECONDS, SCALING_WARMUP_S, SCALING_RENDER_THREADS (actor.render_threads, default
#      the config's), SCALING_MAX_ACTORS (default nproc).
# Ends with: RESULT scaling key=value ...
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
config="${SCALING_CONFIG:-deploy/configs/merl-reach-duplo-cpu.toml}"
seconds="${SCALING_SECONDS:-60}"
warmup="${SCALING_WARMUP_S:-20}"
max_actors="${SCALING_MAX_ACTORS:-$(nproc)}"
deploy/setup.sh >/dev/null
echo "== building (release)"
cargo build -q --release -p mmrl-deploy -p mmrl-actor -p mmrl-learner -p mmrl-replay
out="$(mktemp -d /tmp/mmrl-scaling.XXXXXX)"
trap 'rm -rf "$out"' EXIT
counts=""; n=1
while [ "$n" -lt "$max_actors" ]; do counts+="$n "; n=$((n * 2)); done
counts+="$max_actors"
common=(--set run.evaluators=0 --set run.max_env_steps=1000000000 --set "run.max_seconds=$seconds"
        --set replay.stats_period_s=1.0 --set "run.dir=\"$out\"" --set run.progress_every_s=1000
        --set learner.run.metrics_every=10)
if [ -n "${SCALING_RENDER_THREADS:-}" ]; then common+=(--set "actor.render_threads=$SCALING_RENDER_THREADS"); fi
# CPU seconds (user + system) of each child process of the launcher: "name seconds" lines.
cpu_snapshot() {
  local tick pid cmd kind; tick="$(getconf CLK_TCK)"
  for pid in $(pgrep -P "$1"); do
    cmd="$(tr '\0' ' ' < "/proc/$pid/cmdline" 2>/dev/null)" || continue
    case "$cmd" in
      *mmrl-replay*) kind=replay ;;
      *mmrl-learner*) kind=learner ;;
      *" --eval "*) kind=eval ;;
      *mmrl-actor*) kind="actor-$(sed 's/.*--index \([0-9]*\).*/\1/' <<<"$cmd")" ;;
      *) kind=other ;;
    esac
    # utime and stime are fields 14 and 15 of /proc/PID/stat (12 and 13 after "pid (comm)")
    sed 's/^[0-9]* ([^)]*) //' "/proc/$pid/stat" 2>/dev/null | awk -v k="$kind" -v t="$tick" '{ print k, ($12 + $13) / t }'
  done
}
phase() { # name actors extra-sets...
  local name="$1" actors="$2"; shift 2
  echo "== phase $name: $actors actor(s), ${seconds} s"
  target/release/mmrl "$config" --actors "$actors" "${common[@]}" --set "run.id=\"$name\"" "$@" \
    > "$out/$name.out" 2>&1 &
  local launcher=$!
  sleep "$warmup"; cpu_snapshot "$launcher" > "$out/$name.cpu0"
  sleep $((seconds - warmup - 2)); cpu_snapshot "$launcher" > "$out/$name.cpu1"
  echo "$((seconds - warmup - 2))" > "$out/$name.cpu_window"
  if ! wait "$launcher"; then
    tail -30 "$out/$name.out"; echo "phase $name failed" >&2; exit 1
  fi
}
idle=(--set replay.capacity=100000 --set replay.rate_limiter.min_size_to_sample=100000)
for n in $counts; do phase "A_$n" "$n" "${idle[@]}"; done
phase B 1 --set replay.rate_limiter.samples_per_insert=64000.0 --set replay.rate_limiter.min_size_to_sample=1000 \
  --set replay.rate_limiter.error_buffer=128000.0
free=(--set learner.run.updates_per_step=0 --set replay.rate_limiter.min_size_to_sample=1000)
for n in $counts; do phase "C_$n" "$n" "${free[@]}"; done
python3 benchmarks/scaling/report.py "$out" "$warmup" "$config" $counts
