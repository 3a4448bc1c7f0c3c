#!/usr/bin/env python3
"""deploy/tb_export.py RUN_DIR [--once] [--wandb PROJECT] — live TensorBoard metrics of an mmrl run.

Started by the launcher beside the run's processes (run.tensorboard, default on). It tails
the CSVs the processes append to while the run goes and writes every new row as TensorBoard
scalars under RUN_DIR/tb/ with tensorboardX, so that a stock `.venv/bin/tensorboard
--logdir runs` (or tbparse) shows the run live. The x-axis (the event's step) is env
frames = agent steps × action repeat (config.toml), the papers' axis.

    metrics.csv  (learner)   train/<loss or figure>; learner/updates_per_s, batch_wait_s,
                             batch_wait_share, policy_version, update; replay/<counter>
    progress.csv (replay)    replay/size, samples, insert_waits, sample_waits, rejected,
                             dropped_<reason>; actor/env_steps_per_s, actor/env_frames_per_s
    episodes.csv (actors)    actor/episode_return, actor/episode_length, actor/episode_success
                             (training episodes; evaluation episodes are in eval/)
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
LEARNER_COLUMNS = {"update", "updates_per_s", "batch_wait_s", "batch_wait_share", "policy_version"}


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
            if self.path.stat().st_size < self.offset:  # rewritten from the start: read it anew
                self.offset, self.header = 0, None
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


class Exporter:
    def __init__(self, run: Path):
        self.run = run
        self.tb = run / "tb"
        self.tb.mkdir(parents=True, exist_ok=True)
        _, self.repeat = task_and_repeat(run)
        state = {}
        if (self.tb / STATE).is_file():
            state = json.loads((self.tb / STATE).read_text())
        self.tails = {name: Tail(run / name, int(state.get(name, {}).get("offset", 0)), state.get(name, {}).get("header"))
                      for name in SOURCES}
        self.last_progress = state.get("last_progress")  # (wall_s, env_steps) of the previous row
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

    def frames(self, row: dict[str, str]) -> int:
        steps = number(row.get("env_steps", ""))
        return int(steps or 0) * self.repeat

    def scalar(self, tag: str, value: float | None, step: int, walltime: float | None) -> None:
        if value is not None:
            self.writer.add_scalar(tag, value, global_step=step, walltime=walltime)
            if self.wandb is not None:
                self.wandb.log({tag: value, "env_frames": step})

    def metrics(self, row: dict[str, str]) -> None:
        step, wall = self.frames(row), number(row.get("unix_s", ""))
        for column, text in row.items():
            if column in ("env_steps", "unix_s"):
                continue
            if column in LEARNER_COLUMNS:
                tag = f"learner/{column}"
            elif column.startswith("replay_"):
                tag = f"replay/{column.removeprefix('replay_')}"
            else:
                tag = f"train/{column}"
            self.scalar(tag, number(text), step, wall)

    def progress(self, row: dict[str, str]) -> None:
        step, wall = self.frames(row), number(row.get("unix_s", ""))
        names = {"replay_size": "size", "samples": "samples", "insert_waits": "insert_waits",
                 "sample_waits": "sample_waits", "rejected": "rejected"}
        for column, text in row.items():
            if column in names:
                self.scalar(f"replay/{names[column]}", number(text), step, wall)
            elif column.startswith("dropped_"):
                self.scalar(f"replay/{column}", number(text), step, wall)
        now = (number(row.get("wall_s", "")), number(row.get("env_steps", "")))
        if self.last_progress is not None and None not in now:
            dt, steps = now[0] - self.last_progress[0], now[1] - self.last_progress[1]
            if dt > 0 and steps >= 0:
                self.scalar("actor/env_steps_per_s", steps / dt, step, wall)
                self.scalar("actor/env_frames_per_s", steps * self.repeat / dt, step, wall)
        if None not in now:
            self.last_progress = list(now)

    def episode(self, row: dict[str, str]) -> None:
        if row.get("eval") == "1":
            return
        step = self.frames(row)
        self.scalar("actor/episode_return", number(row.get("return", "")), step, None)
        self.scalar("actor/episode_length", number(row.get("length", "")), step, None)
        self.scalar("actor/episode_success", number(row.get("success", "")), step, None)

    def evaluation(self, row: dict[str, str]) -> None:
        step = self.frames(row)
        for column in ("mean_return", "success_rate", "policy_version"):
            self.scalar(f"eval/{column}", number(row.get(column, "")), step, None)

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
