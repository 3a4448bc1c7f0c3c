//! The launcher's Python helpers in the project venv: the live-metrics exporter
//! (`deploy/tb_export.py`, TensorBoard event files under `<run>/tb/` while the run goes)
//! and the final learning-curve plot (`deploy/plot_run.py`). Neither is part of the run:
//! a missing venv, a failed plot or a dead exporter is reported and the run goes on.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Restarts of a dead exporter before the run goes on without live metrics.
const MAX_RESTARTS: u32 = 3;

/// The project venv's Python and a script of `deploy/`.
fn python_script(name: &str) -> (PathBuf, PathBuf) {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap_or(Path::new("."));
    (
        repo.join(".venv").join("bin").join("python"),
        repo.join("deploy").join(name),
    )
}

/// The running `deploy/tb_export.py` of one run.
#[derive(Debug)]
pub struct MetricsExporter {
    run_dir: PathBuf,
    wandb_project: Option<String>,
    child: Option<Child>,
    restarts: u32,
}

impl MetricsExporter {
    /// Starts the exporter for `run_dir` (its log: `logs/tb-export.log`); None, with a
    /// warning, where it cannot start.
    pub fn start(run_dir: &Path, wandb_project: Option<&str>) -> Option<Self> {
        let mut exporter = MetricsExporter {
            run_dir: run_dir.to_path_buf(),
            wandb_project: wandb_project.map(str::to_string),
            child: None,
            restarts: 0,
        };
        match exporter.spawn() {
            Ok(child) => {
                exporter.child = Some(child);
                println!(
                    "mmrl: live metrics in {} (view: .venv/bin/tensorboard --logdir {})",
                    run_dir.join("tb").display(),
                    run_dir.parent().unwrap_or(run_dir).display()
                );
                Some(exporter)
            }
            Err(e) => {
                eprintln!("mmrl: warning: no live metrics ({e}); the run goes on");
                None
            }
        }
    }

    fn spawn(&self) -> std::io::Result<Child> {
        let (python, script) = python_script("tb_export.py");
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.run_dir.join("logs").join("tb-export.log"))?;
        let mut command = Command::new(&python);
        command.arg(&script).arg(&self.run_dir);
        // Like every child of the launcher, it ends when the launcher dies.
        // SAFETY: the hook calls only async-signal-safe functions between fork and exec.
        unsafe {
            std::os::unix::process::CommandExt::pre_exec(
                &mut command,
                crate::supervise::dies_with_launcher(std::process::id()),
            );
        }
        if let Some(project) = &self.wandb_project {
            command.arg("--wandb").arg(project);
        }
        command
            .stdin(Stdio::null())
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", python.display())))
    }

    /// Restarts a dead exporter (it continues where its state file says), up to
    /// [`MAX_RESTARTS`] times; then the run goes on without live metrics.
    pub fn poll(&mut self) {
        let Some(child) = self.child.as_mut() else {
            return;
        };
        let Ok(Some(status)) = child.try_wait() else {
            return;
        };
        self.child = None;
        if self.restarts >= MAX_RESTARTS {
            eprintln!(
                "mmrl: warning: the metrics exporter exited ({status}) {} times; the run goes on without live metrics (see {})",
                self.restarts + 1,
                self.run_dir.join("logs").join("tb-export.log").display()
            );
            return;
        }
        self.restarts += 1;
        eprintln!(
            "mmrl: the metrics exporter exited ({status}); restarting it (restart {})",
            self.restarts
        );
        match self.spawn() {
            Ok(child) => self.child = Some(child),
            Err(e) => eprintln!(
                "mmrl: warning: could not restart the metrics exporter ({e}); the run goes on without it"
            ),
        }
    }

    /// After the run's last CSV rows: SIGTERM (the exporter writes what is left and exits),
    /// then SIGKILL after `grace`.
    pub fn finish(mut self, grace: Duration) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
        }
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if let Ok(Some(_)) = child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        eprintln!(
            "mmrl: warning: the metrics exporter did not finish within {} s; killed",
            grace.as_secs()
        );
        child.kill().ok();
        child.wait().ok();
    }
}

/// Draws `plots/learning_curve.png` (`deploy/plot_run.py`); a missing venv or a failed
/// plot is reported, not fatal.
pub fn plot_learning_curve(run_dir: &Path) {
    let (python, script) = python_script("plot_run.py");
    match Command::new(&python).arg(&script).arg(run_dir).output() {
        Ok(out) if out.status.success() => {}
        Ok(out) => eprintln!(
            "mmrl: no learning-curve plot: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ),
        Err(e) => eprintln!("mmrl: no learning-curve plot ({}: {e})", python.display()),
    }
}
