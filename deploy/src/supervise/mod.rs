//! Starting, watching and stopping the processes of one run: the supervisor.
//!
//! [`run`] reads like the run's life: the [`preflight`] checks, the cleanup of shared
//! memory that dead runs left, the [`children`] started, then one loop every 100 ms (the
//! [`monitor`] takes the processes' telemetry and writes the run's CSVs; the children are
//! looked at and restarted per the [`policy`]; the budgets are checked; a progress line is
//! printed) until a signal, a budget or a child ends it; then shutdown and the [`report`].
//!
//! Faults: a child that exits is restarted per the run's policies (actors with exponential
//! backoff); a child that uses no CPU time for `run.hang_timeout_s` (SIGSTOPped,
//! deadlocked) is SIGKILLed and handled as a crash; every child gets SIGTERM from the
//! kernel when the launcher dies (`PR_SET_PDEATHSIG`), so a killed launcher leaves no
//! process behind; and at start the launcher removes the iceoryx2 files of earlier runs
//! none of whose nodes is alive (a crashed run's leftovers), besides its own run's.

pub mod children;
pub mod monitor;
pub mod policy;
pub mod preflight;
pub mod report;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use mmrl_shared::config::cluster::Role;
use mmrl_shared::ipc::{RunIpc, RunLimits};

pub(crate) use children::dies_with_launcher;
use children::{Children, Stop};
use monitor::Monitor;

use crate::config::{RunFile, RunSection};
use crate::exporter::MetricsExporter;
use crate::resume;

/// Paths of the process binaries.
#[derive(Debug, Clone)]
pub struct Binaries {
    /// `mmrl-actor`.
    pub actor: PathBuf,
    /// `mmrl-replay`.
    pub replay: PathBuf,
    /// `mmrl-learner`.
    pub learner: PathBuf,
    /// `mmrl-bridge` (a run over several hosts).
    pub bridge: PathBuf,
}

/// What the processes' checks said of a config.
#[derive(Debug, Clone)]
pub struct Checked {
    /// The actor's spec line (task, image, proprio, action sizes).
    pub spec_line: String,
    /// `cuda:0 (<name>)` or `cpu`: the device the learner resolved.
    pub learner_device: String,
    /// The learner's console lines: `learner device: …` and warnings.
    pub learner_lines: Vec<String>,
}

/// A prepared run: config checked, run directory made.
#[derive(Debug)]
pub struct Run {
    /// Run id.
    pub id: String,
    /// Run directory.
    pub dir: PathBuf,
    /// The config.
    pub file: RunFile,
    /// The binaries to start.
    pub binaries: Binaries,
    /// `[replay]` as its own file.
    pub replay_config: PathBuf,
    /// `[learner]` as its own file.
    pub learner_config: PathBuf,
    /// `--test`: check every stage and print PASS/FAIL.
    pub test_mode: bool,
    /// Whether `dir` was made for this run (then a refused config removes it again).
    pub fresh_dir: bool,
    /// `--resume`: the run continues in its directory from its checkpoints.
    pub resumed: bool,
    /// Which launch of the run this is (1: the first; each `--resume` one more; the file
    /// `launches` of the run directory).
    pub launch: u64,
}

impl Run {
    /// The run's process counts as this host sizes its services (in a cluster, every
    /// host's actors together).
    pub(crate) fn limits(&self) -> RunLimits {
        let cluster = &self.file.cluster;
        RunLimits {
            actors: cluster.run_actors(self.file.run.actors),
            evaluators: match cluster.role {
                Role::Actors => 0,
                Role::Single | Role::Hub => self.file.run.evaluators,
            },
        }
    }

    /// This host's part of the run.
    pub(crate) fn role(&self) -> Role {
        self.file.cluster.role
    }

    /// The file where a hub's bridge lists the actor hosts (`mmrl-bridge hub
    /// --hosts-file`).
    pub(crate) fn hosts_path(&self) -> PathBuf {
        self.dir.join("hosts.tsv")
    }

    pub(crate) fn spec_path(&self) -> PathBuf {
        self.dir.join("spec.toml")
    }
}

/// Runs the run to its end; returns whether everything succeeded (and, in test mode,
/// every check passed).
pub async fn run(run: Run) -> Result<bool> {
    let settings = &run.file.run;
    let started = run_clock(&run);
    let checked = preflight::prepare(&run)?;
    let ipc = RunIpc::join(&run.id, "launcher", run.limits())?;
    let control = ipc.control_notifier()?;
    let mut watch = Watch {
        monitor: Monitor::open(&run, &ipc, started)?,
        children: Children::start(&run)?,
        exporter: (settings.tensorboard || settings.wandb_project.is_some())
            .then(|| MetricsExporter::start(&run.dir, settings.wandb_project.as_deref()))
            .flatten(),
        started,
        last_progress: Instant::now(),
        last_metrics: Instant::now(),
    };
    let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let stop = loop {
        let signalled = tokio::select! {
            _ = tokio::signal::ctrl_c() => Some("SIGINT"),
            _ = sigterm.recv() => Some("SIGTERM"),
            _ = tick.tick() => None,
        };
        // A signal stops the run after this look (what arrived is still recorded).
        let looked = watch.look(&run)?;
        if let Some(stop) = signalled.map(Stop::finished).or(looked) {
            break stop;
        }
    };
    println!("mmrl: stopping: {}", stop.reason);

    // Shutdown: the control event and SIGTERM; processes flush checkpoints and exit.
    control.shutdown().ok();
    let Watch {
        mut monitor,
        mut children,
        exporter,
        ..
    } = watch;
    let grace = Duration::from_secs_f64(settings.shutdown_grace_s);
    let killed = children.shutdown(grace, || monitor.receive()).await?;
    monitor.read_updates(&run.dir);
    monitor.close();
    drop((control, ipc));
    mmrl_shared::ipc::remove_run_leftovers(&run.id)?;
    // Every CSV row is written: the exporter's last pass, then the final plot.
    if let Some(exporter) = exporter {
        exporter.finish(Duration::from_secs(15));
    }
    crate::exporter::plot_learning_curve(&run.dir);
    let ending = report::Ending {
        reason: &stop.reason,
        failed: stop.failed || children.all.iter().any(|c| c.failed),
        children: &children.all,
        killed: &killed,
        leftovers: mmrl_shared::ipc::run_files(&run.id).len(),
    };
    report::write(&run, &checked, &monitor, &ending)
}

/// The run's clock: a resumed run's goes on from the wall time its `progress.csv` reached.
fn run_clock(run: &Run) -> Instant {
    let before = if run.resumed {
        resume::wall_seconds(&run.dir)
    } else {
        0.0
    };
    Instant::now()
        .checked_sub(Duration::from_secs_f64(before))
        .unwrap_or_else(Instant::now)
}

/// What the supervisor watches while the run goes.
struct Watch {
    monitor: Monitor,
    children: Children,
    exporter: Option<MetricsExporter>,
    started: Instant,
    last_progress: Instant,
    last_metrics: Instant,
}

impl Watch {
    /// One look (every 100 ms): telemetry in, the learner's updates and the exporter
    /// (every second), the children, the budgets, the progress line. Returns why the run
    /// must stop, if it must.
    fn look(&mut self, run: &Run) -> Result<Option<Stop>> {
        let settings = &run.file.run;
        self.monitor.receive()?;
        if self.last_metrics.elapsed() >= Duration::from_secs(1) {
            self.monitor.read_updates(&run.dir);
            self.exporter.as_mut().map(MetricsExporter::poll);
            self.last_metrics = Instant::now();
        }
        let stop = self.children.poll(run)?.or_else(|| {
            budget_reached(settings, self.monitor.env_steps(), self.started.elapsed())
                .map(Stop::finished)
        });
        if self.last_progress.elapsed().as_secs_f64() >= settings.progress_every_s {
            let line = (self.monitor).progress_line(settings.max_env_steps, settings.max_seconds);
            println!("{line}");
            self.last_progress = Instant::now();
        }
        Ok(stop)
    }
}

/// The run's budget that is spent, if one is: `run.max_env_steps` or `run.max_seconds`.
fn budget_reached(settings: &RunSection, env_steps: u64, wall: Duration) -> Option<String> {
    if env_steps >= settings.max_env_steps {
        Some(format!("{} env steps reached", settings.max_env_steps))
    } else if wall.as_secs_f64() >= settings.max_seconds {
        Some(format!("{} s wall time reached", settings.max_seconds))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_run_stops_at_its_env_step_or_wall_time_budget() {
        let settings = RunSection {
            max_env_steps: 1000,
            max_seconds: 60.0,
            ..RunSection::default()
        };
        assert_eq!(
            budget_reached(&settings, 999, Duration::from_secs(59)),
            None
        );
        assert_eq!(
            budget_reached(&settings, 1000, Duration::from_secs(1)).as_deref(),
            Some("1000 env steps reached")
        );
        assert_eq!(
            budget_reached(&settings, 0, Duration::from_secs(60)).as_deref(),
            Some("60 s wall time reached")
        );
    }
}
