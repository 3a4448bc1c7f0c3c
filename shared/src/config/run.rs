//! The `[run]` section: the launcher's own settings (run id and folder, the run's seed,
//! actor and evaluator counts, budgets, restart and crash policies, shutdown, progress,
//! hang detection, live metrics). Only the launcher reads it; its type lives here with
//! the other sections' so that the whole config model is in one crate.

use serde::{Deserialize, Serialize};

/// What to do when the learner or the replay server dies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum CrashPolicy {
    /// Stop the run (and report the failure).
    Stop,
    /// Restart the process from its newest checkpoint.
    Restart,
}

/// The launcher's own section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Run id (namespaces shared memory; names the run directory). Default: `run-<time>`.
    pub id: Option<String>,
    /// Parent folder of run directories.
    pub dir: String,
    /// The run's one seed: when set, every process's seed that the config does not set
    /// itself derives from it (`actor.seed`, `learner.run.seed`, `replay.seed` = this
    /// value; each process mixes in its role and index). None: each process's own default
    /// (actor 1, learner 1, replay 0). See the README on what an asynchronous run
    /// reproduces.
    pub seed: Option<u64>,
    /// Actor processes.
    pub actors: usize,
    /// Evaluator processes (0 or 1).
    pub evaluators: usize,
    /// Stop after this many agent steps summed over the actors.
    pub max_env_steps: u64,
    /// Stop after this many seconds of wall time.
    pub max_seconds: f64,
    /// Restarts allowed per actor before the run fails.
    pub actor_max_restarts: u32,
    /// First restart delay, seconds. An actor's or the evaluator's doubles per restart in a
    /// row (up to 60 s); a process that ran 60 s or more before it died starts again from
    /// this delay. The learner and the replay server wait this delay each time.
    pub restart_backoff_s: f64,
    /// The learner died: stop or restart (`--resume` from its newest checkpoint).
    pub on_learner_crash: CrashPolicy,
    /// The replay server died: stop or restart (it restores its newest checkpoint).
    pub on_replay_crash: CrashPolicy,
    /// Seconds a process gets to exit after SHUTDOWN + SIGTERM before SIGKILL.
    pub shutdown_grace_s: f64,
    /// Seconds between progress lines.
    pub progress_every_s: f64,
    /// A process that uses no CPU time for this many seconds while not runnable (stopped by
    /// SIGSTOP, deadlocked, blocked for good) is taken as hung: the launcher SIGKILLs it and
    /// handles it as a crash (restart per the policies above). Every mmrl process polls
    /// while it waits, so a live one always uses some; a runnable one starved by a busy host
    /// is not hung. 0 turns the check off.
    pub hang_timeout_s: f64,
    /// Live TensorBoard metrics: the launcher starts `deploy/tb_export.py`, which writes
    /// every CSV row of the run as TensorBoard scalars under `<run dir>/tb/` while the run
    /// goes (x-axis env frames) and redraws the learning curve after each evaluation round.
    /// Its death never stops the run.
    pub tensorboard: bool,
    /// Weights & Biases project to log the same metrics to (the exporter calls
    /// `wandb.init(project=…, dir=<run dir>)` and `wandb.log` with the same tags and the
    /// env frames as the step). Needs `wandb` in the project venv and a login; off (None)
    /// by default, never used by the tests. A missing `wandb` is reported and the
    /// TensorBoard export goes on.
    pub wandb_project: Option<String>,
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection {
            id: None,
            dir: "runs".into(),
            seed: None,
            actors: 1,
            evaluators: 1,
            max_env_steps: 100_000,
            max_seconds: 1800.0,
            actor_max_restarts: 5,
            restart_backoff_s: 0.5,
            on_learner_crash: CrashPolicy::Stop,
            on_replay_crash: CrashPolicy::Stop,
            shutdown_grace_s: 30.0,
            progress_every_s: 10.0,
            hang_timeout_s: 60.0,
            tensorboard: true,
            wandb_project: None,
        }
    }
}
