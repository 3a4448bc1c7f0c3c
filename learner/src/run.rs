//! The learner's update loop: batches from a [`BatchSource`] (of the kind its agent
//! samples, [`crate::agent::Agent::sampling`]), one agent update each,
//! actor weights published every `publish_every` updates through one publish function,
//! a checkpoint every `checkpoint_every` updates (a failed one is logged and training
//! goes on) and when told to stop (a failure then is the loop's error), and one
//! `metrics.csv` row per `metrics_every` updates (agent steps and frames, the update and
//! policy version, updates/s, time waiting for batches, the replay's stats, and window
//! means of the agent's metrics: losses, Q means, gradient norms, σ), named in the run's
//! one namespace ([`mmrl_shared::metrics`]).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use mmrl_shared::metrics::{self, CsvError, CsvLog};

use crate::agent::{Agent, AgentError};
use crate::config::RunConfig;
use crate::data::replay_client::{BatchSource, ReplayError, WeightsVersion};

/// Why the loop stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The agent failed (an update, a save or a load).
    #[error(transparent)]
    Agent(#[from] AgentError),
    /// Getting batches from the replay or publishing weights failed.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// Creating the run directory failed.
    #[error("cannot create {path}: {source}")]
    Io {
        /// The run directory.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The run directory's count of learner starts could not be read or written.
    #[error("the count of learner starts {path}: {detail}")]
    LearnerStarts {
        /// The file.
        path: String,
        /// What went wrong.
        detail: String,
    },
    /// Writing `metrics.csv` failed.
    #[error(transparent)]
    Csv(#[from] CsvError),
}

/// What a finished loop did.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// Updates done in all (including those before a resume).
    pub updates: u64,
    /// Weight versions published in this process.
    pub published: u64,
    /// Latest policy version published.
    pub policy_version: u64,
    /// Seconds spent waiting for batches.
    pub batch_wait_s: f64,
    /// Seconds spent in updates.
    pub update_s: f64,
}

/// What the loop asks of the weights channel to the actors.
#[derive(Debug, Clone, Copy)]
pub enum WeightsOut<'w> {
    /// Publish these weights (every `publish_every` updates).
    Publish(&'w [f32], WeightsVersion),
    /// No new weights: hand the newest published ones to actors that subscribed since
    /// (after every update), so that a restarted actor gets them at once rather than at
    /// the next publish. iceoryx2 delivers a service's history to a new subscriber only
    /// when the publisher updates its connections.
    Connect,
}

/// How the loop hands weights to the actors (the binary passes
/// [`crate::data::replay_client::publish_weights`] and
/// [`mmrl_shared::ipc::WeightsSender::deliver_history`]; tests record them).
pub type PublishFn<'a> = dyn FnMut(WeightsOut<'_>) -> Result<(), ReplayError> + 'a;

/// The checkpoint folder of a run directory.
pub fn checkpoint_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints").join("latest")
}

/// The folder of the checkpoint kept for good at `updates` (`learner.run.keep_checkpoint_every`).
pub fn kept_checkpoint_dir(run_dir: &Path, updates: u64) -> PathBuf {
    run_dir
        .join("checkpoints")
        .join(format!("updates-{updates}"))
}

/// The file of a run directory that counts the learner's starts.
const LEARNER_STARTS_FILE: &str = "learner-starts";

/// Counts this start of the learner in `run_dir` and returns its number (1 for the first):
/// `WeightsHeader::learner_start` of every version it publishes. Written before the first
/// publish (`.tmp`, then renamed), so a learner that dies later still counted its start.
pub fn next_learner_start(run_dir: &Path) -> Result<u32, RunError> {
    let path = run_dir.join(LEARNER_STARTS_FILE);
    let io = |detail: String| RunError::LearnerStarts {
        path: path.display().to_string(),
        detail,
    };
    let before = match std::fs::read_to_string(&path) {
        Ok(text) => text
            .trim()
            .parse::<u32>()
            .map_err(|_| io(format!("holds {:?}, not a number", text.trim())))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => return Err(io(e.to_string())),
    };
    let start = before.saturating_add(1);
    let tmp = run_dir.join(format!("{LEARNER_STARTS_FILE}.tmp"));
    std::fs::write(&tmp, format!("{start}\n")).map_err(|e| io(e.to_string()))?;
    std::fs::rename(&tmp, &path).map_err(|e| io(e.to_string()))?;
    Ok(start)
}

/// Policy version of the weights taken after `updates` updates: versions count publishes
/// from 1 and derive from the update counter, so a resumed learner numbers its versions
/// again from its checkpoint's (its `learner_start` tells them from its predecessor's).
pub fn policy_version(updates: u64, publish_every: u64) -> u64 {
    updates / publish_every.max(1) + 1
}

/// Where the loop's rows go: `metrics.csv`, opened at the first row (its header is the
/// loop's columns and the agent's metric names).
struct MetricsWriter {
    path: PathBuf,
    action_repeat: u32,
    log: Option<CsvLog>,
}

impl MetricsWriter {
    fn open(run_dir: &Path, action_repeat: u32) -> Result<Self, RunError> {
        std::fs::create_dir_all(run_dir).map_err(|source| RunError::Io {
            path: run_dir.display().to_string(),
            source,
        })?;
        Ok(MetricsWriter {
            path: run_dir.join("metrics.csv"),
            action_repeat,
            log: None,
        })
    }

    fn row(&mut self, columns: &[(&str, f64)]) -> Result<(), RunError> {
        let log = match &mut self.log {
            Some(log) => log,
            None => {
                let header: Vec<&str> = columns.iter().map(|(k, _)| *k).collect();
                self.log.insert(CsvLog::open(
                    &self.path,
                    &header,
                    METRICS_RENAMED,
                    self.action_repeat,
                )?)
            }
        };
        let values: Vec<String> = columns.iter().map(|(_, v)| format!("{v}")).collect();
        Ok(log.write_row(&values)?)
    }
}

/// `metrics.csv` columns of earlier builds and their names now (a resumed run's file is
/// rewritten under the new header, [`CsvLog::open`]).
const METRICS_RENAMED: &[(&str, &str)] = &[
    ("update", "train/update"),
    ("updates_per_s", "perf/updates_per_s"),
    ("batch_wait_s", "perf/batch_wait_s"),
    ("batch_wait_share", "perf/batch_wait_share"),
    ("policy_version", "train/policy_version"),
    ("env_steps", metrics::AGENT_STEP),
    ("unix_s", "perf/unix_s"),
    ("replay_size", "replay/size"),
    ("replay_samples", "replay/samples"),
    ("replay_sample_waits", "replay/sample_waits"),
    ("replay_insert_waits", "replay/insert_waits"),
    ("replay_rejected", "replay/rejected"),
    ("critic_loss", "losses/critic_loss"),
    ("actor_loss", "losses/actor_loss"),
    ("q1_mean", "train/q1_mean"),
    ("q2_mean", "train/q2_mean"),
    ("target_q_mean", "train/target_q_mean"),
    ("critic_grad_norm", "train/critic_grad_norm"),
    ("actor_grad_norm", "train/actor_grad_norm"),
    ("entropy", "train/entropy"),
    ("alpha", "train/alpha"),
    ("reward_mean", "train/reward_mean"),
    ("std", "train/exploration_std"),
    ("sac/critic_loss", "losses/critic_loss"),
    ("sac/actor_loss", "losses/actor_loss"),
    ("sac/q1_mean", "train/q1_mean"),
    ("sac/target_q_mean", "train/target_q_mean"),
    ("sac/critic_grad_norm", "train/critic_grad_norm"),
    ("sac/actor_grad_norm", "train/actor_grad_norm"),
    ("sac/entropy", "train/entropy"),
    ("sac/alpha", "train/alpha"),
    ("sac/reward_mean", "train/reward_mean"),
    ("repr/image_nll", "losses/image_nll"),
    ("repr/proprio_nll", "losses/proprio_nll"),
    ("repr/image_nce", "losses/image_nce"),
    ("repr/proprio_nce", "losses/proprio_nce"),
    ("repr/reward_nll", "losses/reward_nll"),
    ("repr/kl", "train/kl"),
    ("repr/kl_loss", "losses/kl_loss"),
    ("repr/loss", "losses/model_loss"),
    ("repr/posterior_std", "train/posterior_std"),
    ("repr/grad_norm", "train/model_grad_norm"),
    ("repr/image_temperature", "train/image_temperature"),
    ("repr/proprio_temperature", "train/proprio_temperature"),
    ("imag/actor_loss", "losses/actor_loss"),
    ("imag/return_mean", "train/imagined_return_mean"),
    ("imag/reward_mean", "train/imagined_reward_mean"),
    ("imag/entropy", "train/entropy"),
    ("imag/action_std", "train/imagined_action_std"),
    ("imag/actor_grad_norm", "train/actor_grad_norm"),
    ("imag/value_loss", "losses/value_loss"),
    ("imag/value_fit", "train/value_fit"),
    ("imag/value_mean", "train/value_mean"),
    ("imag/slow_value_mean", "train/slow_value_mean"),
    ("imag/value_grad_norm", "train/value_grad_norm"),
];

/// The run's environment as the loop needs it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunEnv {
    /// The EnvSpec's layout hash (published with the weights).
    pub layout_hash: u64,
    /// Env steps per agent step, for the `frame` column.
    pub action_repeat: u32,
}

/// Runs updates until `stop` is set or `max_updates` is reached, then checkpoints.
pub fn train(
    agent: &mut dyn Agent,
    source: &mut dyn BatchSource,
    publish: &mut PublishFn<'_>,
    config: &RunConfig,
    env: RunEnv,
    run_dir: &Path,
    stop: &AtomicBool,
) -> Result<RunSummary, RunError> {
    let mut metrics = MetricsWriter::open(run_dir, env.action_repeat)?;
    let learner_start = next_learner_start(run_dir)?;
    let layout_hash = agent.actor_layout_hash();
    let mut summary = RunSummary {
        updates: agent.updates(),
        published: 0,
        policy_version: 0,
        batch_wait_s: 0.0,
        update_s: 0.0,
    };
    let mut window: Vec<(&'static str, f64)> = Vec::new();
    let (mut window_updates, mut window_wait, mut window_start) = (0u64, 0.0f64, Instant::now());
    let publish_now = |publish: &mut PublishFn<'_>,
                       agent: &dyn Agent,
                       summary: &mut RunSummary,
                       env_steps: u64|
     -> Result<(), RunError> {
        let version = policy_version(agent.updates(), config.publish_every);
        let weights = agent.actor_weights()?;
        publish(WeightsOut::Publish(
            &weights,
            WeightsVersion {
                learner_start,
                version,
                learner_step: agent.updates(),
                layout_hash,
                env_layout_hash: env.layout_hash,
                env_steps,
            },
        ))?;
        summary.published += 1;
        summary.policy_version = version;
        Ok(())
    };
    publish_now(publish, agent, &mut summary, source.env_steps())?;
    while !stop.load(Ordering::Relaxed)
        && (config.max_updates == 0 || agent.updates() < config.max_updates)
    {
        let wait_start = Instant::now();
        let batch = match source.next_batch() {
            Ok(batch) => batch,
            // Told to stop while waiting: leave the loop and write the final checkpoint.
            Err(ReplayError::Stopped) => break,
            Err(e) => return Err(e.into()),
        };
        let waited = wait_start.elapsed().as_secs_f64();
        agent.set_env_steps(source.env_steps());
        let update_start = Instant::now();
        let values = agent.update(&batch)?;
        summary.update_s += update_start.elapsed().as_secs_f64();
        summary.batch_wait_s += waited;
        window_wait += waited;
        window_updates += 1;
        if window.is_empty() {
            window = values.iter().map(|(k, _)| (*k, 0.0)).collect();
        }
        for (slot, (_, value)) in window.iter_mut().zip(&values) {
            slot.1 += value;
        }
        let updates = agent.updates();
        summary.updates = updates;
        if updates.is_multiple_of(config.publish_every) {
            publish_now(publish, agent, &mut summary, source.env_steps())?;
        } else {
            publish(WeightsOut::Connect)?;
        }
        if config.checkpoint_every > 0 && updates.is_multiple_of(config.checkpoint_every) {
            // A failed checkpoint (a full disk, say) is reported and training goes on: the
            // previous checkpoint is left intact by `write_checkpoint`.
            if let Err(err) = agent.save(&checkpoint_dir(run_dir)) {
                tracing::error!(updates, %err, "learner/checkpoint_failed: the previous checkpoint stays");
            }
        }
        if config.keep_checkpoint_every > 0 && updates.is_multiple_of(config.keep_checkpoint_every)
        {
            let kept = kept_checkpoint_dir(run_dir, updates);
            if let Err(err) = agent.save(&kept) {
                tracing::error!(updates, %err, dir = %kept.display(), "learner/checkpoint_failed: a kept checkpoint");
            }
        }
        if updates.is_multiple_of(config.metrics_every) {
            let elapsed = window_start.elapsed().as_secs_f64();
            let n = window_updates.max(1) as f64;
            let agent_steps = source.env_steps();
            let replay = source.replay_stats().unwrap_or_default();
            let row: Vec<(&str, f64)> = [
                (metrics::AGENT_STEP, agent_steps as f64),
                (
                    metrics::FRAME,
                    metrics::frames(agent_steps, env.action_repeat) as f64,
                ),
                ("train/update", updates as f64),
                ("train/policy_version", summary.policy_version as f64),
                (
                    "perf/updates_per_s",
                    window_updates as f64 / elapsed.max(1e-9),
                ),
                ("perf/batch_wait_s", window_wait),
                ("perf/batch_wait_share", window_wait / elapsed.max(1e-9)),
                (
                    "perf/unix_s",
                    std::time::SystemTime::now()
                        .duration_since(std::time::UNIX_EPOCH)
                        .map_or(0.0, |d| d.as_secs_f64()),
                ),
                ("replay/size", replay.size as f64),
                ("replay/samples", replay.samples as f64),
                ("replay/sample_waits", replay.sample_waits as f64),
                ("replay/insert_waits", replay.insert_waits as f64),
                ("replay/rejected", replay.rejected as f64),
            ]
            .into_iter()
            .chain(window.iter().map(|(k, v)| (*k, v / n)))
            .collect();
            metrics.row(&row)?;
            tracing::info!(updates, updates_per_s = row[4].1, "metrics window");
            window.clear();
            (window_updates, window_wait, window_start) = (0, 0.0, Instant::now());
        }
    }
    agent.save(&checkpoint_dir(run_dir))?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::merl::MerlAgent;
    use crate::config::MerlConfig;
    use crate::data::synthetic::SyntheticSource;
    use tch::Device;

    #[test]
    fn loop_writes_metrics_publishes_checkpoints_and_resumes() {
        tch::set_num_threads(1);
        let mut merl = MerlConfig::default();
        merl.network.mlp.hidden_dim = 16;
        merl.network.mlp.layers = 2;
        merl.network.fusion.latent_dim = 8;
        merl.ddpg.batch_size = 4;
        let mut source = SyntheticSource::new(Default::default(), 64, 4, 1);
        let dims = source.task.dims();
        let mut agent = MerlAgent::new(&merl, &dims, Device::Cpu, 1).unwrap();
        let run_dir = std::env::temp_dir().join(format!("mmrl-run-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&run_dir);
        let config = RunConfig {
            publish_every: 3,
            checkpoint_every: 5,
            keep_checkpoint_every: 2,
            metrics_every: 2,
            max_updates: 6,
            ..Default::default()
        };
        let mut versions = Vec::new();
        let expected_len = agent.actor_weights().unwrap().len();
        let mut connects = 0;
        let mut publish = |out: WeightsOut<'_>| {
            match out {
                WeightsOut::Publish(weights, version) => {
                    assert_eq!(weights.len(), expected_len);
                    assert_eq!(version.learner_start, 1, "the run's first learner start");
                    versions.push(version.version);
                }
                WeightsOut::Connect => connects += 1,
            }
            Ok(())
        };
        let stop = AtomicBool::new(false);
        let summary = train(
            &mut agent,
            &mut source,
            &mut publish,
            &config,
            RunEnv {
                layout_hash: 7,
                action_repeat: 2,
            },
            &run_dir,
            &stop,
        )
        .unwrap();
        assert_eq!(summary.updates, 6);
        assert_eq!(versions, vec![1, 2, 3]);
        // Between publishes, after every update, new subscribers get the newest weights.
        assert_eq!(connects, 4, "updates 1, 2, 4 and 5");
        let csv = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 4, "{csv}");
        assert!(
            lines[0].starts_with(
                "agent_step,frame,train/update,train/policy_version,perf/updates_per_s"
            ) && lines[0].contains("losses/critic_loss"),
            "{csv}"
        );
        let last: Vec<&str> = lines[3].split(',').collect();
        let steps: f64 = last[0].parse().unwrap();
        assert_eq!(
            last[1].parse::<f64>().unwrap(),
            2.0 * steps,
            "frames at repeat 2"
        );
        assert_eq!(last[2], "6");
        // Kept for good every 2 updates, each one loadable.
        for updates in [2, 4, 6] {
            assert!(
                kept_checkpoint_dir(&run_dir, updates)
                    .join("agent.safetensors")
                    .is_file(),
                "updates-{updates} missing"
            );
        }
        assert!(!kept_checkpoint_dir(&run_dir, 3).exists());
        let mut early = MerlAgent::new(&merl, &dims, Device::Cpu, 5).unwrap();
        early.load(&kept_checkpoint_dir(&run_dir, 2)).unwrap();
        assert_eq!(early.updates(), 2);
        // Resume: a fresh agent loads the checkpoint and goes on to 8, appending rows.
        let mut resumed = MerlAgent::new(&merl, &dims, Device::Cpu, 99).unwrap();
        resumed.load(&checkpoint_dir(&run_dir)).unwrap();
        assert_eq!(resumed.updates(), 6);
        let config = RunConfig {
            max_updates: 8,
            ..config
        };
        let mut count = 0;
        let mut publish = |out: WeightsOut<'_>| {
            if let WeightsOut::Publish(_, version) = out {
                assert!(version.version >= 3);
                // The versions after the checkpoint come again, from another start.
                assert_eq!(version.learner_start, 2, "the resumed learner's start");
                count += 1;
            }
            Ok(())
        };
        train(
            &mut resumed,
            &mut source,
            &mut publish,
            &config,
            RunEnv {
                layout_hash: 7,
                action_repeat: 2,
            },
            &run_dir,
            &stop,
        )
        .unwrap();
        let csv = std::fs::read_to_string(run_dir.join("metrics.csv")).unwrap();
        assert_eq!(csv.lines().count(), 5, "one header, rows at 2, 4, 6, 8");
        assert!(count >= 1);
        // A stop flag ends the loop at once, still checkpointing.
        stop.store(true, Ordering::Relaxed);
        let summary = train(
            &mut resumed,
            &mut source,
            &mut |_| Ok(()),
            &config,
            RunEnv {
                layout_hash: 7,
                action_repeat: 2,
            },
            &run_dir,
            &stop,
        )
        .unwrap();
        assert_eq!(summary.updates, 8);
        std::fs::remove_dir_all(&run_dir).unwrap();
    }

    #[test]
    fn learner_starts_are_counted_in_the_run_directory_and_a_garbled_count_is_refused() {
        let run_dir =
            std::env::temp_dir().join(format!("mmrl-learner-starts-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&run_dir);
        std::fs::create_dir_all(&run_dir).unwrap();
        assert_eq!(next_learner_start(&run_dir).unwrap(), 1);
        assert_eq!(next_learner_start(&run_dir).unwrap(), 2);
        assert_eq!(next_learner_start(&run_dir).unwrap(), 3);
        std::fs::write(run_dir.join(LEARNER_STARTS_FILE), "three").unwrap();
        let err = next_learner_start(&run_dir).unwrap_err().to_string();
        assert!(
            err.contains(LEARNER_STARTS_FILE) && err.contains("three"),
            "{err}"
        );
        std::fs::remove_dir_all(&run_dir).unwrap();
    }
}
