#!/usr/bin/env bash
# benchmarks/multihost/run.sh — the cross-host data path (mmrl-bridge over Zenoh, TLS with
# mutual authentication, as a real cross-host run uses it) between network namespaces
# joined by veth pairs on this machine: real-size steps (one 84×84×3 frame + 42 proprio +
# 9 action + header) from 1 and 2 actor hosts (2 publishing actor processes each, as fast
# as they can) into a real replay server on the hub. Against the same machine's plain TCP
# stream of the same messages between the same namespaces, written 32 steps at a time as
# the bridge sends them (ratio of bytes/s; the same stream a step a write beside it), the
# weight broadcast time of a 1M-parameter (4 MB) version to two hosts, the bridges' CPU
# per 1 000 steps/s against the plain stream's own (its sender's and sink's), the cores the
# bridges, the publishing actors and the replay server each used (where the 2 cores went),
# and the latency p50/p99 of a message; the bridge over each of Zenoh's links: `tls/` (TLS
# 1.3 over TCP with mutual authentication, as across hosts; on the patched zenoh-link-tls,
# bridge/vendor/zenoh-link-tls), `quic/` (QUIC, the same authentication, over UDP) and plain
# `tcp/` (the bridge's own cost without encryption). Env: STEPS (per actor, default 40000: about 2.5 s of flow a phase;
# at least 2000), PARAMETERS (1000000), KEEP_WORK (1: keep the phases' logs), PIN (1: one
# host only, its processes on CPU 0 and the hub's on CPU 1, the plain stream's sender and
# sink likewise: a core per machine, in place of 2 cores shared by all).
# Needs root (network namespaces). Ends with: RESULT multihost key=value ...
set -Eeuo pipefail
# A command that fails ends the run: say which, rather than end in silence.
trap 'echo "benchmarks/multihost: line $LINENO failed: $BASH_COMMAND" >&2' ERR
export NO_COLOR=1   # plain logs: the figures are read from the replay's stats lines
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
cd "$root"
if [ "$(id -u)" != 0 ]; then echo "benchmarks/multihost needs root (network namespaces)" >&2; exit 2; fi
steps="${STEPS:-40000}"
parameters="${PARAMETERS:-1000000}"
pin="${PIN:-0}"
case "$pin" in 0|1) ;; *) echo "PIN must be 0 or 1, not '$pin'" >&2; exit 2;; esac
hub_cpu=(); host_cpu=(); host_counts="1 2"
if [ "$pin" = 1 ]; then
  if [ "$(nproc)" -lt 2 ]; then echo "PIN=1 needs 2 CPUs" >&2; exit 2; fi
  hub_cpu=(taskset -c 1); host_cpu=(taskset -c 0); host_counts="1"
fi
if [ -n "${SECURE:-}" ]; then echo "SECURE is gone: every run measures tls/, quic/ and tcp/" >&2; exit 2; fi
# Fewer steps make a phase shorter than the replay's stats period can time.
if [ "$steps" -lt 2000 ]; then echo "STEPS must be at least 2000 (got $steps)" >&2; exit 2; fi
cargo build --release -q -p mmrl-bridge -p mmrl-replay -p mmrl-tests --bins
bin="$root/target/release"
tag=$(( $$ % 100000 ))
subnet="10.$((200 + ($$ / 256) % 50)).$(( $$ % 256 ))"
work="$(mktemp -d /tmp/mmrl-multihost-XXXXXX)"
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  # Whatever is left in the host namespaces (a bridge of a failed phase) goes too.
  for i in 0 1; do
    for p in $(ip netns pids "mmrl-${tag}-h${i}" 2>/dev/null); do kill -9 "$p" 2>/dev/null || true; done
  done
  wait 2>/dev/null || true
  for i in 0 1; do
    ip link del "mv${tag}h${i}a" 2>/dev/null || true
    ip netns del "mmrl-${tag}-h${i}" 2>/dev/null || true
  done
  # KEEP_WORK=1 keeps the phases' logs (the bridges', the replay's) for a look at a loss.
  if [ -n "${KEEP_WORK:-}" ]; then echo "the phases' logs are kept in $work" >&2; else rm -rf "$work"; fi
}
trap cleanup EXIT
trap "exit 130" INT TERM
for i in 0 1; do
  ns="mmrl-${tag}-h${i}"; a="mv${tag}h${i}a"; b="mv${tag}h${i}b"
  ip netns add "$ns"
  ip link add "$a" type veth peer name "$b"
  ip link set "$b" netns "$ns"
  ip addr add "$subnet.$((4 * i + 1))/30" dev "$a"; ip link set "$a" up
  ip -n "$ns" addr add "$subnet.$((4 * i + 2))/30" dev "$b"
  ip -n "$ns" link set "$b" up; ip -n "$ns" link set lo up
done
deploy/make-certs.sh "$work/certs" hub h0 h1 >/dev/null
step_bytes="$("$bin/ipc-peer" write-spec --out "$work/spec.toml" | sed 's/step_bytes=//')"
message_bytes=$((step_bytes + 56))   # the payload and its StepHeader
port=$(( 20000 + $$ % 20000 ))

# The baseline: 5× the bridge phases' messages per host (a stream of a few seconds, not a
# fraction of one), 3 times; its median run counts. It writes the steps as the bridge sends
# them, 32 to a message (`STEPS_PER_MESSAGE` of bridge/src/host.rs); the same stream
# written a step at a time is measured beside it (on this VM far slower from one host: a
# reader woken for each 21 KB write across cores costs more than the bytes).
tcp_messages=$((10 * steps))
steps_per_write=32
echo "== plain TCP: $tcp_messages messages of $message_bytes bytes per host, $steps_per_write and 1 to a write, 3 times each (the median)"
tcp_once() {  # hosts steps-per-write -> "aggregate bytes/s, CPU per 1k messages/s"; runs in this shell
  local hosts="$1" per_write="$2" i
  times > "$work/times-before.txt"
  for i in $(seq 0 $((hosts - 1))); do
    "${hub_cpu[@]}" "$bin/ipc-peer" tcp-sink --listen "$subnet.$((4 * i + 1)):$((port + 100 + i))" > "$work/sink$i.out" &
    pids+=($!)
  done
  sleep 0.5
  for i in $(seq 0 $((hosts - 1))); do
    ip netns exec "mmrl-${tag}-h${i}" "${host_cpu[@]}" "$bin/ipc-peer" tcp-send --to "$subnet.$((4 * i + 1)):$((port + 100 + i))" \
      --count "$((tcp_messages / per_write))" --bytes "$((per_write * message_bytes))" > /dev/null 2>&1 &
  done
  wait_for() { while ! grep -q "tcp bytes" "$1" 2>/dev/null; do sleep 0.1; done; }
  for i in $(seq 0 $((hosts - 1))); do wait_for "$work/sink$i.out"; done
  wait
  # The senders' and sinks' CPU: user + system of the shell's finished children, after
  # less before (`times` writes to a file: in a pipe or `$( )` it would count a subshell's;
  # the kernel's network work in softirqs is in neither this nor the bridges' figure).
  times > "$work/times-after.txt"
  python3 - "$work" "$hosts" "$message_bytes" <<'PY'
import re, sys
work, hosts, size = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
def children(path):  # the second line of `times`: the children's user and system time
    line = open(path).read().splitlines()[1]
    return sum(float(m) * 60 + float(s) for m, s in re.findall(r"(\d+)m([\d.]+)s", line))
cpu_s = children(f"{work}/times-after.txt") - children(f"{work}/times-before.txt")
total, longest = 0, 0.0
for i in range(hosts):
    m = re.search(r"bytes=(\d+) seconds=([\d.]+)", open(f"{work}/sink{i}.out").read())
    total += int(m.group(1)); longest = max(longest, float(m.group(2)))
rate = total / longest
# CPU (cores) per 1 000 messages/s: the stream's own cost of a step, beside the bridges'.
print(rate, cpu_s / longest / (rate / size / 1000.0))
PY
}
tcp_rate() {  # hosts steps-per-write -> the median of 3 runs' "bytes/s CPU-per-1k"
  local r
  for r in 1 2 3; do tcp_once "$@"; done | sort -g | sed -n 2p
}
for hosts in $host_counts; do
  tcp_rate "$hosts" "$steps_per_write" > "$work/tcp-$hosts.txt"
  tcp_rate "$hosts" 1 > "$work/tcp-$hosts-step.txt"
done

proc_ticks() { awk '{print $14 + $15}' "/proc/$1/stat" 2>/dev/null; }  # fails once $1 is gone
cpu_ticks() { proc_ticks "$1" || echo 0; }
ns_pid_ticks() {  # hosts -> "pid ticks" of every process in the first `hosts` host namespaces
  local i p t
  for i in $(seq 0 $(($1 - 1))); do
    for p in $(ip netns pids "mmrl-${tag}-h${i}" 2>/dev/null); do
      # (One that ends as it is listed is left out.)
      if t="$(proc_ticks "$p")"; then echo "$p $t"; fi
    done
  done
}
# CPU ticks the namespaces' processes used between two ns_pid_ticks listings: per process
# that lives at the second (from 0 for one started since), so one that ended in between
# takes nothing away.
ticks_between() { awk 'NR == FNR { before[$1] = $2; next } { used += $2 - before[$1] } END { print used + 0 }' "$1" "$2"; }
bridge_run() {  # hosts path(tls/quic/tcp) [sleep_us steps] -> "steps_per_s bytes_per_s cpu_per_1000 broadcast_s ..."
  local hosts="$1" proto="$2" sleep_us="${3:-0}" steps="${4:-$steps}" i hub_tls=()
  local ph="$1-$2${3:+-paced}"   # this phase's files: hosts-path[-paced]
  local run="mh-${tag}-$ph"
  if [ "$proto" != tcp ]; then
    hub_tls=(--tls-ca "$work/certs/ca.pem" --tls-cert "$work/certs/hub.pem" --tls-key "$work/certs/hub.key")
  fi
  cat > "$work/replay.toml" <<TOML
capacity = $((2 * hosts * steps + 100))
n_step = 1
workers = 1
stats_period_s = 0.1
[rate_limiter]
min_size_to_sample = 8
TOML
  "${hub_cpu[@]}" "$bin/mmrl-replay" --run-id "$run" --spec "$work/spec.toml" --config "$work/replay.toml" \
    --actors $((2 * hosts)) --evaluators 0 > "$work/replay-$ph.log" 2>&1 &
  local replay=$!; pids+=($replay)
  # The replay's table (up to 2 * hosts * STEPS steps) is made before it serves: the phase
  # starts once it serves, so that its time and CPU are the flow's.
  local replay_since=$SECONDS
  while ! grep -qs "replay server serving" "$work/replay-$ph.log"; do
    if ! kill -0 "$replay" 2>/dev/null || [ $((SECONDS - replay_since)) -ge 300 ]; then
      echo "the replay server did not come up for the $hosts-host phase; its log ends:" >&2
      tail -n 5 "$work/replay-$ph.log" >&2
      exit 1
    fi
    sleep 0.1
  done
  local listen=()
  for i in $(seq 0 $((hosts - 1))); do listen+=(--listen "$proto/$subnet.$((4 * i + 1)):$port"); done
  "${hub_cpu[@]}" "$bin/mmrl-bridge" hub --run-id "$run" --spec "$work/spec.toml" --actors $((2 * hosts)) "${listen[@]}" \
    "${hub_tls[@]}" --hosts-file "$work/hosts-$ph.tsv" 2> "$work/hub-$ph.log" &
  local hub=$!; pids+=($hub)
  sleep 1
  for i in $(seq 0 $((hosts - 1))); do
    export BIN="$bin" RUN="$run" WORK="$work" HUB="$proto/$subnet.$((4 * i + 1)):$port" I="$i" HOSTS="$ph" STEPS="$steps" SLEEP_US="$sleep_us"
    if [ "$proto" != tcp ]; then
      export HOST_TLS="--tls-ca $work/certs/ca.pem --tls-cert $work/certs/h$i.pem --tls-key $work/certs/h$i.key"
    else
      export HOST_TLS=""
    fi
    # (The publishers send a step that reached no subscriber again, as an actor does:
    # with a full queue iceoryx2 can count a send delivered to none, iceoryx2#1511.)
    ip netns exec "mmrl-${tag}-h${i}" "${host_cpu[@]}" sh -c '
      mount -t tmpfs tmpfs /dev/shm; mkdir -p /tmp/iceoryx2; mount -t tmpfs tmpfs /tmp/iceoryx2
      "$BIN/mmrl-bridge" host --run-id "$RUN" --spec "$WORK/spec.toml" --connect "$HUB" --host "h$I" \
        --actors 2 $HOST_TLS 2> "$WORK/host$I-$HOSTS.log" &
      echo $! > "$WORK/host$I-$HOSTS.pid"
      "$BIN/ipc-peer" await-weights --run "$RUN" --version 2 --timeout-s 600 > "$WORK/weights$I-$HOSTS.out" &
      "$BIN/ipc-peer" publish --run "$RUN" --actor $((2 * I)) --count "$STEPS" --sleep-us "$SLEEP_US" --resend --node "actor-$((2 * I))" --linger-ms 120000 &
      "$BIN/ipc-peer" publish --run "$RUN" --actor $((2 * I + 1)) --count "$STEPS" --sleep-us "$SLEEP_US" --resend --node "actor-$((2 * I + 1))" --linger-ms 120000 &
      wait' > "$work/hostscript$i-$ph.out" 2>&1 &
    pids+=($!)
  done
  wait_log() { while ! [ -s "$1" ]; do sleep 0.05; done; }
  for i in $(seq 0 $((hosts - 1))); do wait_log "$work/host$i-$ph.pid"; done
  local host_pids=() c0=0 c1=0 p r0 r1
  for i in $(seq 0 $((hosts - 1))); do host_pids+=("$(cat "$work/host$i-$ph.pid")"); done
  for p in "$hub" "${host_pids[@]}"; do c0=$((c0 + $(cpu_ticks "$p"))); done
  # The rest of the 2 cores' work: everything else in the hosts' namespaces (the
  # publishing actors), and the hub's replay server.
  ns_pid_ticks "$hosts" > "$work/ticks0-$ph.txt"; r0="$(cpu_ticks "$replay")"; local h0=0 h1=0
  for p in "${host_pids[@]}"; do h0=$((h0 + $(cpu_ticks "$p"))); done
  local total=$((2 * hosts * steps)) t0 t1
  t0="$(date +%s.%N)"
  # (The actors linger: a publisher that exits drops what it still has queued.)
  # Until every step is in, or the count (stored + refused) has not moved for 5 s: steps
  # lost in transit are counted, not waited for.
  local last_count=-1 still_since=$SECONDS count
  while ! grep -qs "inserts=$total " "$work/replay-$ph.log"; do
    sleep 0.2
    # (No stats line yet is no count: with pipefail a grep that finds none would end the script.)
    count="$(grep -a -o 'inserts=[0-9]*' "$work/replay-$ph.log" 2>/dev/null | tail -1 || true)"
    if [ "$count" != "$last_count" ]; then last_count="$count"; still_since=$SECONDS; fi
    if [ $((SECONDS - still_since)) -ge 5 ] && [ -n "$count" ]; then break; fi
  done
  t1="$(date +%s.%N)"
  for p in "$hub" "${host_pids[@]}"; do c1=$((c1 + $(cpu_ticks "$p"))); done
  ns_pid_ticks "$hosts" > "$work/ticks1-$ph.txt"; r1="$(cpu_ticks "$replay")"
  for p in "${host_pids[@]}"; do h1=$((h1 + $(cpu_ticks "$p"))); done
  # A weights version of $parameters f32s, from the hub to every host.
  "${hub_cpu[@]}" "$bin/ipc-peer" publish-weights --run "$run" --version 2 --parameters "$parameters" --linger-ms 100 > "$work/published-$ph.out"
  local waited
  for i in $(seq 0 $((hosts - 1))); do
    waited=$SECONDS
    while ! grep -q unix_s "$work/weights$i-$ph.out"; do
      sleep 0.05
      if [ $((SECONDS - waited)) -ge 60 ]; then
        echo "host h$i got no weights within 60 s; its bridge's log ends:" >&2
        tail -n 5 "$work/host$i-$ph.log" >&2
        exit 1
      fi
    done
  done
  # A phase counts only if every bridge lived through it.
  for p in "$hub" "${host_pids[@]}"; do
    if ! kill -0 "$p" 2>/dev/null; then
      echo "a bridge ($p) ended during the $hosts-host phase (over $proto); the logs end:" >&2
      tail -n 3 "$work/hub-$ph.log" "$work"/host*-"$ph".log >&2
      exit 1
    fi
  done
  # A hub bridge stopped by a signal does not end the hosts' runs (they wait for the
  # next hub): each host bridge is stopped too.
  kill -TERM "$hub"; wait "$hub" || true
  for p in "${host_pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  kill -TERM "$replay"; wait "$replay" || true
  python3 - "$work" "$hosts" "$t0" "$t1" "$c0" "$c1" "$total" "$message_bytes" "$(getconf CLK_TCK)" "$ph" \
    "$(( $(ticks_between "$work/ticks0-$ph.txt" "$work/ticks1-$ph.txt") - (h1 - h0) ))" "$((r1 - r0))" <<'PY'
import re, sys, datetime
work, hosts, t0, t1, c0, c1, total, size, hz, ph, actor_ticks, replay_ticks = sys.argv[1:]
hosts, total, size, hz = int(hosts), int(total), int(size), int(hz)
# Rate from the replay's own stats lines: first insert to the last.
first = last = None
rejected = 0
for line in open(f"{work}/replay-{ph}.log"):
    m = re.search(r"^\S*?(\d{4}-\d\d-\d\dT[\d:.]+)Z.*replay stats .*inserts=(\d+) .*rejected=(\d+)", line)
    if not m:
        continue
    t = datetime.datetime.fromisoformat(m.group(1)).timestamp()
    n = int(m.group(2))
    if n > 0 and first is None:
        first = (t, n)
    if last is None or n > last[1]:
        last = (t, n)
        rejected = int(m.group(3))
    if n >= total:
        break
if first is None or last[0] <= first[0]:
    sys.exit(f"the replay's stats show no insert rate for the {hosts}-host phase (too few steps?)")
rate = (last[1] - first[1]) / (last[0] - first[0])
lost = total - last[1] - rejected
seconds = float(t1) - float(t0)
cpu = (int(c1) - int(c0)) / hz / seconds
# Cores the publishing actors and the replay server used over the phase (the bridges':
# `cpu`): where the 2 cores went.
actor_cores = int(actor_ticks) / hz / seconds
replay_cores = int(replay_ticks) / hz / seconds
published = float(re.search(r"unix_s=([\d.]+)", open(f"{work}/published-{ph}.out").read()).group(1))
got = max(float(re.search(r"unix_s=([\d.]+)", open(f"{work}/weights{i}-{ph}.out").read()).group(1)) for i in range(hosts))
# Message latency (host bridge's first send to the replay holding the steps) over the
# newest 8192 messages of each host, as the hub's bridge wrote it at its end: the worst host.
rows = [l.split("\t") for l in open(f"{work}/hosts-{ph}.tsv").read().splitlines()[1:]]
p50 = max(float(r[3]) for r in rows)
p99 = max(float(r[4]) for r in rows)
print(rate, rate * size, cpu / (rate / 1000.0), got - published, lost, rejected, p50, p99,
      cpu, actor_cores, replay_cores)
PY
}
# Each phase's figures in its file: hosts-path.
for path in tls quic tcp; do
  for hosts in $host_counts; do bridge_run "$hosts" "$path" > "$work/phase-$hosts-$path.txt"; done
done
# The latency of a paced flow, far below what the link carries: each actor sleeps
# $pace_us µs after each step (about 1 000 steps/s per actor), so a message's latency is
# the link's and the bridges', not the queues'.
# (Not with PIN=1, which measures one host's throughput only.)
pace_us=1000
# (5 000 steps per actor at most: about 6 s a phase.)
paced_steps=$(( steps / 2 < 5000 ? steps / 2 : 5000 ))
if [ "$pin" = 0 ]; then
  for path in tls tcp; do
    for hosts in 1 2; do
      bridge_run "$hosts" "$path" "$pace_us" "$paced_steps" > "$work/phase-$hosts-$path-paced.txt"
    done
  done
fi
python3 - "$work" "$message_bytes" "$parameters" "$((2 * steps))" "$pace_us" "$pin" <<'PY'
import sys
work, size, params, per_host, pace_us = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
pinned = sys.argv[6] == "1"
host_counts = (1,) if pinned else (1, 2)
paths = (("tls", "tls/ mTLS"), ("quic", "quic/ mTLS"), ("tcp", "tcp/ plain"))
read = lambda name: [float(x) for x in open(f"{work}/{name}.txt").read().split()]
tcp = {h: read(f"tcp-{h}") for h in host_counts}           # bytes/s, CPU per 1k steps/s
tcp_step = {h: read(f"tcp-{h}-step") for h in host_counts}  # the same, a step per write
keys = ("rate", "bytes", "cpu_k", "weights_s", "lost", "refused", "p50", "p99", "bridges", "actors", "replay")
phase = {(h, p): dict(zip(keys, read(f"phase-{h}-{p}"))) for h in host_counts for p, _ in paths}
paced = {} if pinned else {(h, p): dict(zip(keys, read(f"phase-{h}-{p}-paced"))) for h in (1, 2) for p in ("tls", "tcp")}
print()
print(f"{'path':<30}{'steps/s':>10}{'MB/s':>9}{'× TCP':>8}{'CPU / 1k steps/s':>18}{'× TCP CPU':>11}"
      f"{'cores: bridges, actors, replay':>33}{'lost, refused':>15}{'latency p50, p99 ms':>21}")
for hosts in host_counts:
    rate, cpu_k = tcp[hosts]
    print(f"{'plain TCP, ' + str(hosts) + ' host' + 's' * (hosts > 1):<30}{rate/size:>10.0f}{rate/1e6:>9.1f}{1:>8.2f}{cpu_k:>13.3f} core{1:>11.2f}")
    step_rate, step_cpu_k = tcp_step[hosts]
    print(f"{'  the same, a step a write':<30}{step_rate/size:>10.0f}{step_rate/1e6:>9.1f}{step_rate/rate:>8.2f}"
          f"{step_cpu_k:>13.3f} core{step_cpu_k/cpu_k:>11.2f}")
    for path, name in paths:
        f = phase[(hosts, path)]
        print(f"{'bridge (' + name + '), ' + str(hosts) + ' host' + 's' * (hosts > 1):<30}{f['rate']:>10.0f}{f['bytes']/1e6:>9.1f}"
              f"{f['bytes']/rate:>8.2f}{f['cpu_k']:>13.3f} core{f['cpu_k']/cpu_k:>11.2f}"
              f"{f['bridges']:>15.2f},{f['actors']:>8.2f},{f['replay']:>8.2f}"
              f"{f['lost']:>9.0f},{f['refused']:>5.0f}{f['p50']:>13.1f},{f['p99']:>7.1f}")
print(f"plain TCP: the steps written 32 to a write, as the bridge sends them (the baseline of × TCP); "
      f"a step a write beside it")
print(f"steps per host: {per_host}; lost: never reached the hub; refused: the rest of an episode a loss cut")
print("CPU / 1k steps/s: plain TCP, its sender's and sink's; a bridge, both ends' bridges (the actors and the replay not counted);"
      " cores: what the bridges, the publishing actors and the replay server used of the 2 cores over the phase")
print("latency: of a 32-step message, from the host bridge's first send to the replay holding its steps, "
      "over each host's newest 8192 messages (the worst host), with the actors publishing as fast as they can: "
      "mostly queueing")
if pinned:
    s1, q1, p1 = phase[(1, "tls")], phase[(1, "quic")], phase[(1, "tcp")]
    print("pinned: the actor host's processes on CPU 0, the hub's (bridge, replay, the weights' publisher) on CPU 1; "
          "the plain stream's sender on CPU 0, its sink on CPU 1 (the kernel's network work runs where it falls)")
    print(f"RESULT multihost pinned=1 secure=tls steps_per_s_1host={s1['rate']:.0f} ratio_vs_tcp_1host={s1['bytes']/tcp[1][0]:.2f} "
          f"ratio_vs_tcp_step_writes_1host={s1['bytes']/tcp_step[1][0]:.2f} "
          f"steps_per_s_1host_quic={q1['rate']:.0f} ratio_vs_tcp_1host_quic={q1['bytes']/tcp[1][0]:.2f} "
          f"steps_per_s_1host_plain_tcp_bridge={p1['rate']:.0f} ratio_vs_tcp_1host_plain_tcp_bridge={p1['bytes']/tcp[1][0]:.2f} "
          f"lost_1host={s1['lost'] + q1['lost'] + p1['lost']:.0f}")
    sys.exit(0)
for path, name in paths:
    if path == "quic":
        continue
    cells = ", ".join(f"{h} host{'s' * (h > 1)} {paced[(h, path)]['rate']:.0f} steps/s: {paced[(h, path)]['p50']:.1f} / {paced[(h, path)]['p99']:.1f} ms"
                      for h in (1, 2))
    lost = sum(paced[(h, path)]["lost"] for h in (1, 2))
    print(f"paced ({pace_us} µs after each step, 2 actors a host), {name}, latency p50 / p99: {cells}; lost {lost:.0f}")
w2 = phase[(2, "tls")]["weights_s"]
print(f"weights broadcast, {params/1e6:.1f}M parameters ({params*4/1e6:.0f} MB) to 2 hosts: {w2*1000:.0f} ms")
ten_gbit = 10e9 / 8 / size
s1, s2, p2 = phase[(1, "tls")], phase[(2, "tls")], phase[(2, "tcp")]
q1, q2 = phase[(1, "quic")], phase[(2, "quic")]
print(f"a 10 Gb/s link carries at most {ten_gbit:.0f} steps/s of this size; the bridge over tls/ moved {s2['rate']:.0f}/s here")
print(f"RESULT multihost secure=tls steps_per_s_1host={s1['rate']:.0f} steps_per_s_2hosts={s2['rate']:.0f} "
      f"mb_per_s_2hosts={s2['bytes']/1e6:.1f} ratio_vs_tcp_1host={s1['bytes']/tcp[1][0]:.2f} "
      f"ratio_vs_tcp_step_writes_1host={s1['bytes']/tcp_step[1][0]:.2f} ratio_vs_tcp_step_writes_2hosts={s2['bytes']/tcp_step[2][0]:.2f} "
      f"ratio_vs_tcp_2hosts={s2['bytes']/tcp[2][0]:.2f} weights_broadcast_ms={w2*1000:.0f} "
      f"bridge_cpu_per_1k_steps_s={s2['cpu_k']:.3f} tcp_cpu_per_1k_steps_s={tcp[2][1]:.3f} "
      f"cpu_ratio_vs_tcp_2hosts={s2['cpu_k']/tcp[2][1]:.2f} cpu_ratio_vs_tcp_2hosts_plain_tcp_bridge={p2['cpu_k']/tcp[2][1]:.2f} "
      f"ten_gbit_steps_per_s={ten_gbit:.0f} "
      f"steps_per_s_2hosts_plain_tcp_bridge={p2['rate']:.0f} ratio_vs_tcp_2hosts_plain_tcp_bridge={p2['bytes']/tcp[2][0]:.2f} "
      f"lost_secure_1host={s1['lost']:.0f} lost_secure_2hosts={s2['lost']:.0f} lost_tcp_1host={phase[(1, 'tcp')]['lost']:.0f} "
      f"lost_tcp_2hosts={p2['lost']:.0f} latency_p50_ms_secure_2hosts={s2['p50']:.1f} latency_p99_ms_secure_2hosts={s2['p99']:.1f} "
      f"steps_per_s_1host_quic={q1['rate']:.0f} steps_per_s_2hosts_quic={q2['rate']:.0f} "
      f"ratio_vs_tcp_1host_quic={q1['bytes']/tcp[1][0]:.2f} ratio_vs_tcp_2hosts_quic={q2['bytes']/tcp[2][0]:.2f} "
      f"lost_quic_1host={q1['lost']:.0f} lost_quic_2hosts={q2['lost']:.0f} "
      f"paced_latency_p50_ms_1host={paced[(1, 'tls')]['p50']:.1f} paced_latency_p99_ms_1host={paced[(1, 'tls')]['p99']:.1f} "
      f"paced_latency_p50_ms_2hosts={paced[(2, 'tls')]['p50']:.1f} paced_latency_p99_ms_2hosts={paced[(2, 'tls')]['p99']:.1f} "
      f"paced_lost={sum(paced[k]['lost'] for k in paced):.0f}")
PY
