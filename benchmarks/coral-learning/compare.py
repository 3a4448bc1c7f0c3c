"""Compares CoRAL's representation variants run by benchmarks/coral-learning/run.sh: per
variant, every seed's evaluation return at the largest env-step count all runs reached
(the last evaluation at or before it), their mean and spread, one figure with each
variant's mean curve, and whether V- or P-CoRAL ends above both Img-Only and Concat.

Usage: compare.py OUT VARIANT=DIR [VARIANT=DIR ...]   (DIR holds <config>-s<seed>/ runs)
"""
import statistics
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "learning"))
from summarize import read  # noqa: E402


def at(curve, frames):
    """The last evaluation return at or before `frames` (None before the first)."""
    before = [y for x, y in curve if x <= frames]
    return before[-1] if before else None


def main() -> int:
    out = Path(sys.argv[1])
    variants = {}
    for arg in sys.argv[2:]:
        name, folder = arg.split("=", 1)
        runs = sorted(p for p in Path(folder).iterdir() if (p / "eval.csv").exists())
        variants[name] = [read(run) for run in runs]
    variants = {k: v for k, v in variants.items() if v}
    if not variants:
        print("compare: no finished run", file=sys.stderr)
        return 1
    ends = [max((x for x, _ in d["curve"]), default=0) for runs in variants.values() for d in runs]
    common = min(ends)
    lines = [f"at {common} environment frames (the largest every run reached):",
             f"{'variant':<16} {'seeds':>5} {'mean':>8} {'sd':>6}  per seed"]
    means = {}
    for name, runs in variants.items():
        values = [v for v in (at(d["curve"], common) for d in runs) if v is not None]
        if not values:
            continue
        means[name] = statistics.fmean(values)
        sd = statistics.pstdev(values) if len(values) > 1 else 0.0
        lines.append(f"{name:<16} {len(values):>5} {means[name]:>8.1f} {sd:>6.1f}  "
                     + " ".join(f"{v:.1f}" for v in values))
    baselines = [means[k] for k in ("img_only", "concat") if k in means]
    best_coral = max((means[k] for k in ("v_coral", "p_coral") if k in means), default=float("nan"))
    separated = bool(baselines) and best_coral > max(baselines)
    lines.append(f"V-/P-CoRAL above Img-Only and Concat: {'yes' if separated else 'no'}")
    text = "\n".join(lines)
    print(text)
    (out / "variants.txt").write_text(text + "\n")

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, runs in variants.items():
        grid = sorted({x for d in runs for x, _ in d["curve"] if x <= common})
        ys = []
        for x in grid:
            values = [v for v in (at(d["curve"], x) for d in runs) if v is not None]
            ys.append(statistics.fmean(values) if values else float("nan"))
        ax.plot(grid, ys, marker="o", markersize=3, label=f"{name} ({len(runs)} seeds)")
    ax.set_xlabel("environment frames (agent steps × action repeat)")
    ax.set_ylabel("evaluation return (mean over seeds)")
    ax.set_title(f"CoRAL variants on {next(iter(variants.values()))[0]['task']}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "variants.png", dpi=100)
    print(f"wrote {out / 'variants.png'}")
    figures = " ".join(f"{k}={v:.1f}" for k, v in means.items())
    print(f"RESULT coral_learning frames={common} {figures} coral_above_baselines={'yes' if separated else 'no'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
