"""Summary of a comparison plan run by benchmarks/compare/runner.py: reads every finished
run (the ones with a done.json marker), and writes into the results folder

- curves/<run id>.csv: each run's learning curve (frames, mean evaluation return, success
  rate; frame 0 = the evaluator's first round, the uniform random policy);
- summary.md, summary.txt, summary.json: per task and agent the IQM of the final
  evaluation return (and of the success rate where the task has one) with 95 % stratified
  bootstrap intervals, mean ± sample SD and every seed's value; per agent the IQM over all
  tasks of the normalised score; the probability that the plan's candidate (MERL) improves
  on each other agent; the runs still missing;
- <task>.png: every agent's IQM curve over seeds with its 95 % band, on a common frame
  grid, beside the published DrQ-v2 curve (IQM over its seeds) where
  deploy/reference/drqv2_curves/ has the task;
- profiles.png: performance profiles (fraction of runs with normalised score > τ).

The final evaluation of a run is its last evaluation at or before F, the largest frame
count that every finished run of the task reached with an evaluation (equal env frames for
every agent; never an evaluation after more frames than another run had). The statistics
are in stats.py beside this file.

Usage: compare.py PLAN [--out DIR]. Ends with: RESULT compare key=value ...
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "learning"))
import plan as plan_mod  # noqa: E402
import stats  # noqa: E402
from summarize import read  # noqa: E402
from plot_run import reference_file  # noqa: E402  (summarize puts deploy/ on the path)

GRID_POINTS = 60
TAUS = np.linspace(0.0, 1.0, 101)


def reference_curve(path: Path, limit: float):
    """(frames, IQM over seeds, seeds) of a reference file, frames ≤ limit."""
    by_frame = defaultdict(list)
    for row in csv.DictReader(path.open()):
        by_frame[int(row["frame"])].append(float(row["episode_reward"]))
    xs = [f for f in sorted(by_frame) if f <= limit]
    return xs, [float(stats.iqm(by_frame[x])) for x in xs], max((len(v) for v in by_frame.values()), default=0)


def run_curve(d) -> tuple[list[int], list[float], list[float]]:
    """A run's curve with the random policy's round at frame 0."""
    xs, ys, ss = [], [], []
    if not math.isnan(d["random"]):
        xs, ys, ss = [0], [d["random"]], [d["random_success"]]
    for (x, y), (_, s) in zip(d["curve"], d["success_curve"], strict=True):
        xs.append(x), ys.append(y), ss.append(s)
    return xs, ys, ss


def at_or_before(curve, frames):
    """(frames, value) of the last trained evaluation at or before `frames`, or None."""
    before = [(x, y) for x, y in curve if x <= frames]
    return before[-1] if before else None


def collect(plan: plan_mod.Plan):
    """{task name: {agent name: [(run, data)]}} of finished runs; and the missing runs."""
    found, missing = defaultdict(lambda: defaultdict(list)), []
    for run in plan.runs():
        if run.done():
            found[run.task.name][run.agent.name].append((run, read(run.results())))
        else:
            missing.append(run)
    return found, missing


def write_curves(plan: plan_mod.Plan, found) -> None:
    folder = plan.out / "curves"
    folder.mkdir(parents=True, exist_ok=True)
    for by_agent in found.values():
        for runs in by_agent.values():
            for run, d in runs:
                xs, ys, ss = run_curve(d)
                with (folder / f"{run.id}.csv").open("w", newline="") as f:
                    w = csv.writer(f)
                    w.writerow(["agent_step", "frame", "eval/mean_return", "eval/success_rate", "policy"])
                    for i, (x, y, s) in enumerate(zip(xs, ys, ss)):
                        policy = "random" if i == 0 and xs[0] == 0 and not math.isnan(d["random"]) else "trained"
                        w.writerow([x // d["repeat"], x, f"{y:.6f}", f"{s:.4f}", policy])


def task_summary(plan: plan_mod.Plan, task: plan_mod.Task, by_agent):
    """Final scores, their statistics and the IQM curves of one task."""
    ends = [max((x for x, _ in d["curve"]), default=0) for runs in by_agent.values() for _, d in runs]
    common = min(ends) if ends else 0
    result = {"task": task.name, "final_frames": common, "max_return": task.max_return, "success": task.success,
              "agents": {}}
    for agent in plan.agents:
        runs = by_agent.get(agent.name, [])
        entry = {"label": agent.label, "runs": len(runs), "planned": len(plan.seeds), "seeds": [], "final": [],
                 "final_frames": [], "success": [], "random": [], "updates": [], "wall_s": []}
        for run, d in runs:
            point = at_or_before(d["curve"], common)
            if point is None:
                continue
            entry["seeds"].append(run.seed)
            entry["final_frames"].append(point[0])
            entry["final"].append(point[1])
            entry["success"].append(dict(d["success_curve"])[point[0]] if task.success else math.nan)
            entry["random"].append(d["random"])
            entry["updates"].append(d["updates"])
            entry["wall_s"].append(d["wall_s"])
        if entry["final"]:
            entry["iqm"] = stats.iqm_ci(entry["final"])
            entry["mean"], entry["sd"] = float(np.mean(entry["final"])), stats.sample_sd(entry["final"])
            # Over the runs whose evaluator measured the random policy (a run whose first
            # weights came before the evaluator's first round has none: NaN).
            measured = [r for r in entry["random"] if not math.isnan(r)]
            entry["random_iqm"] = float(stats.iqm(measured)) if measured else math.nan
            entry["random_runs"] = len(measured)
            if task.success:
                entry["success_iqm"] = stats.iqm_ci(entry["success"])
            entry["curve"] = iqm_curve(runs)
        result["agents"][agent.name] = entry
    return result


def distinct_frames(xs, ys):
    """One point per frame count (the mean of the evaluations stamped with it: the launcher
    stamps an evaluation with the replay's last reported step count, so in a fast run
    several share one), for interpolation."""
    by_frame = defaultdict(list)
    for x, y in zip(xs, ys):
        by_frame[x].append(y)
    frames = sorted(by_frame)
    return frames, [float(np.mean(by_frame[x])) for x in frames]


def iqm_curve(runs):
    """The agent's IQM curve and 95 % band on a grid from the latest first evaluation to the
    earliest last one of its runs (so that every run covers every grid point)."""
    curves = [distinct_frames(*run_curve(d)[:2]) for _, d in runs]
    start = max(xs[0] for xs, _ in curves)
    end = min(xs[-1] for xs, _ in curves)
    grid = np.linspace(start, end, GRID_POINTS) if end > start else np.array([float(start)])
    values = np.array([np.interp(grid, xs, ys) for xs, ys in curves])
    point, low, high = stats.iqm_curve_ci(values)
    return {"frames": grid.tolist(), "iqm": np.atleast_1d(point).tolist(), "low": np.atleast_1d(low).tolist(),
            "high": np.atleast_1d(high).tolist()}


def plot_task(plan: plan_mod.Plan, summary) -> tuple[Path, str]:
    task = summary["task"]
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for i, (name, entry) in enumerate(summary["agents"].items()):
        if "curve" not in entry:
            continue
        c, color = entry["curve"], f"C{i}"
        ax.plot(c["frames"], c["iqm"], color=color, label=f"{entry['label']} (IQM of {len(entry['final'])} seeds)")
        if not any(math.isnan(v) for v in c["low"]):
            ax.fill_between(c["frames"], c["low"], c["high"], color=color, alpha=0.2, linewidth=0)
    ref = reference_file(task)
    if ref is not None:
        xs, ys, seeds = reference_curve(ref, plan.frames * 1.05)
        ax.plot(xs, ys, color="black", linestyle="--", marker="x", markersize=4,
                label=f"DrQ-v2 published (IQM of {seeds} seeds, action repeat 2)")
        note = f"{ref.relative_to(plan_mod.ROOT)}"
    else:
        note = "none"
        ax.text(0.02, 0.97, "no published DrQ-v2 curve for this task\nin deploy/reference/drqv2_curves/",
                transform=ax.transAxes, va="top", fontsize=8, color="grey")
    if summary["final_frames"]:
        ax.axvline(summary["final_frames"], color="grey", linestyle=":", linewidth=1,
                   label=f"final evaluation ({summary['final_frames']} frames)")
    ax.set_xlim(0, plan.frames * 1.02)
    ax.set_xlabel("environment frames (agent steps × action repeat)")
    ax.set_ylabel("evaluation return (IQM over seeds, 95 % CI)")
    ax.set_title(f"{task}: plan {plan.name}")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path = plan.out / f"{task.replace('/', '-')}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path, note


def normalised(plan: plan_mod.Plan, tasks, agent: str):
    """One array per task (of the plan's tasks with runs of `agent`) of normalised scores."""
    out = []
    for task in plan.tasks:
        entry = tasks.get(task.name, {}).get("agents", {}).get(agent)
        if entry and entry["final"]:
            out.append(np.asarray(entry["final"]) / task.max_return)
    return out


def plot_profiles(plan: plan_mod.Plan, tasks, profiles) -> Path:
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for i, agent in enumerate(plan.agents):
        if agent.name not in profiles:
            continue
        p = profiles[agent.name]
        ax.plot(TAUS, p["fraction"], color=f"C{i}", label=agent.label)
        if not any(math.isnan(v) for v in p["low"]):
            ax.fill_between(TAUS, p["low"], p["high"], color=f"C{i}", alpha=0.2, linewidth=0)
    ax.set_xlabel("normalised score τ (final evaluation return / task maximum)")
    ax.set_ylabel("fraction of runs with score > τ")
    ax.set_title(f"performance profiles over {len(tasks)} task(s), plan {plan.name}")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = plan.out / "profiles.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def tables(plan: plan_mod.Plan, tasks, aggregate, improvement, missing, notes):
    """The summary as (markdown lines, plain-text lines)."""
    md, txt = [f"# Comparison `{plan.name}`", ""], [f"comparison {plan.name}"]
    w = max(14, *(len(a.label) for a in plan.agents))  # the agent column's width
    head = (f"{len(plan.tasks)} task(s) × {len(plan.agents)} agent(s) × {len(plan.seeds)} seed(s), "
            f"{plan.frames} env frames a run (frames = agent steps × action repeat). "
            f"Final evaluation: each run's last evaluation at or before the largest frame count every "
            f"finished run of the task reached (equal frames across agents). IQM = 25 % trimmed mean over "
            f"seeds (the plain mean below 4 seeds); [ ] = 95 % stratified bootstrap percentile interval "
            f"({stats.RESAMPLES} resamples); sd = sample SD (ddof 1). Normalised score = return / task maximum "
            f"(DMC: 1000).")
    md += [head, ""]
    txt += [head, ""]
    for task in plan.tasks:
        s = tasks.get(task.name)
        if s is None:
            md += [f"## {task.name}", "", "no finished run", ""]
            txt += [f"{task.name}: no finished run", ""]
            continue
        md += [f"## {task.name}", "", f"final evaluation at ≤ {s['final_frames']} frames; DrQ-v2 reference: {notes[task.name]}", ""]
        txt += [f"{task.name}: final evaluation at <= {s['final_frames']} frames; DrQ-v2 reference: {notes[task.name]}"]
        cols = ["agent", "runs", "final return IQM [95% CI]", "mean ± sd"]
        if task.success:
            cols.append("success IQM [95% CI]")
        cols += ["random IQM", "eval frames", "per seed"]
        md += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        txt.append(f"  {'agent':<{w}} {'runs':>5} {'final IQM [95% CI]':>26} {'mean ± sd':>16} "
                   + (f"{'success IQM':>22} " if task.success else "") + f"{'random':>7} {'eval frames':>13}  per seed")
        for name, e in s["agents"].items():
            if not e["final"]:
                md.append(f"| {e['label']} | 0/{e['planned']} |" + " - |" * (len(cols) - 2))
                txt.append(f"  {e['label']:<{w}} {'0/' + str(e['planned']):>5}  -")
                continue
            iqm_s = stats.fmt_ci(*e["iqm"])
            sd = "" if math.isnan(e["sd"]) else f" ± {e['sd']:.1f}"
            seeds = " ".join(f"s{seed}:{v:.1f}" for seed, v in zip(e["seeds"], e["final"]))
            frames = f"{min(e['final_frames'])}–{max(e['final_frames'])}"
            row = [e["label"], f"{len(e['final'])}/{e['planned']}", iqm_s, f"{e['mean']:.1f}{sd}"]
            if task.success:
                row.append(stats.fmt_ci(*e["success_iqm"], digits=2))
            random_s = f"{e['random_iqm']:.1f}"
            if e["random_runs"] < len(e["final"]):
                random_s += f" ({e['random_runs']} of {len(e['final'])} runs)"
            row += [random_s, frames, seeds]
            md.append("| " + " | ".join(row) + " |")
            txt.append(f"  {e['label']:<{w}} {row[1]:>5} {iqm_s:>26} {row[3]:>16} "
                       + (f"{row[4]:>22} " if task.success else "") + f"{random_s:>7} {frames:>13}  {seeds}")
        md.append("")
        txt.append("")
    md += ["## All tasks: IQM of the normalised final return", "", "| agent | tasks | runs | IQM [95% CI] |", "|---|---|---|---|"]
    txt.append("all tasks, IQM of the normalised final return:")
    for name, a in aggregate.items():
        label = plan.agent(name).label
        md.append(f"| {label} | {a['tasks']} | {a['runs']} | {stats.fmt_ci(*a['iqm'], digits=3)} |")
        txt.append(f"  {label:<{w}} {a['tasks']} task(s), {a['runs']:>3} runs: {stats.fmt_ci(*a['iqm'], digits=3)}")
    cand = plan.agent(plan.candidate).label
    md += ["", f"## Probability of improvement P({cand} > baseline)", "",
           "Per task the Mann–Whitney U statistic over n·m (ties count ½), averaged over the tasks both agents "
           "have runs of; stratified bootstrap 95 % interval.", "", "| baseline | tasks | P [95% CI] | per task |", "|---|---|---|---|"]
    txt += ["", f"probability of improvement P({cand} > baseline), averaged over tasks:"]
    for name, p in improvement.items():
        label = plan.agent(name).label
        per = " ".join(f"{t}:{v:.2f}" for t, v in p["per_task"].items())
        md.append(f"| {label} | {len(p['per_task'])} | {stats.fmt_ci(*p['p'], digits=2)} | {per} |")
        txt.append(f"  vs {label:<{w - 3}} {stats.fmt_ci(*p['p'], digits=2):>20}  {per}")
    md += ["", "Figures: " + ", ".join(f"`{t.slug}.png`" for t in plan.tasks if t.name in tasks) + ", `profiles.png`.", ""]
    if missing:
        md += [f"Missing ({len(missing)} of {len(plan.runs())} runs not finished): "
               + ", ".join(r.id for r in missing), ""]
        txt += ["", f"missing: {len(missing)} of {len(plan.runs())} runs not finished: " + " ".join(r.id for r in missing)]
    return md, txt


def finite(value):
    """`value` with every NaN replaced by None, so that summary.json is strict JSON."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if isinstance(value, np.generic):
        return finite(value.item())
    return value


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("plan")
    parser.add_argument("--out", help="results folder (default runs/compare-<plan name>)")
    args = parser.parse_args()
    plan = plan_mod.load(args.plan, args.out)
    found, missing = collect(plan)
    planned = len(plan.runs())
    if not found:
        print(f"compare: no finished run of plan {plan.name} in {plan.runs_dir}", file=sys.stderr)
        print(f"RESULT compare plan={plan.name} tasks={len(plan.tasks)} agents={len(plan.agents)} runs_done=0 runs_planned={planned}")
        return 1
    plan.out.mkdir(parents=True, exist_ok=True)
    write_curves(plan, found)
    tasks, notes = {}, {}
    for task in plan.tasks:
        if task.name in found:
            tasks[task.name] = task_summary(plan, task, found[task.name])
            _, notes[task.name] = plot_task(plan, tasks[task.name])
    aggregate, profiles = {}, {}
    for agent in plan.agents:
        scores = normalised(plan, tasks, agent.name)
        if scores:
            aggregate[agent.name] = {"tasks": len(scores), "runs": int(sum(len(s) for s in scores)),
                                     "iqm": stats.iqm_ci(scores)}
            fraction, low, high = stats.performance_profile(scores, TAUS)
            profiles[agent.name] = {"fraction": np.asarray(fraction).tolist(), "low": np.asarray(low).tolist(),
                                    "high": np.asarray(high).tolist()}
    improvement = {}
    for agent in plan.agents:
        if agent.name == plan.candidate:
            continue
        pairs = [(t, s["agents"][plan.candidate]["final"], s["agents"][agent.name]["final"]) for t, s in tasks.items()
                 if s["agents"][plan.candidate]["final"] and s["agents"][agent.name]["final"]]
        if pairs:
            improvement[agent.name] = {
                "p": stats.probability_of_improvement_ci([p[1] for p in pairs], [p[2] for p in pairs]),
                "per_task": {t.split("/", 1)[-1]: stats.probability_of_improvement(x, y) for t, x, y in pairs}}
    profile_png = plot_profiles(plan, tasks, profiles)
    md, txt = tables(plan, tasks, aggregate, improvement, missing, notes)
    (plan.out / "summary.md").write_text("\n".join(md) + "\n")
    (plan.out / "summary.txt").write_text("\n".join(txt) + "\n")
    done = planned - len(missing)
    (plan.out / "summary.json").write_text(json.dumps(finite({
        "plan": plan.name, "frames": plan.frames, "seeds": list(plan.seeds), "candidate": plan.candidate,
        "runs_done": done, "runs_planned": planned, "missing": [r.id for r in missing],
        "final_evaluation": "each run's last evaluation at or before tasks[].final_frames, the largest frame count "
                            "every finished run of the task reached",
        "normalisation": {t.name: t.max_return for t in plan.tasks}, "confidence": stats.CONFIDENCE,
        "bootstrap": f"stratified, percentile, {stats.RESAMPLES} resamples", "sd": "sample (ddof 1)",
        "references": notes, "tasks": tasks, "aggregate": aggregate, "probability_of_improvement": improvement,
        "profiles": {"taus": TAUS.tolist(), **profiles},
    }), indent=1, allow_nan=False) + "\n")
    print("\n".join(txt))
    print(f"wrote {plan.out}/summary.md, summary.txt, summary.json, curves/, {profile_png.name}, "
          + ", ".join(f"{t.slug}.png" for t in plan.tasks if t.name in tasks))
    figures = []
    for task in plan.tasks:
        e = tasks.get(task.name, {}).get("agents", {}).get(plan.candidate)
        if e and e["final"]:
            figures.append(f"{plan.candidate}_iqm_{task.slug}={e['iqm'][0]:.1f}")
    for name, p in improvement.items():
        figures.append(f"p_improve_{name}={p['p'][0]:.2f}")
    print(f"RESULT compare plan={plan.name} tasks={len(tasks)} agents={len(plan.agents)} runs_done={done} "
          f"runs_planned={planned} frames={plan.frames} " + " ".join(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
