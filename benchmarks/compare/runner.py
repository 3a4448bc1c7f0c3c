"""Runs a comparison plan (benchmarks/compare/plan.py) through the real launcher
target/release/mmrl, one run or two at a time: every (task, agent, seed) with the plan's
budget in env frames. A run that finished (launcher exit 0, its agent steps reached, a
trained policy evaluated) gets the marker done.json and is skipped from then on; a run
found without one (stopped, crashed, cut short by its wall-time cap, its machine stopped)
is continued with the launcher's whole-run resume (`mmrl --resume <run dir>`: the
learner's and the replay's newest checkpoints, every CSV appended to) when its folder was
started for the same run of the plan (compare-run.json); otherwise it is removed and
started again. So a stopped suite resumes where it stopped, a long run across several
sittings. Each run is tried at most once per invocation. One runner per plan at a time (a
lock file).

Usage: runner.py PLAN [--out DIR] [--parallel N] [--dry-run]
Env: COMPARE_PARALLEL (1 or 2) overrides the plan's `parallel`.
Writes OUT/runs/<id>/ (full run directories) and OUT/logs/<id>.out (the launcher's output;
a failed attempt's is kept as <id>.attempt-<time>.out). Exit 0 when every planned run is
done, 3 when some are not (they run again next time), 130 on SIGINT/SIGTERM.
"""
from __future__ import annotations

import argparse
import csv
import fcntl
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import plan as plan_mod  # noqa: E402

# COMPARE_LAUNCHER: another launcher binary (the tests use a stand-in).
LAUNCHER = Path(os.environ.get("COMPARE_LAUNCHER") or plan_mod.ROOT / "target" / "release" / "mmrl")
SHOWN = re.compile(r"^(\[|final|random|mmrl: stopping|mmrl: resuming)")
STARTED = "compare-run.json"  # the run of the plan a folder was started for


def agent_steps_reached(run_dir: Path) -> int:
    """The agent steps a run's launcher reported at its end (summary.txt), 0 if none."""
    try:
        match = re.search(r"^env steps (\d+)", (run_dir / "summary.txt").read_text(), re.M)
    except OSError:
        return 0
    return int(match.group(1)) if match else 0


def trained_evaluations(run_dir: Path) -> int:
    """Rows of eval.csv after the random policy's round (policy version > 0)."""
    try:
        with (run_dir / "eval.csv").open() as f:
            return sum(1 for row in csv.DictReader(f) if row["eval/policy_version"] != "0")
    except (OSError, KeyError):
        return 0


def finish(run: plan_mod.RunSpec, code: int, started: float) -> tuple[bool, str]:
    """Writes the marker if the run completed its budget cleanly; (done, why)."""
    steps = agent_steps_reached(run.dir)
    if code != 0:
        return False, f"launcher exit {code}"
    if steps < run.agent_steps:
        return False, f"stopped at {steps} of {run.agent_steps} agent steps (see {run.dir / 'summary.txt'})"
    if not trained_evaluations(run.dir):
        return False, "no evaluation of trained weights in eval.csv"
    marker = dict(run.identity(), agent_steps_reached=steps, wall_s=round(time.time() - started, 1),
                  finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"), config_sha256=config_sha256(run))
    tmp = run.dir / (plan_mod.MARKER + ".tmp")
    tmp.write_text(json.dumps(marker, indent=1) + "\n")
    tmp.replace(run.dir / plan_mod.MARKER)
    archive(run)
    return True, f"{steps} agent steps = {steps * run.agent.action_repeat} frames in {marker['wall_s']:.0f} s"


def archive(run: plan_mod.RunSpec) -> None:
    """Copies a finished run's compact results into the plan's archive (the marker last, so
    an archive folder with a marker is whole): `ARCHIVED` files whole, and the header and
    last row of each `TAILED` file."""
    folder = run.archived
    folder.mkdir(parents=True, exist_ok=True)
    for name in plan_mod.ARCHIVED:
        if name != plan_mod.MARKER and (run.dir / name).is_file():
            shutil.copyfile(run.dir / name, folder / name)
    for name in plan_mod.TAILED:
        if (run.dir / name).is_file():
            lines = (run.dir / name).read_text().splitlines()
            (folder / name).write_text("\n".join(lines[:1] + lines[-1:][: len(lines) - 1]) + "\n")
    shutil.copyfile(run.dir / plan_mod.MARKER, folder / plan_mod.MARKER)


def resumable(run: plan_mod.RunSpec) -> bool:
    """Whether an unfinished run's folder holds a launch of this very run of the plan."""
    try:
        started = json.loads((run.dir / STARTED).read_text())
    except (OSError, ValueError):
        return False
    return started == run.identity() and (run.dir / "config.toml").is_file()


def config_sha256(run: plan_mod.RunSpec) -> str:
    return hashlib.sha256((plan_mod.ROOT / run.agent.config).read_bytes()).hexdigest()


def check_marker(run: plan_mod.RunSpec) -> None:
    """A finished run must be the run the plan asks for now (same config file, budget,
    overrides); a config file edited since is only warned about."""
    marker = json.loads((run.results() / plan_mod.MARKER).read_text())
    want = run.identity()
    diff = [k for k in want if marker.get(k) != want[k]]
    if diff:
        raise SystemExit(f"runner: {run.results()} finished with other settings ({', '.join(diff)} differ from the plan): "
                         "give the changed plan another name, or remove that run directory to run it again")
    if marker.get("config_sha256") != config_sha256(run):
        print(f"runner: warning: {run.id} ran an earlier version of {run.agent.config} "
              "(its resolved config is in its config.toml)", file=sys.stderr)


class Suite:
    def __init__(self, plan: plan_mod.Plan, parallel: int):
        self.plan, self.parallel = plan, parallel
        self.logs = plan.out / "logs"
        self.children: dict[int, subprocess.Popen] = {}
        self.lock = threading.Lock()
        self.stopping = False

    def launch(self, run: plan_mod.RunSpec) -> tuple[bool, str]:
        log = self.logs / f"{run.id}.out"
        if log.exists():
            log.replace(self.logs / f"{run.id}.attempt-{int(log.stat().st_mtime)}.out")
        if resumable(run):
            cmd = [str(LAUNCHER), "--resume", str(run.dir), "--set", f"run.max_env_steps={run.agent_steps}",
                   "--set", f"run.max_seconds={run.plan.max_seconds}"]
        else:
            if run.dir.exists():
                shutil.rmtree(run.dir)
            run.dir.mkdir(parents=True)
            (run.dir / STARTED).write_text(json.dumps(run.identity(), indent=1) + "\n")
            cmd = run.command(LAUNCHER)
        started = time.time()
        with log.open("w") as out:
            out.write("$ " + " ".join(cmd) + "\n")
            out.flush()
            child = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=plan_mod.ROOT)
            with self.lock:
                self.children[child.pid] = child
            for line in child.stdout:
                out.write(line)
                if SHOWN.match(line):
                    print(f"  {run.id}: {line.rstrip()}", flush=True)
            code = child.wait()
            with self.lock:
                del self.children[child.pid]
        return finish(run, code, started)

    def stop(self, signum, _frame):
        """SIGINT/SIGTERM: no new run; the running launchers stop cleanly (their runs are
        not finished, so they run again next time)."""
        self.stopping = True
        with self.lock:
            for child in self.children.values():
                if signum == signal.SIGTERM:  # SIGINT from a terminal reaches them already
                    child.send_signal(signal.SIGTERM)

    def run(self, todo: list[plan_mod.RunSpec]) -> list[tuple[plan_mod.RunSpec, bool, str]]:
        results, queue = [], list(todo)
        threads: list[threading.Thread] = []

        def worker():
            while True:
                with self.lock:
                    if self.stopping or not queue:
                        return
                    run = queue.pop(0)
                print(f"== start {run.id}: {run.task.name}, {run.agent.label}, seed {run.seed}, "
                      f"{run.agent_steps} agent steps × repeat {run.agent.action_repeat}", flush=True)
                try:
                    done, why = self.launch(run)
                except OSError as err:
                    done, why = False, f"could not start: {err}"
                print(f"== {'done' if done else 'NOT DONE'} {run.id}: {why}", flush=True)
                with self.lock:
                    results.append((run, done, why))

        for _ in range(self.parallel):
            threads.append(threading.Thread(target=worker))
            threads[-1].start()
            time.sleep(1.0)  # the second launcher starts a moment later (its binaries' page cache)
        for thread in threads:
            while thread.is_alive():
                thread.join(timeout=0.5)
        return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("plan")
    parser.add_argument("--out", help="results folder (default runs/compare-<plan name>)")
    parser.add_argument("--parallel", type=int, help="runs at a time (1 or 2)")
    parser.add_argument("--dry-run", action="store_true", help="print the launcher commands, run nothing")
    parser.add_argument("--agent", action="append", default=[],
                        help="run only this agent's runs (repeatable; default every agent of the plan): "
                             "the cheap cells first when a session's time is short")
    args = parser.parse_args()
    plan = plan_mod.load(args.plan, args.out)
    parallel = args.parallel or int(os.environ.get("COMPARE_PARALLEL") or plan.parallel)
    if parallel not in (1, 2):
        print("runner: parallel must be 1 or 2", file=sys.stderr)
        return 2
    runs = plan.runs()
    done = [r for r in runs if r.done()]
    for r in done:
        check_marker(r)
        # A run finished before the archive existed, or whose archive was lost.
        if not (r.archived / plan_mod.MARKER).is_file():
            archive(r)
    names = {a.name for a in plan.agents}
    unknown = sorted(set(args.agent) - names)
    if unknown:
        print(f"runner: --agent {', '.join(unknown)}: not an agent of the plan ({', '.join(sorted(names))})",
              file=sys.stderr)
        return 2
    todo = [r for r in runs if not r.done() and (not args.agent or r.agent.name in args.agent)]
    print(f"plan {plan.name}: {len(plan.tasks)} task(s) × {len(plan.agents)} agent(s) × {len(plan.seeds)} seed(s) "
          f"= {len(runs)} runs of {plan.frames} frames; {len(done)} done, {len(todo)} to run, {parallel} at a time; "
          f"results in {plan.out}")
    for agent in plan.agents:
        source = "the plan" if agent.repeat_from_plan else "its config"
        print(f"  {agent.name}: {agent.config}, action repeat {agent.action_repeat} (from {source}), "
              f"{-(-plan.frames // agent.action_repeat)} agent steps a run")
    if args.dry_run:
        for r in todo:
            print(" ".join(r.command(LAUNCHER)))
        return 0
    if not todo:
        return 0
    if not os.access(LAUNCHER, os.X_OK):
        print(f"runner: {LAUNCHER} not found: build it (cargo build --release -p mmrl-deploy -p mmrl-actor "
              "-p mmrl-learner -p mmrl-replay)", file=sys.stderr)
        return 2
    plan.out.mkdir(parents=True, exist_ok=True)
    (plan.out / "logs").mkdir(exist_ok=True)
    plan.runs_dir.mkdir(exist_ok=True)
    lock = (plan.out / ".runner.lock").open("w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print(f"runner: another runner holds {plan.out / '.runner.lock'}", file=sys.stderr)
        return 2
    shutil.copyfile(plan.path, plan.out / "plan.toml")
    suite = Suite(plan, parallel)
    signal.signal(signal.SIGINT, suite.stop)
    signal.signal(signal.SIGTERM, suite.stop)
    results = suite.run(todo)
    missing = len(runs) - sum(1 for r in runs if r.done())
    print(f"runner: {sum(1 for _, ok, _ in results if ok)} of {len(results)} attempted run(s) finished; "
          f"{len(runs) - missing} of {len(runs)} planned runs done")
    if suite.stopping:
        return 130
    return 0 if missing == 0 else 3


if __name__ == "__main__":
    sys.exit(main())
