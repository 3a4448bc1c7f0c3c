#!/usr/bin/env python3
"""deploy/plot_run.py RUN_DIR — plots/learning_curve.png of an mmrl run.

Reads RUN_DIR/eval.csv (written by the launcher: agent_step, frame, eval/policy_version,
eval/mean_return, eval/success_rate) and RUN_DIR/config.toml (task, action repeat), and draws the evaluation
return and success rate against environment frames (agent steps x action repeat). Where
the task has a published DrQ-v2 curve (deploy/reference/drqv2_curves/dmc_<task>.csv,
frames include DrQ-v2's action repeat 2), its mean over seeds is drawn beside ours.
Redrawn after every evaluation round by deploy/tb_export.py (the launcher's live-metrics
exporter) and once more by the launcher at the end of a run, with the project venv's
matplotlib.
"""
import csv
import sys
import tomllib
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


REFERENCE = Path(__file__).resolve().parent / "reference" / "drqv2_curves"


def reference_file(task: str) -> Path | None:
    """The published DrQ-v2 curve of a task (deploy/reference/drqv2_curves/dmc_<task>.csv,
    in the repository), if there is one: DMC tasks and jaco/reach-duplo."""
    if not task.startswith(("dmc/", "jaco/reach-duplo")):
        return None
    name = task.split("/", 1)[-1].replace("-", "_")
    aliases = {"ball_in_cup_catch": "cup_catch"}
    name = aliases.get(name, name)
    path = REFERENCE / f"dmc_{name}.csv"
    return path if path.is_file() else None


def task_and_repeat(run: Path) -> tuple[str, int]:
    """The task and action repeat of a run (its config.toml): env frames = agent steps × repeat."""
    config = tomllib.loads((run / "config.toml").read_text())
    return config["env"]["task"], int(config["env"].get("wrappers", {}).get("action_repeat", 1))


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    out = plot(Path(sys.argv[1]))
    if out is None:
        print(f"plot_run: {sys.argv[1]}/eval.csv has no evaluation yet; no plot", file=sys.stderr)
        return 1
    print(f"plot_run: wrote {out}")
    return 0


def plot(run: Path) -> Path | None:
    """Draws RUN/plots/learning_curve.png from RUN/eval.csv (written atomically: a reader
    never sees half a PNG); None while eval.csv has no row."""
    task, _ = task_and_repeat(run)
    text = (run / "eval.csv").read_text()
    whole = text[: text.rfind("\n") + 1]  # a row being appended is left for the next draw
    rows = [r for r in csv.DictReader(whole.splitlines()) if None not in r.values()]
    if not rows:
        return None
    frames = [int(r["frame"]) for r in rows]
    returns = [float(r["eval/mean_return"]) for r in rows]
    success = [float(r["eval/success_rate"]) for r in rows]

    fig, (ax_return, ax_success) = plt.subplots(1, 2, figsize=(11, 4))
    ax_return.plot(frames, returns, marker="o", label=f"mmrl ({run.name})")
    ref = reference_file(task)
    if ref is not None:
        by_frame = defaultdict(list)
        for r in csv.DictReader(ref.open()):
            by_frame[int(r["frame"])].append(float(r["episode_reward"]))
        limit = max(frames) * 4
        xs = sorted(f for f in by_frame if f <= limit)
        if xs:
            ax_return.plot(xs, [sum(by_frame[x]) / len(by_frame[x]) for x in xs], label="DrQ-v2 (published, mean over seeds)")
    ax_return.set_xlabel("environment frames")
    ax_return.set_ylabel("evaluation return")
    ax_return.set_title(task)
    ax_return.legend()
    ax_success.plot(frames, success, marker="o", color="tab:green")
    ax_success.set_ylim(-0.05, 1.05)
    ax_success.set_xlabel("environment frames")
    ax_success.set_ylabel("evaluation success rate")
    fig.tight_layout()
    out = run / "plots" / "learning_curve.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_suffix(".png.tmp")
    fig.savefig(partial, dpi=100, format="png")
    plt.close(fig)
    partial.replace(out)
    return out


if __name__ == "__main__":
    sys.exit(main())
