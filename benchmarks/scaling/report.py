"""Report of benchmarks/scaling/run.sh: reads the run directories of its phases and prints
the table and the final `RESULT scaling ...` line.

Usage: report.py OUT_DIR WARMUP_S CONFIG N1 [N2 ...]
"""
import csv
import sys
import tomllib
from pathlib import Path


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def steady_rate(progress, warmup, key):
    """(value at end - value at first row after warmup) / seconds between them."""
    window = [r for r in progress if float(r["perf/wall_s"]) >= warmup]
    if len(window) < 2:
        return float("nan")
    a, b = window[0], window[-1]
    dt = float(b["perf/wall_s"]) - float(a["perf/wall_s"])
    return (float(b[key]) - float(a[key])) / dt if dt > 0 else float("nan")


def learner_window(run, warmup):
    """updates/s and mean batch-wait share of metrics rows after warmup (by unix time)."""
    progress = rows(run / "progress.csv")
    if not progress or not (run / "metrics.csv").exists():
        return float("nan"), float("nan"), []
    start_unix = float(progress[0]["perf/unix_s"]) - float(progress[0]["perf/wall_s"])
    metrics = [r for r in rows(run / "metrics.csv") if float(r["perf/unix_s"]) - start_unix >= warmup]
    if len(metrics) < 2:
        return float("nan"), float("nan"), metrics
    a, b = metrics[0], metrics[-1]
    rate = (float(b["train/update"]) - float(a["train/update"])) / (float(b["perf/unix_s"]) - float(a["perf/unix_s"]))
    share = sum(float(r["perf/batch_wait_share"]) for r in metrics[1:]) / (len(metrics) - 1)
    return rate, share, metrics


def policy_lag(run, warmup):
    """Learner version when each training episode ended minus the version that acted."""
    progress = rows(run / "progress.csv")
    start_unix = float(progress[0]["perf/unix_s"]) - float(progress[0]["perf/wall_s"])
    metrics = rows(run / "metrics.csv") if (run / "metrics.csv").exists() else []
    publish_every = tomllib.loads((run / "learner.toml").read_text())["run"]["publish_every"]
    points = [(float(r["perf/unix_s"]) - start_unix, float(r["train/update"])) for r in metrics]
    if len(points) < 2:
        return float("nan"), float("nan"), 0

    def updates_at(t):
        # linear between the learner's metrics rows; before the first row, no version yet
        if t < points[0][0]:
            return None
        for (t0, u0), (t1, u1) in zip(points, points[1:]):
            if t0 <= t <= t1:
                return u0 + (u1 - u0) * (t - t0) / (t1 - t0)
        return points[-1][1]

    lags = []
    for e in rows(run / "episodes.csv"):
        t, version = float(e["perf/wall_s"]), int(e["policy_version"])
        if e["eval"] != "0" or t < warmup or version == 0:
            continue
        updates = updates_at(t)
        if updates is None:
            continue
        learner_version = int(updates) // publish_every + 1
        lags.append(max(0, learner_version - version))
    if not lags:
        return float("nan"), float("nan"), 0
    return sum(lags) / len(lags), max(lags), len(lags)


def cpu_shares(out, name):
    """Cores used by each process kind between the phase's two CPU snapshots."""
    try:
        window = float((out / f"{name}.cpu_window").read_text())
        before = dict(line.split() for line in (out / f"{name}.cpu0").read_text().splitlines())
        after = dict(line.split() for line in (out / f"{name}.cpu1").read_text().splitlines())
    except (OSError, ValueError):
        return ""
    parts = []
    for kind in sorted(after):
        if kind in before and window > 0:
            parts.append(f"{kind} {(float(after[kind]) - float(before[kind])) / window:.2f}")
    return ", ".join(parts)


def main():
    out, warmup, config = Path(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
    counts = [int(n) for n in sys.argv[4:]]
    task = tomllib.loads(Path(config).read_text()).get("env", {}).get("task", "?")
    idle = {n: steady_rate(rows(out / f"A_{n}" / "progress.csv"), warmup, "agent_step") for n in counts}
    alone_rate, alone_wait, _ = learner_window(out / "B", warmup)
    alone_env = steady_rate(rows(out / "B" / "progress.csv"), warmup, "agent_step")
    print()
    print(f"config {config} (task {task}); figures over each phase after the first {warmup:.0f} s")
    print(f"{'phase':<34} {'env steps/s':>12} {'x 1 actor':>10} {'updates/s':>10} {'batch wait':>11} {'lag mean':>9} {'lag max':>8}")
    for n in counts:
        print(f"{'A ' + str(n) + ' actor(s), learner idle':<34} {idle[n]:>12.1f} {idle[n] / idle[counts[0]]:>10.2f} {'-':>10} {'-':>11} {'-':>9} {'-':>8}")
    print(f"{'B learner alone (1 actor held)':<34} {alone_env:>12.1f} {'-':>10} {alone_rate:>10.2f} {alone_wait:>11.3f} {'-':>9} {'-':>8}")
    result = {}
    for n in counts:
        run = out / f"C_{n}"
        env = steady_rate(rows(run / "progress.csv"), warmup, "agent_step")
        rate, wait, _ = learner_window(run, warmup)
        lag_mean, lag_max, episodes = policy_lag(run, warmup)
        print(f"{'C ' + str(n) + ' actor(s) + learner, free':<34} {env:>12.1f} {env / idle[counts[0]]:>10.2f} {rate:>10.2f} {wait:>11.3f} {lag_mean:>9.2f} {lag_max:>8}")
        result.update({f"with_learner_env_steps_per_s_{n}": f"{env:.1f}", f"with_actors_updates_per_s_{n}": f"{rate:.2f}",
                       f"batch_wait_share_{n}": f"{wait:.3f}", f"policy_lag_mean_{n}": f"{lag_mean:.2f}",
                       f"policy_lag_max_{n}": f"{lag_max}", f"lag_episodes_{n}": episodes})
    print("\ncores used per process (CPU seconds / wall seconds over the window):")
    for name in [f"A_{n}" for n in counts] + ["B"] + [f"C_{n}" for n in counts]:
        print(f"  {name:<4} {cpu_shares(out, name)}")
    ratio = idle[counts[1]] / idle[counts[0]] if len(counts) > 1 else float("nan")
    floor = "yes" if len(counts) > 1 and counts[1] == 2 and ratio >= 1.6 else "no"
    print(f"\n2 actors / 1 actor with the learner idle: {ratio:.2f} (floor 1.6: {'met' if floor == 'yes' else 'NOT met'})")
    print("updates/s with actors vs alone: " + ", ".join(
        f"{n} actor(s) {float(result[f'with_actors_updates_per_s_{n}']) / alone_rate:.2f}x" for n in counts))
    head = {f"idle_env_steps_per_s_{n}": f"{idle[n]:.1f}" for n in counts}
    head.update({"scaling_2_over_1": f"{ratio:.3f}", "floor_met": floor, "alone_updates_per_s": f"{alone_rate:.2f}",
                 "alone_batch_wait_share": f"{alone_wait:.3f}"})
    head.update(result)
    print("RESULT scaling task=" + task + " " + " ".join(f"{k}={v}" for k, v in head.items()))


if __name__ == "__main__":
    main()
