#!/usr/bin/env python3
"""deploy/tb_export.py RUN_DIR [--once] [--wandb PROJECT] — live TensorBoard metrics of an mmrl run.

Started by the launcher beside the run's processes (run.tensorboard, default on). It tails
the CSVs the processes append to while the run goes and writes every new row as TensorBoard
scalars under RUN_DIR/tb/ with tensorboardX, so that a stock `.venv/bin/tensorboard
--logdir runs` (or tbparse) shows the run live. The x-axis (the event's step) is env
frames (every CSV's `frame` column = agent steps × action repeat), the papers' axis, and
each tag is the CSV column's own name in the run's one namespace (shared/src/metrics.rs):

    metrics.csv  (learner)   train/…, losses/…, perf/… (updates/s, batch waits), replay/…
    progress.csv (launcher)  replay/… (size, samples, waits, rejected, dropped_<reason>),
                             train/update; perf/env_steps_per_s, perf/env_frames_per_s
                             computed from consecutive rows
    episodes.csv (launcher)  train/episode_return, train/episode_length,
                             train/episode_success (training episodes; evaluation rounds
                             are eval.csv's)
    eval.csv     (launcher)  eval/mean_return, eval/success_rate, eval/policy_version

After each new evaluation round it redraws plots/learning_curve.png (deploy/plot_run.py).
Only whole lines are read; how far each CSV was exported is kept in tb/export-state.json,
so a restarted exporter (or a resumed run) continues without writing a point twice.
It polls every second until SIGTERM or SIGINT, then exports what is left and exits 0;
`--once` exports what is there and exits. Its death never stops the run.
`--wandb PROJECT` (the launcher's `run.wandb_project`) also logs every point to Weights &
Biases (`wandb.init(project, dir=RUN_DIR, name=<run id>, resume="allow")`, the same tags,
step = env frames); without the `wandb` package it says so and exports to TensorBoard alone.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

from tensorboardX import SummaryWriter

sys.path.insert(0, str(Path(__file__).resolve().parent))
from plot_run import plot, task_and_repeat  # noqa: E402

SOURCES = ("metrics.csv", "progress.csv", "episodes.csv", "eval.csv")
STATE = "export-state.json"
# Axes and clocks: the step and walltime of a point, not points themselves.
AXES = {"agent_step", "frame", "perf/unix_s", "perf/wall_s"}


def number(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


class Tail:
    """New whole lines of one CSV since the last read (the header is kept)."""

    def __init__(self, path: Path, offset: int, header: list[str] | None):
        self.path, self.offset, self.header = path, offset, header

    def rows(self) -> list[dict[str, str]]:
        try:
            if self.path.stat().st_size < self.offset or not self.same_header():
                self.offset, self.header = 0, None  # rewritten from the start: read it anew
            with self.path.open("rb") as f:
                f.seek(self.offset)
                data = f.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n")
        if end < 0:
            return []
        chunk = data[: end + 1].decode()
        self.offset += end + 1
        lines = list(csv.reader(io.StringIO(chunk)))
        if self.header is None and lines:
            self.header, lines = lines[0], lines[1:]
        return [dict(zip(self.header, line)) for line in lines if len(line) == len(self.header)]


    def same_header(self) -> bool:
        """The file still has the header read before (a resumed run of a newer build
        rewrites an earlier build's file under its own header)."""
        if self.header is None:
            return True
        with self.path.open("rb") as f:
            first = f.readline().decode(errors="replace").rstrip("\n")
        return first == ",".join(self.header)


class Exporter:
    def __init__(self, run: Path):
        self.run = run
        self.tb = run / "tb"
        self.tb.mkdir(parents=True, exist_ok=True)
        _, self.repeat = task_and_repeat(run)  # for the banner; points take each row's frame
        state = {}
        if (self.tb / STATE).is_file():
            state = json.loads((self.tb / STATE).read_text())
        self.tails = {name: Tail(run / name, int(state.get(name, {}).get("offset", 0)), state.get(name, {}).get("header"))
                      for name in SOURCES}
        self.last_progress = state.get("last_progress")  # (wall_s, agent_step, frame) of the previous row
        # A file of its own per exporter start: tensorboardX names files by the second, and
        # a restart within the same second would otherwise overwrite the last one's points.
        self.writer = SummaryWriter(logdir=str(self.tb), flush_secs=5, filename_suffix=f".{os.getpid()}.{time.time_ns()}")
        self.wandb = None

    def with_wandb(self, project: str) -> None:
        """Also log to W&B (optional; a missing package is reported, not fatal)."""
        try:
            import wandb
        except ImportError:
            print("tb_export: --wandb given but the wandb package is not installed "
                  "(.venv/bin/pip install wandb); TensorBoard only", file=sys.stderr, flush=True)
            return
        wandb.init(project=project, dir=str(self.run), name=self.run.name, id=self.run.name, resume="allow")
        wandb.define_metric("*", step_metric="env_frames")
        self.wandb = wandb

    @staticmethod
    def frames(row: dict[str, str]) -> int:
        return int(number(row.get("frame", "")) or 0)

    def scalar(self, tag: str, value: float | None, step: int, walltime: float | None) -> None:
        if value is not None:
            self.writer.add_scalar(tag, value, global_step=step, walltime=walltime)
            if self.wandb is not None:
                self.wandb.log({tag: value, "env_frames": step})

    def columns(self, row: dict[str, str], walltime: float | None) -> None:
        """Every namespaced column of a row, tagged by its name."""
        step = self.frames(row)
        for column, text in row.items():
            if "/" in column and column not in AXES:
                self.scalar(column, number(text), step, walltime)

    def metrics(self, row: dict[str, str]) -> None:
        self.columns(row, number(row.get("perf/unix_s", "")))

    def progress(self, row: dict[str, str]) -> None:
        wall = number(row.get("perf/unix_s", ""))
        self.columns(row, wall)
        now = (number(row.get("perf/wall_s", "")), number(row.get("agent_step", "")), number(row.get("frame", "")))
        if self.last_progress is not None and len(self.last_progress) == 3 and None not in now:
            dt = now[0] - self.last_progress[0]
            steps, frames = now[1] - self.last_progress[1], now[2] - self.last_progress[2]
            if dt > 0 and steps >= 0:
                self.scalar("perf/env_steps_per_s", steps / dt, self.frames(row), wall)
                self.scalar("perf/env_frames_per_s", frames / dt, self.frames(row), wall)
        if None not in now:
            self.last_progress = list(now)

    def episode(self, row: dict[str, str]) -> None:
        if row.get("eval") == "1":
            return
        step = self.frames(row)
        for column in ("return", "length", "success"):
            self.scalar(f"train/episode_{column}", number(row.get(column, "")), step, None)

    def evaluation(self, row: dict[str, str]) -> None:
        self.columns(row, None)

    def export(self) -> int:
        """One pass over every CSV; returns the number of rows exported."""
        handlers = {"metrics.csv": self.metrics, "progress.csv": self.progress,
                    "episodes.csv": self.episode, "eval.csv": self.evaluation}
        exported, evaluated = 0, False
        for name, tail in self.tails.items():
            rows = tail.rows()
            for row in rows:
                handlers[name](row)
            exported += len(rows)
            evaluated |= name == "eval.csv" and bool(rows)
        if exported:
            self.writer.flush()
            self.save_state()
        if evaluated:
            try:
                plot(self.run)
            except Exception as err:  # a failed plot never stops the export
                print(f"tb_export: no learning-curve plot: {err}", file=sys.stderr)
        return exported

    def save_state(self) -> None:
        state = {name: {"offset": t.offset, "header": t.header} for name, t in self.tails.items()}
        state["last_progress"] = self.last_progress
        partial = self.tb / (STATE + ".tmp")
        partial.write_text(json.dumps(state))
        partial.replace(self.tb / STATE)

    def close(self) -> None:
        self.writer.close()
        if self.wandb is not None:
            self.wandb.finish()


def main() -> int:
    args = sys.argv[1:]
    once = "--once" in args
    args = [a for a in args if a != "--once"]
    project = None
    if "--wandb" in args:
        at = args.index("--wandb")
        if at + 1 >= len(args):
            print("tb_export: --wandb needs a project name", file=sys.stderr)
            return 2
        project = args[at + 1]
        del args[at:at + 2]
    if len(args) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    run = Path(args[0])
    if not (run / "config.toml").is_file():
        print(f"tb_export: {run} is not a run directory (no config.toml)", file=sys.stderr)
        return 2
    exporter = Exporter(run)
    if project:
        exporter.with_wandb(project)
    stop = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(True))
    print(f"tb_export: writing {exporter.tb} (x-axis: env frames = agent steps × {exporter.repeat})", flush=True)
    while True:
        exporter.export()
        if once or stop or not run.is_dir():  # the run folder removed: nothing to follow
            break
        time.sleep(1.0)
    if run.is_dir():
        exporter.export()
    exporter.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
