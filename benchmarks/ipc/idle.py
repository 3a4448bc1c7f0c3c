#!/usr/bin/env python3
"""benchmarks/ipc/idle.py: the CPU that mmrl's real processes burn while they wait.

It starts the real replay server and the real learner of one run, from the resolved
configs of a finished test-mode run, and gives them nothing to do:

1. the replay server alone: no actor, no learner;
2. the replay server and a learner whose sample requests the replay holds (the table
   stays below `min_size_to_sample`, since no actor publishes).

For each phase it prints each process's CPU time over the window as a share of one
core (utime + stime from /proc/<pid>/stat), and the process's voluntary context
switches per second (its wake-ups). Usage:

    benchmarks/ipc/idle.py RUN_DIR [--window S] [--bin DIR] [--label NAME]

RUN_DIR is a run directory with `spec.toml`, `replay.toml` and `learner.toml` (any
`deploy/run.sh --test` run leaves one); `--bin` is where `mmrl-replay` and
`mmrl-learner` are (default `target/release`). Run it against two builds in one session
to compare them: it prints one `RESULT` line a phase and process.
"""

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid):
    """utime + stime of `pid`, in seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def wakeups(pid):
    """Voluntary context switches of every thread of `pid`."""
    total = 0
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/status") as f:
                for line in f:
                    if line.startswith("voluntary_ctxt_switches"):
                        total += int(line.split()[1])
        except FileNotFoundError:
            pass
    return total


def measure(processes, window):
    """{name: (cpu share of one core, wake-ups per s)} over `window` seconds."""
    before = {n: (cpu_seconds(p.pid), wakeups(p.pid)) for n, p in processes.items()}
    start = time.monotonic()
    time.sleep(window)
    elapsed = time.monotonic() - start
    out = {}
    for name, proc in processes.items():
        if proc.poll() is not None:
            sys.exit(f"{name} exited during the window (code {proc.returncode})")
        cpu, wake = cpu_seconds(proc.pid), wakeups(proc.pid)
        out[name] = ((cpu - before[name][0]) / elapsed, (wake - before[name][1]) / elapsed)
    return out


def wait_for_log(path, pattern, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if os.path.exists(path) and re.search(pattern, open(path).read()):
            return
        time.sleep(0.2)
    sys.exit(f"{path}: no line matching {pattern!r} within {timeout} s")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir")
    parser.add_argument("--window", type=float, default=5.0)
    parser.add_argument("--bin", default="target/release")
    parser.add_argument("--label", default="this build")
    args = parser.parse_args()

    work = tempfile.mkdtemp(prefix="mmrl-idle-")
    run_id = f"idle-{os.getpid()}"
    spec = os.path.join(args.run_dir, "spec.toml")
    replay_config = os.path.join(work, "replay.toml")
    text = open(os.path.join(args.run_dir, "replay.toml")).read()
    capacity = int(re.search(r"^capacity = (\d+)", text, re.M).group(1))
    text = re.sub(r'^dir = ".*"', f'dir = "{work}/replay"', text, flags=re.M)
    text = re.sub(r"^restore = .*", "restore = false", text, flags=re.M)
    # Never reached without actors: the learner's requests are held (and time out).
    text = re.sub(r"^min_size_to_sample = .*", f"min_size_to_sample = {capacity}", text, flags=re.M)
    open(replay_config, "w").write(text)
    common = ["--run-id", run_id, "--actors", "1", "--evaluators", "1"]
    processes = {}
    logs = []
    try:
        log = open(os.path.join(work, "replay.log"), "w")
        logs.append(log)
        processes["replay"] = subprocess.Popen(
            [os.path.join(args.bin, "mmrl-replay"), "--spec", spec, "--config", replay_config]
            + common,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        wait_for_log(log.name, "replay server serving", 60)
        time.sleep(1.0)
        results = [("replay alone", measure(processes, args.window))]

        log = open(os.path.join(work, "learner.log"), "w")
        logs.append(log)
        processes["learner"] = subprocess.Popen(
            [
                os.path.join(args.bin, "mmrl-learner"),
                "--config",
                os.path.join(args.run_dir, "learner.toml"),
                "--run-dir",
                work,
                "--spec",
                spec,
            ]
            + common,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        wait_for_log(log.name, "learner starting", 120)
        time.sleep(3.0)
        results.append(("learner held by the replay", measure(processes, args.window)))
    finally:
        for proc in processes.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in processes.values():
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
        for log in logs:
            log.close()
    print(f"idle CPU of the real processes ({args.label}), window {args.window} s:")
    print(f"  {'phase':28} {'process':8} {'cpu % of a core':>16} {'wake-ups/s':>11}")
    for phase, figures in results:
        for name, (cpu, wake) in figures.items():
            print(f"  {phase:28} {name:8} {100 * cpu:16.2f} {wake:11.0f}")
            print(
                f"RESULT idle label={args.label!r} phase={phase!r} process={name} "
                f"cpu_pct={100 * cpu:.2f} wakeups_per_s={wake:.0f}"
            )
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
