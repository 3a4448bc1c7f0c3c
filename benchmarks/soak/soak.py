"""Soak benchmark driver (issue 9): one real run of the launcher (`mmrl`, tiny test config,
2 actors) for DURATION seconds with a random fault every 30-60 s, injected for real into
its processes and files:

  actor_kill       SIGKILL of a random actor
  actor_stop       SIGSTOP of a random actor (the launcher's hang deadline must kill it)
  learner_kill     SIGKILL of the learner (resume from its newest checkpoint)
  replay_kill      SIGKILL of the replay server (restore from its newest checkpoint)
  replay_torn      the newest replay checkpoint file truncated, then SIGKILL of the replay
                   (the restore must skip it and use the one before)
  learner_torn     bytes flipped in the learner's latest checkpoint, then SIGKILL of the
                   learner (the resume must refuse it and use the previous one)

Recovery time (from the injection): actor = until the restarted actor's first published
step (its `actor/first_step` log line), split into the launcher's part (exit or hang
detected, backoff, spawn) and the process's (start-up to the first step; to the first
weights); learner = until the replay serves
samples again after the restart; replay = until the restarted replay stores new steps and
serves samples (actors and learner reconnected). A fault is survived when it recovers
within 90 s and the run goes on. Steps lost: for replay restarts, the inserts counter seen
last before the kill minus the one the restored replay reports (the steps after its last
checkpoint; a lower bound, stats are 1 s apart). At the end: the launcher is stopped with
SIGTERM, `mmrl-replay --verify` checks every stored window of the final checkpoint, and the
run's files under /dev/shm and /tmp/iceoryx2 are counted (must be 0).

Only the Python standard library; prints a table and a final `RESULT soak ...` line.
"""

import argparse
import csv
import datetime
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FAULTS = ["actor_kill", "actor_stop", "learner_kill", "replay_kill", "replay_torn", "learner_torn"]
KIND = {
    "actor_kill": "actor",
    "actor_stop": "actor",
    "learner_kill": "learner",
    "learner_torn": "learner",
    "replay_kill": "replay",
    "replay_torn": "replay",
}
RECOVERY_LIMIT_S = 90.0


def run_prefix(run_id: str) -> str:
    """The iceoryx2 file prefix of a run (shared/src/ipc.rs run_prefix: FNV-1a 64, low 32 bits)."""
    h = 0xCBF29CE484222325
    for b in run_id.encode():
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"mmrl_{h & 0xFFFFFFFF:08x}_"


def run_files(run_id: str):
    prefix = run_prefix(run_id)
    found = []
    for top in ["/dev/shm", "/tmp/iceoryx2"]:
        for dirpath, _dirs, files in os.walk(top):
            found += [os.path.join(dirpath, f) for f in files if f.startswith(prefix)]
    return found


def children(parent: int):
    """(pid, argv) of the live children of `parent`."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            rest = stat[stat.rindex(")") + 2 :].split()
            if int(rest[1]) != parent or rest[0] in "ZX":
                continue
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
            out.append((int(entry), [a.decode(errors="replace") for a in argv]))
        except (OSError, ValueError, IndexError):
            continue
    return out


def find(parent: int, kind: str, index=None):
    for pid, argv in children(parent):
        name = os.path.basename(argv[0]) if argv else ""
        if kind == "actor" and name == "mmrl-actor" and "--index" in argv:
            if index is None or argv[argv.index("--index") + 1] == str(index):
                return pid
        if kind == "learner" and name == "mmrl-learner":
            return pid
        if kind == "replay" and name == "mmrl-replay":
            return pid
    return None


ANSI = re.compile(r"\x1b\[[0-9;]*m")


def log_time(line: str):
    """The Unix time of a tracing log line (`2026-12-13T04:58:19.463045Z ...`)."""
    try:
        stamp = line.split()[0].rstrip("Z")
        return datetime.datetime.fromisoformat(stamp).replace(tzinfo=datetime.timezone.utc).timestamp()
    except (IndexError, ValueError):
        return None


def read_csv(path: Path):
    """The complete rows of a CSV file being appended to (a half-written last row is left out)."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError:
        return []
    return [r for r in rows if None not in r.values() and all(v != "" for v in r.values())]


class Soak:
    def __init__(self, args):
        self.args = args
        self.run_id = f"soak-{int(time.time())}-{os.getpid()}"
        self.runs = Path(args.runs).resolve()
        self.dir = self.runs / self.run_id
        self.bin = ROOT / "target" / args.profile
        self.stdout_path = self.runs / f"{self.run_id}.launcher.out"
        self.events = []

    def start(self):
        self.runs.mkdir(parents=True, exist_ok=True)
        sets = [
            f'run.dir="{self.runs}"',
            f'run.id="{self.run_id}"',
            f"run.actors={self.args.actors}",
            "run.evaluators=0",
            f"run.max_seconds={self.args.duration + 600}",
            "run.max_env_steps=1000000000",
            "run.actor_max_restarts=1000",
            'run.on_learner_crash="restart"',
            'run.on_replay_crash="restart"',
            f"run.hang_timeout_s={self.args.hang_timeout_s}",
            "run.shutdown_grace_s=30",
            "replay.checkpoint.period_s=5.0",
            "learner.run.max_updates=1000000000",
            "learner.run.checkpoint_every=50",
            "learner.run.sample_timeout_ms=5000",
        ]
        cmd = [str(self.bin / "mmrl"), str(ROOT / "deploy/configs/test.toml")]
        for s in sets:
            cmd += ["--set", s]
        self.stdout = open(self.stdout_path, "w")
        self.launcher = subprocess.Popen(cmd, stdout=self.stdout, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.t_start = time.time()

    def launcher_lines(self):
        try:
            return self.stdout_path.read_text().splitlines()
        except OSError:
            return []

    def progress(self):
        return read_csv(self.dir / "progress.csv")

    def wait(self, what, predicate, timeout):
        deadline = time.time() + timeout
        while time.time() < deadline:
            if self.launcher.poll() is not None:
                raise RuntimeError(f"the launcher exited ({self.launcher.returncode}) while waiting for {what}")
            value = predicate()
            if value:
                return value
            time.sleep(0.2)
        return None

    def last_row(self):
        rows = self.progress()
        return rows[-1] if rows else None

    def inject(self, fault):
        kind = KIND[fault]
        parent = self.launcher.pid
        index = random.randrange(self.args.actors) if kind == "actor" else None
        pid = find(parent, kind, index)
        if pid is None:
            return {"fault": fault, "kind": kind, "survived": False, "why": "process not found"}
        before = self.last_row()
        restarts_before = sum(1 for l in self.launcher_lines() if l.startswith(f"mmrl: restarted {kind}") and (index is None or f"{kind}-{index} " in l))
        detail = ""
        if fault == "replay_torn":
            files = sorted((self.dir / "replay").glob("ckpt-*.ckpt"))
            if files:
                newest = files[-1]
                size = newest.stat().st_size
                os.truncate(newest, max(0, size - 1000))
                detail = f"truncated {newest.name}"
        if fault == "learner_torn":
            tensors = self.dir / "checkpoints" / "latest" / "agent.safetensors"
            try:
                data = bytearray(tensors.read_bytes())
                data[len(data) // 2] ^= 0xFF
                tensors.write_bytes(bytes(data))
                detail = "flipped a byte of latest/agent.safetensors"
            except OSError as e:
                detail = f"no learner checkpoint yet ({e})"
        t0 = time.time()
        os.kill(pid, signal.SIGSTOP if fault == "actor_stop" else signal.SIGKILL)
        name = f"{kind}-{index}" if kind == "actor" else kind

        def restarted():
            lines = [l for l in self.launcher_lines() if l.startswith(f"mmrl: restarted {name} ")]
            return len(lines) > restarts_before and time.time()

        t_restart = self.wait(f"{name} restart", restarted, RECOVERY_LIMIT_S)
        event = {"fault": fault, "kind": kind, "process": name, "t": t0 - self.t_start, "detail": detail}
        if not t_restart:
            event.update(survived=False, why="not restarted")
            return event
        if kind == "actor":
            log = self.dir / "logs" / f"{name}.log"

            def first_line(marker):
                """(stamp, since_start_s) of the first log line with `marker` after the fault."""
                try:
                    text = ANSI.sub("", log.read_text(errors="replace"))
                except OSError:
                    return None
                for line in text.splitlines():
                    if marker not in line:
                        continue
                    stamp = log_time(line)
                    if stamp and stamp > t0:
                        age = re.search(r"since_start_s=([0-9.]+)", line)
                        return stamp, float(age.group(1)) if age else None
                return None

            # The restarted actor's first published step (`actor/first_step`, logged with
            # the process's age, so the start splits into launcher and process parts).
            first = self.wait(f"{name} first step", lambda: first_line("actor/first_step"), RECOVERY_LIMIT_S)
            t_ok = first and first[0]
            if first:
                restart = [l for l in self.launcher_lines() if l.startswith(f"mmrl: restarted {name} ")][-1]
                backoff = re.search(r"backoff ([0-9.]+) s", restart)
                if first[1] is not None:
                    event["spawn_s"] = first[0] - first[1] - t0
                    event["start_s"] = first[1]
                if backoff:
                    event["backoff_s"] = float(backoff.group(1))
                # The newest weights reach a restarted actor at the learner's next update.
                weights = self.wait(f"{name} first weights", lambda: first_line("loaded policy weights"), 30)
                if weights and weights[1] is not None:
                    event["weights_s"] = weights[1]
        else:
            def first_after():
                rows = [r for r in self.progress() if float(r["perf/unix_s"]) > t_restart]
                return rows
            def recovered():
                rows = first_after()
                if len(rows) < 2:
                    return None
                base = rows[0]
                for r in rows[1:]:
                    samples_up = int(r["replay/samples"]) > int(base["replay/samples"])
                    steps_up = int(r["agent_step"]) > int(base["agent_step"])
                    if samples_up and (kind == "learner" or steps_up):
                        return float(r["perf/unix_s"])
                return None
            t_ok = self.wait(f"{name} recovered", recovered, RECOVERY_LIMIT_S)
            if kind == "replay" and t_ok and before:
                rows = first_after()
                if rows:
                    event["steps_lost"] = max(0, int(before["agent_step"]) - int(rows[0]["agent_step"]))
        if not t_ok:
            event.update(survived=False, why="no progress after the restart")
            return event
        event.update(survived=True, recovery_s=t_ok - t0)
        return event

    def stop(self):
        self.launcher.send_signal(signal.SIGTERM)
        try:
            rc = self.launcher.wait(timeout=120)
        except subprocess.TimeoutExpired:
            self.launcher.kill()
            rc = self.launcher.wait()
        self.stdout.close()
        return rc


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=600.0, help="seconds of faults (default 600)")
    parser.add_argument("--min-gap", type=float, default=30.0, help="shortest gap between faults, s")
    parser.add_argument("--max-gap", type=float, default=60.0, help="longest gap between faults, s")
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--hang-timeout-s", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=int(time.time()))
    parser.add_argument("--runs", default=str(ROOT / "target" / "soak-runs"))
    parser.add_argument("--profile", default="debug")
    parser.add_argument(
        "--faults",
        default=",".join(FAULTS),
        help=f"comma-separated faults to draw from (default all: {','.join(FAULTS)})",
    )
    args = parser.parse_args()
    faults = [f for f in args.faults.split(",") if f]
    unknown = [f for f in faults if f not in FAULTS]
    if unknown or not faults:
        sys.exit(f"soak: unknown or no faults {unknown}; choose from {','.join(FAULTS)}")
    random.seed(args.seed)

    soak = Soak(args)
    soak.start()
    print(f"soak: run {soak.run_id} in {soak.dir}, {args.duration:.0f} s, faults every {args.min_gap:.0f}-{args.max_gap:.0f} s, seed {args.seed}", flush=True)
    ok = soak.wait("the first learner updates", lambda: (r := soak.last_row()) and int(r["train/update"]) >= 20, 180)
    if not ok:
        soak.stop()
        sys.exit("soak: the run did not start")
    t_faults = time.time()
    while True:
        gap = random.uniform(args.min_gap, args.max_gap)
        if time.time() + gap > t_faults + args.duration:
            break
        time.sleep(gap)
        fault = random.choice(faults)
        try:
            event = soak.inject(fault)
        except RuntimeError as e:
            event = {"fault": fault, "kind": KIND[fault], "survived": False, "why": str(e)}
        soak.events.append(event)
        rec = f"{event['recovery_s']:.1f} s" if "recovery_s" in event else event.get("why", "-")
        extra = f", steps lost {event['steps_lost']}" if "steps_lost" in event else ""
        print(f"soak: t={event.get('t', 0):6.0f} s  {fault:13s} {event.get('process', ''):8s} recovered: {rec}{extra} {event.get('detail', '')}", flush=True)
        if soak.launcher.poll() is not None:
            break
    time.sleep(max(0.0, t_faults + args.duration - time.time()))
    final = soak.last_row() or {}
    rc = soak.stop()
    lines = soak.launcher_lines()

    verify = subprocess.run(
        [str(soak.bin / "mmrl-replay"), "--verify", "--run-id", "soak-verify", "--spec", str(soak.dir / "spec.toml"), "--config", str(soak.dir / "replay.toml")],
        capture_output=True,
        text=True,
        env={**os.environ, "NO_COLOR": "1"},
    )
    verify_line = next((l for l in verify.stdout.splitlines() if l.startswith("replay consistency")), verify.stderr.strip().splitlines()[-1:] or ["(no output)"])
    verify_line = verify_line if isinstance(verify_line, str) else verify_line[0]
    consistent = verify.returncode == 0 and " 0 problems" in verify_line
    leaked = run_files(soak.run_id)

    events = soak.events
    survived = sum(1 for e in events if e.get("survived"))
    print()
    print("| fault | injected | survived | recovery p50 s | recovery max s |")
    print("|---|---:|---:|---:|---:|")
    for fault in FAULTS:
        es = [e for e in events if e["fault"] == fault]
        rs = [e["recovery_s"] for e in es if "recovery_s" in e]
        p50 = f"{statistics.median(rs):.1f}" if rs else "-"
        mx = f"{max(rs):.1f}" if rs else "-"
        print(f"| {fault} | {len(es)} | {sum(1 for e in es if e.get('survived'))} | {p50} | {mx} |")
    print()
    print("| process kind | faults | recovery p50 s | recovery max s |")
    print("|---|---:|---:|---:|")
    per_kind = {}
    for kind in ["actor", "learner", "replay"]:
        rs = [e["recovery_s"] for e in events if e["kind"] == kind and "recovery_s" in e]
        per_kind[kind] = rs
        p50 = f"{statistics.median(rs):.1f}" if rs else "-"
        mx = f"{max(rs):.1f}" if rs else "-"
        print(f"| {kind} | {sum(1 for e in events if e['kind'] == kind)} | {p50} | {mx} |")
    print()
    print("Actor recovery, split (seconds from the fault): detected + backoff = until the new process")
    print("was spawned (the hang deadline included for actor_stop); start = process start to its first")
    print("published step; weights = process start to its first weights.")
    print()
    print("| fault | process | recovery | spawned at | of it backoff | start | first weights |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for e in events:
        if e["kind"] != "actor" or "recovery_s" not in e:
            continue
        cell = lambda key: f"{e[key]:.2f}" if key in e else "-"
        print(f"| {e['fault']} | {e['process']} | {e['recovery_s']:.2f} | {cell('spawn_s')} | {cell('backoff_s')} | {cell('start_s')} | {cell('weights_s')} |")
    steps_lost = sum(e.get("steps_lost", 0) for e in events)
    hung = [l for l in lines if "killing it as hung" in l]
    print()
    print(f"env steps {final.get('agent_step', '?')}, learner updates {final.get('train/update', '?')}, launcher exit {rc}")
    print(f"hang kills by the launcher: {len(hung)} (actor_stop faults: {sum(1 for e in events if e['fault'] == 'actor_stop')})")
    print(f"steps lost by replay restarts (not yet checkpointed): {steps_lost}")
    print(f"replay check: {verify_line}")
    print(f"leaked shared-memory files: {len(leaked)} {leaked[:5]}")

    def fmt(rs, f):
        return f"{f(rs):.1f}" if rs else "nan"

    result = (
        f"RESULT soak duration_s={args.duration:.0f} faults={len(events)} survived={survived} "
        f"steps_lost={steps_lost} "
        + " ".join(f"{k}_recovery_p50_s={fmt(v, statistics.median)} {k}_recovery_max_s={fmt(v, max)}" for k, v in per_kind.items())
        + f" replay_consistent={'yes' if consistent else 'no'} leaked_shm_files={len(leaked)} launcher_exit={rc}"
    )
    print(result)
    ok = survived == len(events) and consistent and not leaked and rc == 0
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
