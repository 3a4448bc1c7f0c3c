//! The learner's update loop: batches from a [`BatchSource`] (of the kind its agent
//! samples, [`crate::agent::Agent::sampling`]), one agent update each,
//! actor weights published every `publish_every` updates through one publish function,
//! a checkpoint every `checkpoint_every` updates (a failed one is logged and training
//! goes on) and when told to stop (a failure then is the loop's error), and one
//! `metrics.csv` row per `metrics_every` updates (updates/s, time waiting for batches,
//! policy version, env steps, the replay's stats, and window means of the agent's
//! metrics: losses, Q means, gradient norms, σ).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::agent::{Agent, AgentError};
use crate::config::RunConfig;
use crate::replay_client::{BatchSource, ReplayError, WeightsVersion};

/// Why the loop stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The agent failed (an update, a save or a load).
    #[error(transparent)]
    Agent(#[from] AgentError),
    /// Getting batches from the replay or publishing weights failed.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// Creating or writing `metrics.csv` (or its folder) failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The metrics file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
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
/// [`crate::replay_client::publish_weights`] and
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

/// Policy version of the weights taken after `updates` updates: versions count publishes
/// from 1 and survive a resume (they derive from the update counter).
pub fn policy_version(updates: u64, publish_every: u64) -> u64 {
    updates / publish_every.max(1) + 1
}

struct MetricsWriter {
    path: PathBuf,
    file: std::fs::File,
    wrote_header: bool,
}

impl MetricsWriter {
    fn open(run_dir: &Path) -> Result<Self, RunError> {
        let path = run_dir.join("metrics.csv");
        let io = |source| RunError::Io {
            path: path.display().to_string(),
            source,
        };
        std::fs::create_dir_all(run_dir).map_err(io)?;
        let existing = path.metadata().map(|m| m.len() > 0).unwrap_or(false);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io)?;
        Ok(MetricsWriter {
            path,
            file,
            wrote_header: existing,
        })
    }

    fn row(&mut self, columns: &[(&str, f64)]) -> Result<(), RunError> {
        let io = |source| RunError::Io {
            path: self.path.display().to_string(),
            source,
        };
        if !self.wrote_header {
            let header: Vec<&str> = columns.iter().map(|(k, _)| *k).collect();
            writeln!(self.file, "{}", header.join(",")).map_err(io)?;
            self.wrote_header = true;
        }
        let values: Vec<String> = columns.iter().map(|(_, v)| format!("{v}")).collect();
        writeln!(self.file, "{}", values.join(",")).map_err(io)?;
        self.file.flush().map_err(io)
    }
}

/// Runs updates until `stop` is set or `max_updates` is reached, then checkpoints.
pub fn train(
    agent: &mut dyn Agent,
    source: &mut dyn BatchSource,
    publish: &mut PublishFn<'_>,
    config: &RunConfig,
    env_layout_hash: u64,
    run_dir: &Path,
    stop: &AtomicBool,
) -> Result<RunSummary, RunError> {
    let mut metrics = MetricsWriter::open(run_dir)?;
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
                version,
                learner_step: agent.updates(),
                layout_hash,
                env_layout_hash,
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
            let mut row: Vec<(&str, f64)> = vec![
                ("update", updates as f64),
                ("updates_per_s", window_updates as f64 / elapsed.max(1e-9)),
                ("batch_wait_s", window_wait),
                ("batch_wait_share", window_wait / elapsed.max(1e-9)),
                ("policy_version", summary.policy_version as f64),
                ("env_steps", source.env_steps() as f64),
                (
                    "unix_s",
                    std::time::SystemTime::now()
                        .duration_since(std::time::UNIX_EPOCH)
                        .map_or(0.0, |d| d.as_secs_f64()),
                ),
            ];
            let replay = source.replay_stats().unwrap_or_default();
            row.extend([
                ("replay_size", replay.size as f64),
                ("replay_samples", replay.samples as f64),
                ("replay_sample_waits", replay.sample_waits as f64),
                ("replay_insert_waits", replay.insert_waits as f64),
                ("replay_rejected", replay.rejected as f64),
            ]);
            row.extend(window.iter().map(|(k, v)| (*k, v / n)));
            metrics.row(&row)?;
            tracing::info!(updates, updates_per_s = row[1].1, "metrics window");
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
    use crate::config::MerlConfig;
    use crate::merl::MerlAgent;
    use crate::synthetic::SyntheticSource;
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
            7,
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
            lines[0].starts_with("update,updates_per_s,batch_wait_s")
                && lines[0].contains("critic_loss")
        );
        assert!(lines[3].starts_with("6,"));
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
                count += 1;
            }
            Ok(())
        };
        train(
            &mut resumed,
            &mut source,
            &mut publish,
            &config,
            7,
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
            7,
            &run_dir,
            &stop,
        )
        .unwrap();
        assert_eq!(summary.updates, 8);
        std::fs::remove_dir_all(&run_dir).unwrap();
    }
}
