"""Compares CoRAL's representation variants run by benchmarks/coral-learning/run.sh: per
variant, every seed's evaluation return at the largest env-step count all runs reached
(the last evaluation at or before it) and the mean of its evaluations over the last quarter
of those frames (each evaluation is only 5 episodes, so one is noisy: the late mean is the
headline), their means and spreads over seeds, one figure with each variant's mean curve,
and whether V- or P-CoRAL ends above both Img-Only and Concat on the late mean, and by how
many of its seeds' spread. Spreads are sample SDs (ddof 1); beside the means, the IQM over
seeds with its 95 % bootstrap interval (benchmarks/compare/stats.py, the statistics of the
comparison suite).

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

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "compare"))
import stats  # noqa: E402


def at(curve, frames):
    """The last evaluation return at or before `frames` (None before the first)."""
    before = [y for x, y in curve if x <= frames]
    return before[-1] if before else None


def late_mean(curve, frames, share=0.25):
    """The mean evaluation return over the frames (1 − share)·frames … frames."""
    window = [y for x, y in curve if (1.0 - share) * frames <= x <= frames]
    return statistics.fmean(window) if window else None


def spread(values):
    """The sample SD over seeds (0 for one seed)."""
    return stats.sample_sd(values) if len(values) > 1 else 0.0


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
    lines = [f"at {common} environment frames (the largest every run reached); late = the mean of",
             f"the evaluations over frames {int(0.75 * common)}-{common}:",
             f"{'variant':<16} {'seeds':>5} {'late mean':>9} {'sd':>6} {'last':>7} {'sd':>6} {'curve':>7} {'sd':>6}"
             "  late per seed | last per seed (curve = the mean of every evaluation up to there)"]
    means, sds, iqms = {}, {}, {}
    for name, runs in variants.items():
        last = [v for v in (at(d["curve"], common) for d in runs) if v is not None]
        late = [v for v in (late_mean(d["curve"], common) for d in runs) if v is not None]
        whole = [v for v in (late_mean(d["curve"], common, share=1.0) for d in runs) if v is not None]
        if not late:
            continue
        means[name], sds[name] = statistics.fmean(late), spread(late)
        iqms[name] = (stats.iqm_ci(late), stats.iqm_ci(last))
        lines.append(f"{name:<16} {len(late):>5} {means[name]:>9.1f} {sds[name]:>6.1f} "
                     f"{statistics.fmean(last):>7.1f} {spread(last):>6.1f} "
                     f"{statistics.fmean(whole):>7.1f} {spread(whole):>6.1f}  "
                     + " ".join(f"{v:.1f}" for v in late) + " | " + " ".join(f"{v:.1f}" for v in last))
    lines.append("IQM over seeds [95 % bootstrap interval; none for one seed]:")
    lines += [f"  {name:<14} late {stats.fmt_ci(*late):>24}   last {stats.fmt_ci(*last):>24}"
              for name, (late, last) in iqms.items()]
    baselines = [k for k in ("img_only", "concat") if k in means]
    corals = [k for k in ("v_coral", "p_coral") if k in means]
    best = max(corals, key=lambda k: means[k]) if corals else None
    separated = bool(baselines) and best is not None and means[best] > max(means[k] for k in baselines)
    if best is not None and baselines:
        rival = max(baselines, key=lambda k: means[k])
        gap = means[best] - means[rival]
        pooled = (sds[best] + sds[rival]) / 2
        in_sd = f" = {gap / pooled:+.2f} × their mean sd" if pooled > 0 else " (one seed: no spread)"
        lines.append(f"best CoRAL ({best}) − best baseline ({rival}): {gap:+.1f}{in_sd}")
    lines.append(f"V-/P-CoRAL above Img-Only and Concat (late mean): {'yes' if separated else 'no'}")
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
