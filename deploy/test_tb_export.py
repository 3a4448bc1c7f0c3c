"""Tests of deploy/tb_export.py on a run directory made here: what stock TensorBoard
(its EventAccumulator) and tbparse read back, the frame axis, resuming without
duplicates, half-written lines, the learning-curve redraw. Run by deploy/test.sh:
    .venv/bin/python -m unittest discover -s deploy -p 'test_*.py'
"""
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

from tbparse import SummaryReader
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

EXPORTER = Path(__file__).resolve().parent / "tb_export.py"

METRICS = ("agent_step,frame,train/update,train/policy_version,perf/updates_per_s,perf/batch_wait_s,"
           "perf/batch_wait_share,perf/unix_s,replay/size,losses/critic_loss,train/exploration_std\n")
PROGRESS = ("agent_step,frame,perf/unix_s,perf/wall_s,replay/size,replay/samples,replay/insert_waits,"
            "replay/sample_waits,replay/rejected,train/update,replay/dropped_nan_reward\n")
EPISODES = "agent_step,frame,perf/wall_s,actor,env_slot,episode,eval,policy_version,length,return,success\n"
EVAL = "agent_step,frame,eval/policy_version,eval/mean_return,eval/success_rate\n"


def export(run: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(EXPORTER), str(run), "--once"], capture_output=True, text=True, timeout=120)


def scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(run / "tb"))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


class ExporterTest(unittest.TestCase):
    def setUp(self):
        self.dir = tempfile.TemporaryDirectory()
        self.run = Path(self.dir.name) / "run"
        self.run.mkdir()
        (self.run / "config.toml").write_text('[env]\ntask = "dmc/cartpole-swingup"\n[env.wrappers]\naction_repeat = 8\n')
        (self.run / "metrics.csv").write_text(METRICS + "700,5600,50,2,6.5,0.7,0.09,1797563787.7,700,19.3,0.2\n")
        (self.run / "progress.csv").write_text(PROGRESS + "700,5600,1797563785.5,7.8,700,2304,33,2,0,0,0\n"
                                                          "900,7200,1797563795.5,17.8,900,4000,40,2,0,50,0\n")
        (self.run / "episodes.csv").write_text(EPISODES + "0,0,2.7,0,0,0,1,0,125,149.1,0\n125,1000,3.0,0,0,1,0,0,125,80.5,0\n")
        (self.run / "eval.csv").write_text(EVAL + "0,0,0,99.2,0.0\n")

    def tearDown(self):
        self.dir.cleanup()

    def test_every_source_reaches_tensorboard_and_tbparse_on_the_frame_axis(self):
        out = export(self.run)
        self.assertEqual(out.returncode, 0, out.stderr)
        got = scalars(self.run)
        self.assertEqual(got["losses/critic_loss"], [(700 * 8, 19.299999237060547)])
        self.assertEqual(got["perf/updates_per_s"], [(5600, 6.5)])
        self.assertEqual(got["replay/size"][-1], (900 * 8, 900.0))
        self.assertEqual(got["replay/dropped_nan_reward"][0][1], 0.0)
        # 200 agent steps in 10 s: 20 steps/s, 160 frames/s at repeat 8.
        self.assertAlmostEqual(got["perf/env_steps_per_s"][0][1], 20.0, places=4)
        self.assertAlmostEqual(got["perf/env_frames_per_s"][0][1], 160.0, places=3)
        self.assertEqual(got["train/episode_return"], [(125 * 8, 80.5)], "training episodes only")
        self.assertNotIn("perf/unix_s", got, "clocks are axes, not points")
        self.assertAlmostEqual(got["eval/mean_return"][0][1], 99.2, places=4)
        reader = SummaryReader(str(self.run / "tb"))
        frame = reader.scalars
        self.assertIn("eval/mean_return", set(frame["tag"]))
        self.assertEqual(int(frame[frame["tag"] == "losses/critic_loss"]["step"].iloc[0]), 5600)
        self.assertTrue((self.run / "plots" / "learning_curve.png").is_file(), "redrawn after an evaluation round")

    def test_a_second_pass_exports_only_new_whole_lines(self):
        self.assertEqual(export(self.run).returncode, 0)
        png = self.run / "plots" / "learning_curve.png"
        first_png = png.stat().st_mtime_ns
        with (self.run / "eval.csv").open("a") as f:
            f.write("1000,8000,10,250.0,0.0\n1500,12")  # a whole row and half of the next
        with (self.run / "metrics.csv").open("a") as f:
            f.write("737,5896,100,3,6.4,0.01,0.002,1797563795.4,737,25.1,0.2\n")
        self.assertEqual(export(self.run).returncode, 0)
        got = scalars(self.run)
        self.assertEqual([s for s, _ in got["eval/mean_return"]], [0, 8000], "no point twice, no half line")
        self.assertEqual([s for s, _ in got["losses/critic_loss"]], [5600, 5896])
        self.assertEqual(len(got["train/episode_return"]), 1)
        self.assertGreater(png.stat().st_mtime_ns, first_png, "the curve is redrawn for the new round")
        with (self.run / "eval.csv").open("a") as f:
            f.write("000,11,300.0,0.5\n")  # the half line completed: version 11 at 1500 steps
        self.assertEqual(export(self.run).returncode, 0)
        got = scalars(self.run)
        self.assertEqual([s for s, _ in got["eval/mean_return"]], [0, 8000, 12000])
        self.assertEqual(got["eval/policy_version"][-1][1], 11.0)

    def test_a_file_rewritten_under_a_new_header_is_read_anew(self):
        self.assertEqual(export(self.run).returncode, 0)
        # A resumed run of a newer build rewrites eval.csv under its header (one more column).
        (self.run / "eval.csv").write_text("agent_step,frame,eval/policy_version,eval/mean_return,eval/success_rate,"
                                           "eval/extra\n0,0,0,99.2,0.0,\n1000,8000,10,250.0,0.0,1\n")
        self.assertEqual(export(self.run).returncode, 0)
        got = scalars(self.run)
        self.assertEqual(got["eval/mean_return"][-1], (8000, 250.0))
        self.assertIn("eval/extra", got)

    def test_wandb_without_the_package_is_reported_and_tensorboard_goes_on(self):
        out = subprocess.run([sys.executable, str(EXPORTER), str(self.run), "--once", "--wandb", "mmrl-test"],
                             capture_output=True, text=True, timeout=120)
        self.assertEqual(out.returncode, 0, out.stderr)
        try:
            import wandb  # noqa: F401
            self.skipTest("wandb is installed here: the fallback is not exercised")
        except ImportError:
            pass
        self.assertIn("wandb package is not installed", out.stderr)
        self.assertIn("eval/mean_return", scalars(self.run))

    def test_a_folder_that_is_no_run_is_refused(self):
        out = export(Path(self.dir.name))
        self.assertEqual(out.returncode, 2)
        self.assertIn("not a run directory", out.stderr)


if __name__ == "__main__":
    unittest.main()
