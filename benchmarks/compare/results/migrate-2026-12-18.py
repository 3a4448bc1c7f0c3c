"""One-off (run once on 2026-12-18, kept for provenance): python3 migrate-2026-12-18.py RESULTS_FOLDER.
 rewrite the archived comparison runs' CSVs (written by an earlier build) under
this build's headers, with the same rename tables as the Rust writers (parsed from their
sources) and frame = agent_step x the run's action repeat. Values are copied unchanged."""
import csv, io, re, sys, tomllib
from pathlib import Path

root = Path(__file__).resolve().parents[3]  # the repository
def table(path, name):
    text = (root / path).read_text()
    body = text[text.index(name):]
    body = body[:body.index("];")]
    pairs = re.findall(r'\("([^"]+)",\s*([^)]+)\)', body)
    return {a: (b.strip().strip('"') if b.strip().startswith('"') else {"metrics::AGENT_STEP": "agent_step", "AGENT_STEP": "agent_step"}[b.strip()]) for a, b in pairs}

metrics_renamed = table("learner/src/run.rs", "const METRICS_RENAMED")
eval_renamed = table("deploy/src/resume.rs", "pub const EVAL_RENAMED")
progress_renamed = table("deploy/src/resume.rs", "const PROGRESS_RENAMED")

def migrate(path, renamed, header_of, repeat):
    text = path.read_text()
    rows = list(csv.reader(io.StringIO(text)))
    old = [renamed.get(c, ("replay/" + c) if c.startswith("dropped_") and renamed is progress_renamed else c) for c in rows[0]]
    if old[:2] == ["agent_step", "frame"]:
        return False
    new = header_of(old)
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(new)
    for r in rows[1:]:
        if len(r) != len(old):
            continue
        d = dict(zip(old, r))
        d["frame"] = str(int(float(d["agent_step"])) * repeat)
        w.writerow([d.get(c, "") for c in new])
    path.write_text(out.getvalue())
    return True

EVAL = ["agent_step", "frame", "eval/policy_version", "eval/mean_return", "eval/success_rate"]
PROGRESS = ["agent_step", "frame", "perf/unix_s", "perf/wall_s", "replay/size", "replay/samples", "replay/insert_waits",
            "replay/sample_waits", "replay/rejected", "train/update"]
LOOP = ["agent_step", "frame", "train/update", "train/policy_version", "perf/updates_per_s", "perf/batch_wait_s",
        "perf/batch_wait_share", "perf/unix_s", "replay/size", "replay/samples", "replay/sample_waits", "replay/insert_waits", "replay/rejected"]
for run in sorted(p for p in Path(sys.argv[1]).iterdir() if (p / "done.json").is_file()):
    repeat = int(tomllib.loads((run / "config.toml").read_text())["env"].get("wrappers", {}).get("action_repeat", 1))
    done = []
    if (run / "eval.csv").exists() and migrate(run / "eval.csv", eval_renamed, lambda old: EVAL, repeat):
        done.append("eval")
    if (run / "progress.csv").exists() and migrate(run / "progress.csv", progress_renamed, lambda old: PROGRESS + [c for c in old if c.startswith("replay/dropped_")], repeat):
        done.append("progress")
    if (run / "metrics.csv").exists() and migrate(run / "metrics.csv", metrics_renamed, lambda old: LOOP + [c for c in old if c not in LOOP], repeat):
        done.append("metrics")
    print(run.name, repeat, done)
