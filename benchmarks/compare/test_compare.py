"""End-to-end tests of the comparison suite without the real binaries: runner.py drives a
stand-in launcher (fake_launcher.py, which writes a run directory as target/release/mmrl
does: config.toml, eval.csv, progress.csv, summary.txt) through a small plan, and
compare.py summarises the result. Checks: every run launched once with its budget, the
done.json markers, a failed run not marked and run again on the next invocation while the
finished ones are skipped, two at a time, and every output of the results folder.
Run: .venv/bin/python -m unittest discover -s benchmarks/compare -p 'test_*.py'
"""
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import unittest
from pathlib import Path

HERE = Path(__file__).resolve().parent
PY = sys.executable

PLAN = """
[plan]
name = "unit"
frames = 8000
seeds = [1, 2, 3, 4, 5]
parallel = 2
max_seconds = 60
candidate = "good"

[[task]]
name = "dmc/cartpole-swingup"
[task.set]
bad = ["learner.agent.ddpg.std_schedule.duration=100"]

[[task]]
name = "dmc/cheetah-walk"

[[agent]]
name = "good"
label = "Good"
config = "deploy/configs/test.toml"
action_repeat = 8

[[agent]]
name = "bad"
label = "Bad"
config = "deploy/configs/test.toml"
action_repeat = 2
set = ["learner.agent.network.modalities=[\\"proprio\\", \\"state\\"]"]
"""


class SuiteTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.dir = Path(self.tmp.name)
        (self.dir / "plan.toml").write_text(PLAN)
        self.out = self.dir / "out"
        self.env = dict(os.environ, COMPARE_LAUNCHER=str(HERE / "fake_launcher.py"))

    def tearDown(self):
        self.tmp.cleanup()

    def runner(self, *args, **env):
        return subprocess.run([PY, str(HERE / "runner.py"), str(self.dir / "plan.toml"), "--out", str(self.out), *args],
                              env=dict(self.env, **env), capture_output=True, text=True, timeout=120)

    def test_run_resume_summarise(self):
        first = self.runner(FAKE_FAIL="unit-bad-dmc-cheetah-walk-s3")
        self.assertEqual(first.returncode, 3, first.stdout + first.stderr)
        self.assertIn("19 of 20 planned runs done", first.stdout)
        runs = self.out / "runs"
        self.assertTrue((runs / "unit-good-dmc-cartpole-swingup-s1" / "done.json").is_file())
        self.assertFalse((runs / "unit-bad-dmc-cheetah-walk-s3" / "done.json").exists())
        marker = json.loads((runs / "unit-bad-dmc-cartpole-swingup-s2" / "done.json").read_text())
        self.assertEqual((marker["agent_steps"], marker["action_repeat"], marker["frames"]), (4000, 2, 8000))
        config = (runs / "unit-bad-dmc-cartpole-swingup-s2" / "args.txt").read_text()
        for kv in ("run.max_env_steps=4000", "env.wrappers.action_repeat=2", "actor.seed=2", "learner.run.seed=2",
                   "replay.seed=2", 'env.task="dmc/cartpole-swingup"', 'modalities=["proprio", "state"]',
                   "std_schedule.duration=100"):
            self.assertIn(kv, config)
        for other in ("unit-good-dmc-cartpole-swingup-s2", "unit-bad-dmc-cheetah-walk-s2"):
            self.assertNotIn("std_schedule", (runs / other / "args.txt").read_text())

        second = self.runner()
        self.assertEqual(second.returncode, 0, second.stdout + second.stderr)
        self.assertIn("19 done, 1 to run", second.stdout)
        self.assertEqual(second.stdout.count("== start"), 1)
        self.assertTrue((runs / "unit-bad-dmc-cheetah-walk-s3" / "done.json").is_file())
        self.assertTrue(list((self.out / "logs").glob("unit-bad-dmc-cheetah-walk-s3.attempt-*.out")))
        # The stopped run was continued with the launcher's --resume, not started again.
        launches = (runs / "unit-bad-dmc-cheetah-walk-s3" / "args.txt").read_text().splitlines()
        self.assertEqual(len(launches), 2, launches)
        self.assertTrue(launches[1].startswith("--resume ") and "run.max_env_steps=4000" in launches[1], launches[1])
        self.assertIn("mmrl: resuming", (self.out / "logs" / "unit-bad-dmc-cheetah-walk-s3.out").read_text())
        self.assertEqual(self.runner().stdout.count("== start"), 0)

        summary = subprocess.run([PY, str(HERE / "compare.py"), str(self.dir / "plan.toml"), "--out", str(self.out)],
                                 capture_output=True, text=True, timeout=120)
        self.assertEqual(summary.returncode, 0, summary.stdout + summary.stderr)
        for name in ("summary.md", "summary.txt", "summary.json", "profiles.png", "dmc-cartpole-swingup.png",
                     "dmc-cheetah-walk.png", "curves/unit-good-dmc-cheetah-walk-s5.csv"):
            self.assertTrue((self.out / name).is_file(), name)
        data = json.loads((self.out / "summary.json").read_text())
        self.assertEqual((data["runs_done"], data["runs_planned"]), (20, 20))
        # The stand-in's "good" agent ends far above "bad" in every seed.
        self.assertEqual(data["probability_of_improvement"]["bad"]["p"], [1.0, 1.0, 1.0])
        task = data["tasks"]["dmc/cartpole-swingup"]
        self.assertLessEqual(max(task["agents"]["good"]["final_frames"]), task["final_frames"])
        low, high = task["agents"]["good"]["iqm"][1:]
        self.assertTrue(low <= task["agents"]["good"]["iqm"][0] <= high)
        self.assertIn("DrQ-v2 reference: none", (self.out / "summary.md").read_text())
        # A run without the random policy's round leaves the random IQM to the others.
        good = task["agents"]["good"]
        self.assertEqual(good["random_runs"], 4)
        self.assertTrue(95 <= good["random_iqm"] <= 105, good["random_iqm"])
        self.assertIn("(4 of 5 runs)", (self.out / "summary.md").read_text())
        self.assertEqual(data["references"]["dmc/cheetah-walk"], "none")
        self.assertIn("reference/drqv2_curves/dmc_cartpole_swingup.csv", data["references"]["dmc/cartpole-swingup"])
        result = summary.stdout.strip().splitlines()[-1]
        self.assertTrue(result.startswith("RESULT compare plan=unit tasks=2 agents=2 runs_done=20 runs_planned=20"), result)
        self.assertIn("p_improve_bad=1.00", result)

        # The archive keeps every finished run's compact results: with the run directories
        # gone (another session's machine), nothing runs again and the summary is the same.
        archived = self.out / "archive" / "unit-good-dmc-cartpole-swingup-s1"
        self.assertEqual(sorted(p.name for p in archived.iterdir()),
                         ["config.toml", "done.json", "eval.csv", "progress.csv", "summary.txt"])
        progress = (runs / "unit-good-dmc-cartpole-swingup-s1" / "progress.csv").read_text().splitlines()
        self.assertEqual((archived / "progress.csv").read_text().splitlines(), [progress[0], progress[-1]])
        import shutil
        shutil.rmtree(runs)
        again = self.runner()
        self.assertEqual(again.returncode, 0, again.stdout + again.stderr)
        self.assertIn("20 done, 0 to run", again.stdout)
        resummary = subprocess.run([PY, str(HERE / "compare.py"), str(self.dir / "plan.toml"), "--out", str(self.out)],
                                   capture_output=True, text=True, timeout=120)
        self.assertEqual(resummary.returncode, 0, resummary.stdout + resummary.stderr)
        self.assertEqual(resummary.stdout.strip().splitlines()[-1], result)

    def test_only_the_named_agents_run(self):
        first = self.runner("--agent", "bad")
        self.assertEqual(first.returncode, 3, first.stdout + first.stderr)
        self.assertIn("0 done, 10 to run", first.stdout)
        self.assertEqual(first.stdout.count("== start"), 10)
        runs = self.out / "runs"
        self.assertEqual(sorted(p.name.split("-")[1] for p in runs.iterdir() if (p / "done.json").is_file()),
                         ["bad"] * 10)
        # The rest of the plan runs next time; what ran is skipped.
        rest = self.runner()
        self.assertEqual(rest.returncode, 0, rest.stdout + rest.stderr)
        self.assertIn("10 done, 10 to run", rest.stdout)
        wrong = self.runner("--agent", "nobody")
        self.assertEqual(wrong.returncode, 2)
        self.assertIn("--agent nobody: not an agent of the plan (bad, good)", wrong.stderr)

    def test_changed_plan_is_refused(self):
        self.assertEqual(self.runner().returncode, 0)
        (self.dir / "plan.toml").write_text(PLAN.replace("frames = 8000", "frames = 16000"))
        again = self.runner()
        self.assertNotEqual(again.returncode, 0)
        self.assertIn("finished with other settings", again.stderr)


class PlanTest(unittest.TestCase):
    def load(self, text):
        sys.path.insert(0, str(HERE))
        import plan
        with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
            f.write(text)
        try:
            return plan.load(f.name, "/tmp/unused")
        finally:
            os.unlink(f.name)

    def test_budget_in_agent_steps(self):
        runs = self.load(PLAN).runs()
        self.assertEqual(len(runs), 20)
        good = next(r for r in runs if r.agent.name == "good")
        bad = next(r for r in runs if r.agent.name == "bad")
        self.assertEqual((good.agent_steps, bad.agent_steps), (1000, 4000))
        self.assertIn("run.max_env_steps=1000", good.overrides())
        # seeds first: a stopped suite holds whole seeds of every agent and task
        self.assertEqual([r.seed for r in runs[:4]], [1, 1, 1, 1])

    def test_mistakes_are_named(self):
        for bad, message in ((PLAN.replace('candidate = "good"', 'candidate = "best"'), "candidate"),
                             (PLAN.replace("parallel = 2", "parallel = 3"), "parallel"),
                             (PLAN.replace("frames = 8000", "frames = 8000\nframe = 1"), "unknown [plan]"),
                             (PLAN.replace('bad = ["learner', 'worse = ["learner'), "not an agent"),
                             (PLAN.replace("deploy/configs/test.toml", "deploy/configs/nope.toml", 1), "no config")):
            with self.assertRaises(ValueError) as err:
                self.load(bad)
            self.assertIn(message, str(err.exception))


if __name__ == "__main__":
    unittest.main()
