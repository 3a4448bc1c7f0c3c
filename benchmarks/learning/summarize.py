"""Summary of benchmarks/learning/run.sh: per seed, the random policy's evaluation return,
the last and the best evaluation return, env steps and updates reached, wall time; their
mean and sample SD over seeds; and OUT/learning_curves.png. Its `read` (one run directory)
is reused by benchmarks/coral-learning/compare.py and benchmarks/compare/compare.py.

Usage: summarize.py OUT RUN_DIR [RUN_DIR ...]
"""
import csv
import statistics
import sys
import tomllib
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "deploy"))
from plot_run import reference_file  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "compare"))
from stats import sample_sd  # noqa: E402  (the sample SD, ddof = 1)


def read(run: Path):
    config = tomllib.loads((run / "config.toml").read_text())
    repeat = int(config["env"].get("wrappers", {}).get("action_repeat", 1))
    evals = list(csv.DictReader((run / "eval.csv").open()))
    random_rows = [r for r in evals if r["eval/policy_version"] == "0"]
    trained = [r for r in evals if r["eval/policy_version"] != "0"]
    metrics = list(csv.DictReader((run / "metrics.csv").open())) if (run / "metrics.csv").exists() else []
    progress = list(csv.DictReader((run / "progress.csv").open())) if (run / "progress.csv").exists() else []
    return {
        "task": config["env"]["task"],
        "agent": str(config.get("learner", {}).get("agent", {}).get("kind", "merl")),
        "repeat": repeat,
        "random": float(random_rows[0]["eval/mean_return"]) if random_rows else float("nan"),
        "curve": [(int(r["frame"]), float(r["eval/mean_return"])) for r in trained],
        "random_success": float(random_rows[0]["eval/success_rate"]) if random_rows else float("nan"),
        "success_curve": [(int(r["frame"]), float(r["eval/success_rate"])) for r in trained],
        "last": float(trained[-1]["eval/mean_return"]) if trained else float("nan"),
        "best": max((float(r["eval/mean_return"]) for r in trained), default=float("nan")),
        "env_steps": int(progress[-1]["agent_step"]) if progress else 0,
        "updates": int(float(metrics[-1]["train/update"])) if metrics else 0,
        "wall_s": float(progress[-1]["perf/wall_s"]) if progress else float("nan"),
    }


def main() -> int:
    out, runs = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
    data = [(run.name, read(run)) for run in runs if (run / "eval.csv").exists()]
    if not data:
        print("summarize: no finished run", file=sys.stderr)
        return 1
    task = data[0][1]["task"]
    lines = [f"task {task}, {len(data)} seed(s)",
             f"{'run':<28} {'random':>8} {'last eval':>10} {'best eval':>10} {'env steps':>10} {'frames':>8} {'updates':>8} {'wall s':>7}"]
    for name, d in data:
        lines.append(f"{name:<28} {d['random']:>8.1f} {d['last']:>10.1f} {d['best']:>10.1f} {d['env_steps']:>10} "
                     f"{d['env_steps'] * d['repeat']:>8} {d['updates']:>8} {d['wall_s']:>7.0f}")
    mean = lambda key: statistics.fmean(d[key] for _, d in data)  # noqa: E731
    spread = lambda key: sample_sd([d[key] for _, d in data]) if len(data) > 1 else 0.0  # noqa: E731
    lines.append(f"{'mean ± sd':<28} {mean('random'):>8.1f} {mean('last'):>5.1f}±{spread('last'):<4.0f} {mean('best'):>5.1f}±{spread('best'):<4.0f}")
    above = sum(1 for _, d in data if d["last"] > d["random"])
    lines.append(f"last eval above the random policy's in {above} of {len(data)} seeds; "
                 f"mean last/random = {mean('last') / mean('random'):.2f}")
    text = "\n".join(lines)
    print(text)
    (out / "summary.txt").write_text(text + "\n")

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, d in data:
        xs = [0] + [x for x, _ in d["curve"]]
        ys = [d["random"]] + [y for _, y in d["curve"]]
        ax.plot(xs, ys, marker="o", markersize=3, label=name)
    ax.axhline(mean("random"), color="grey", linestyle=":", label="random policy (mean)")
    ref = reference_file(task)
    limit = max(x for _, d in data for x, _ in d["curve"] or [(1, 0)])
    if ref is not None:
        by_frame = defaultdict(list)
        for r in csv.DictReader(ref.open()):
            by_frame[int(r["frame"])].append(float(r["episode_reward"]))
        xs = sorted(f for f in by_frame if f <= limit * 1.5)
        if xs:
            ax.plot(xs, [statistics.fmean(by_frame[x]) for x in xs], color="black", linestyle="--",
                    label="DrQ-v2 published (mean, action repeat 2)")
    ax.set_xlabel("environment frames (agent steps × action repeat)")
    ax.set_ylabel("evaluation return")
    agent = {"merl": "MERL", "coral": "CoRAL", "sac_state": "SAC-state"}.get(data[0][1]["agent"], data[0][1]["agent"])
    ax.set_title(f"{agent} on {task}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "learning_curves.png", dpi=100)
    print(f"wrote {out / 'learning_curves.png'}")
    print(f"RESULT learning task={task} seeds={len(data)} random_mean={mean('random'):.1f} last_mean={mean('last'):.1f} "
          f"last_sd={spread('last'):.1f} best_mean={mean('best'):.1f} seeds_above_random={above} "
          f"env_steps_mean={mean('env_steps'):.0f} updates_mean={mean('updates'):.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
