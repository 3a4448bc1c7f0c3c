#!/usr/bin/env python3
"""A stand-in for target/release/mmrl in test_compare.py: takes the launcher's command line
(CONFIG --set key=value ...), sleeps a moment and writes the run directory files that the
comparison suite reads, in the launcher's formats (deploy/src/supervise/monitor.rs): config.toml,
eval.csv (agent_step,frame,eval/policy_version,eval/mean_return,eval/success_rate), progress.csv, summary.txt
("env steps N | updates ..."), plus args.txt (its arguments). Agents "good" and "merl" learn to 800,
any other agent to 200, with seed noise. FAKE_FAIL=<run id>: that run stops halfway and
exits 1, as a crashed run would; `--resume DIR` continues such a run to its end (its rows
appended, "--resume" recorded in args.txt).
"""
import json
import os
import random
import sys
import time
from pathlib import Path

unquote = lambda v: v.strip('"')  # noqa: E731
resumed = sys.argv[1] == "--resume"
if resumed:  # --resume DIR --set ...: the run's own settings, the new ones on top
    d = Path(sys.argv[2])
    sets = json.loads((d / "sets.json").read_text())
    sets.update(a.split("=", 1) for a in sys.argv[3:] if a != "--set")
else:
    sets = dict(a.split("=", 1) for a in sys.argv[2:] if a != "--set")
    d = Path(unquote(sets["run.dir"])) / unquote(sets["run.id"])
run_id = d.name
steps, repeat = int(sets["run.max_env_steps"]), int(sets.get("env.wrappers.action_repeat", 1))
seed = int(sets["actor.seed"])
if (d / "config.toml").exists() and not resumed:
    sys.exit(f"mmrl: run directory {d} exists already: choose another run.id")
(d / "logs").mkdir(parents=True, exist_ok=True)
(d / "sets.json").write_text(json.dumps(sets))
with (d / "args.txt").open("a") as f:
    f.write(" ".join(sys.argv[1:]) + "\n")
(d / "config.toml").write_text(f'[env]\ntask = {sets["env.task"]}\n\n[env.wrappers]\naction_repeat = {repeat}\n\n'
                               '[learner.agent]\nkind = "merl"\n')
fail = os.environ.get("FAKE_FAIL") == run_id and not resumed
reached = steps // 2 if fail else steps
top = 800.0 if "-good-" in run_id or "-merl-" in run_id else 200.0
rng = random.Random(run_id)
time.sleep(0.2)
if resumed:
    print("mmrl: resuming (launch 2) after 1 s, 3 episodes and 1 evaluation rounds")
rows = ["agent_step,frame,eval/policy_version,eval/mean_return,eval/success_rate"]
# One run's evaluator missed the random policy's round (its first weights came first).
if not run_id.endswith("-good-dmc-cartpole-swingup-s4"):
    rows.append(f"{50 + seed},{(50 + seed) * repeat},0,{100 + rng.uniform(-5, 5):.6f},0.0000")
every = max(1, steps // 10 + seed)  # evaluations at different points per seed
for i, at in enumerate(range(every, reached + 1, every), start=1):
    ret = 100 + (top - 100) * at / steps + rng.uniform(-20, 20)
    rows.append(f"{at},{at * repeat},{i * 10},{ret:.6f},0.0000")
(d / "eval.csv").write_text("\n".join(rows) + "\n")
(d / "progress.csv").write_text(f"agent_step,frame,perf/unix_s,perf/wall_s\n{reached},{reached * repeat},0,1.0\n")
stop = f"{steps} env steps reached" if not fail else "learner exited (exit status: 1)"
(d / "summary.txt").write_text(f"run {run_id} — stopped: {stop}\n\nenv steps {reached} | updates {reached} | "
                               f"episodes 3 | wall 1 s\nfinal eval return -\nrandom policy return -\n")
print(f"[     1s] env steps {reached} (1/s) | updates 0 (0.0/s) | episodes 3 | eval return - | replay size 0")
print(f"mmrl: stopping: {stop}")
sys.exit(1 if fail else 0)
