//! What the launcher watches of a running run and writes down: the episodes and replay
//! stats the processes publish (iceoryx2 subscribers), the learner's update count (its
//! `metrics.csv`), the run directory's `episodes.csv`, `eval.csv` and `progress.csv`, and
//! the console's progress line.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use mmrl_shared::ipc::{EpisodeSubscriber, ReplayStatsSubscriber, RunIpc};
use mmrl_shared::metrics::{self, CsvLog};
use mmrl_shared::validate::{REJECTION_KINDS, Rejection};
use mmrl_shared::wire::{EpisodeStats, ReplayStats};

use super::Run;
use crate::resume::{self, EvalPoint};

/// The run's telemetry as the launcher keeps it.
pub struct Monitor {
    /// The subscribers to `episodes` and `replay_stats` (None once closed).
    ports: Option<(EpisodeSubscriber, ReplayStatsSubscriber)>,
    episodes_csv: CsvLog,
    /// The learning curve, one row per evaluation round as it completes.
    eval_csv: CsvLog,
    /// One row per replay-stats sample: the run's throughput timeline.
    progress_csv: CsvLog,
    /// Env steps per agent step (the run's spec file), for the `frame` columns.
    action_repeat: u32,
    /// Training episodes finished (a resumed run's earlier ones included).
    pub episodes: u64,
    /// Returns of the training episodes played before the first weights arrived.
    pub train_returns_random: Vec<f64>,
    /// The newest policy version a training episode was played with.
    pub max_train_version: u64,
    eval_rounds: BTreeMap<u64, Vec<EpisodeStats>>,
    /// Every completed evaluation round.
    pub eval_points: Vec<EvalPoint>,
    eval_episodes_per_round: u64,
    /// The newest replay stats.
    pub replay: Option<ReplayStats>,
    /// A resumed run's env steps until its replay reports (0 for a new run): what the rows
    /// written before that report are stamped with.
    env_steps_before: u64,
    /// The learner's updates (the last row of its `metrics.csv`).
    pub updates: u64,
    started: Instant,
    /// (when, env steps, updates) at the last progress line.
    last_line: (Instant, u64, u64),
}

impl Monitor {
    /// Subscribes to the run's episodes and replay stats and opens its CSVs for appending
    /// (a resumed run's rows go on after the earlier ones; each header once). `started`:
    /// the run's clock (a resumed run's goes on from its earlier wall time).
    pub fn open(run: &Run, ipc: &RunIpc, started: Instant) -> Result<Monitor> {
        let ports = Some((ipc.episode_subscriber()?, ipc.replay_stats_subscriber()?));
        let (_, action_repeat) =
            mmrl_shared::spec_file::SpecFile::read_with_repeat(&run.spec_path())
                .context("reading the run's spec file")?;
        let open = |name: &str, header: &[&str], renamed: &[(&str, &str)]| {
            CsvLog::open(&run.dir.join(name), header, renamed, action_repeat)
                .with_context(|| format!("opening {name}"))
        };
        let episodes_csv = open(
            "episodes.csv",
            &resume::EPISODES_HEADER,
            resume::EPISODES_RENAMED,
        )?;
        let reasons: Vec<String> = (0..REJECTION_KINDS)
            .map(|code| Rejection::name_of(code).to_string())
            .collect();
        let progress_header: Vec<String> = resume::PROGRESS_HEADER
            .iter()
            .map(|c| (*c).to_string())
            .chain(reasons.iter().map(|reason| format!("replay/{reason}")))
            .collect();
        let progress_renamed = resume::progress_renamed(&reasons);
        let progress_csv = open(
            "progress.csv",
            &progress_header
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
            &progress_renamed
                .iter()
                .map(|(old, new)| (old.as_str(), new.as_str()))
                .collect::<Vec<_>>(),
        )?;
        let eval_csv = open("eval.csv", &resume::EVAL_HEADER, resume::EVAL_RENAMED)?;
        let earlier = if run.resumed {
            resume::Earlier::read(&run.dir)
        } else {
            resume::Earlier::default()
        };
        let eval_episodes_per_round = u64::from(run.file.eval.episodes.max(1));
        if run.resumed {
            println!(
                "mmrl: resuming (launch {}) after {:.0} s, {} episodes and {} evaluation rounds; the learner and the replay restore their newest checkpoints",
                run.launch,
                started.elapsed().as_secs_f64(),
                earlier.train_episodes,
                earlier.eval_points.len()
            );
        }
        Ok(Monitor {
            ports,
            episodes_csv,
            eval_csv,
            progress_csv,
            action_repeat,
            episodes: earlier.train_episodes,
            train_returns_random: earlier.train_returns_random,
            max_train_version: earlier.max_train_version,
            eval_rounds: BTreeMap::new(),
            eval_points: earlier.eval_points,
            eval_episodes_per_round,
            replay: None,
            env_steps_before: if run.resumed {
                resume::env_steps(&run.dir)
            } else {
                0
            },
            updates: 0,
            started,
            last_line: (Instant::now(), 0, 0),
        })
    }

    /// The run's env steps: the replay's insert count (or a resumed run's count before its
    /// replay reports).
    pub fn env_steps(&self) -> u64 {
        self.replay.map_or(self.env_steps_before, |s| s.inserts)
    }

    /// Seconds on the run's clock.
    pub fn wall_seconds(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// Takes every episode and replay-stats sample that arrived and writes their rows.
    pub fn receive(&mut self) -> Result<()> {
        let Some((episodes_in, stats_in)) = &self.ports else {
            return Ok(());
        };
        // Both are small `Copy` records: taken out first, recorded after.
        let episodes: Vec<EpisodeStats> =
            std::iter::from_fn(|| episodes_in.receive().ok().flatten().map(|s| *s)).collect();
        let stats: Vec<ReplayStats> =
            std::iter::from_fn(|| stats_in.receive().ok().flatten().map(|s| *s)).collect();
        for episode in &episodes {
            self.record(episode)?;
        }
        for sample in stats {
            self.record_replay(sample)?;
        }
        Ok(())
    }

    /// Closes the subscribers (before the run's shared-memory files are removed); what is
    /// recorded stays for the report.
    pub fn close(&mut self) {
        self.ports = None;
    }

    /// Reads the learner's update count from its `metrics.csv`.
    pub fn read_updates(&mut self, run_dir: &Path) {
        if let Some(updates) = learner_updates(run_dir) {
            self.updates = updates;
        }
    }

    /// Keeps the newest replay stats and appends them to `progress.csv`.
    fn record_replay(&mut self, stats: ReplayStats) -> Result<()> {
        self.replay = Some(stats);
        let unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let mut row = vec![
            stats.inserts.to_string(),
            metrics::frames(stats.inserts, self.action_repeat).to_string(),
            format!("{unix_s:.3}"),
            format!("{:.3}", self.started.elapsed().as_secs_f64()),
            stats.size.to_string(),
            stats.samples.to_string(),
            stats.insert_waits.to_string(),
            stats.sample_waits.to_string(),
            stats.rejected.to_string(),
            self.updates.to_string(),
        ];
        // Per reason (`replay/dropped_nan_reward`, ...), so a refused step shows in the
        // run's files.
        row.extend(
            stats.rejected_by_reason[..REJECTION_KINDS]
                .iter()
                .map(u64::to_string),
        );
        self.progress_csv
            .write_row(&row)
            .context("writing progress.csv")
    }

    fn record(&mut self, stats: &EpisodeStats) -> Result<()> {
        let env_steps = self.env_steps();
        let frames = metrics::frames(env_steps, self.action_repeat);
        let row = vec![
            env_steps.to_string(),
            frames.to_string(),
            format!("{:.3}", self.started.elapsed().as_secs_f64()),
            stats.actor.to_string(),
            stats.env_slot.to_string(),
            stats.episode.to_string(),
            stats.eval.to_string(),
            stats.policy_version.to_string(),
            stats.length.to_string(),
            format!("{:.6}", stats.episode_return),
            stats.success.to_string(),
        ];
        self.episodes_csv
            .write_row(&row)
            .context("writing episodes.csv")?;
        if stats.eval == 1 {
            let round = self.eval_rounds.entry(stats.policy_version).or_default();
            round.push(*stats);
            if round.len() as u64 == self.eval_episodes_per_round {
                let n = round.len() as f64;
                let point = EvalPoint {
                    version: stats.policy_version,
                    env_steps,
                    mean_return: round.iter().map(|e| e.episode_return).sum::<f64>() / n,
                    success_rate: round.iter().map(|e| f64::from(e.success)).sum::<f64>() / n,
                };
                let row = vec![
                    point.env_steps.to_string(),
                    frames.to_string(),
                    point.version.to_string(),
                    format!("{:.6}", point.mean_return),
                    format!("{:.4}", point.success_rate),
                ];
                self.eval_csv.write_row(&row).context("writing eval.csv")?;
                self.eval_points.push(point);
            }
        } else {
            self.episodes += 1;
            self.max_train_version = self.max_train_version.max(stats.policy_version);
            if stats.policy_version == 0 {
                self.train_returns_random.push(stats.episode_return);
            }
        }
        Ok(())
    }

    /// The console's progress line (rates since the previous line), e.g. `[   60s] env
    /// steps 1200 (20/s) | updates 300 (5.0/s) | …`.
    pub fn progress_line(&mut self, max_env_steps: u64, max_seconds: f64) -> String {
        let (then, steps_then, updates_then) = self.last_line;
        let dt = then.elapsed().as_secs_f64().max(1e-9);
        let steps = self.env_steps();
        let eval = self.eval_points.last().map_or("-".to_string(), |p| {
            format!(
                "{:.1} (success {:.2}, v{})",
                p.mean_return, p.success_rate, p.version
            )
        });
        let steps_per_s = (steps - steps_then.min(steps)) as f64 / dt;
        let budget = crate::progress::BudgetProgress::of(
            steps,
            max_env_steps,
            self.started.elapsed(),
            max_seconds,
            steps_per_s,
        );
        self.last_line = (Instant::now(), steps, self.updates);
        format!(
            "[{:>6.0}s] env steps {} ({:.0}/s) | updates {} ({:.1}/s) | episodes {} | eval return {} | replay size {} | {}",
            self.started.elapsed().as_secs_f64(),
            steps,
            steps_per_s,
            self.updates,
            (self.updates - updates_then.min(self.updates)) as f64 / dt,
            self.episodes,
            eval,
            self.replay.map_or(0, |s| s.size),
            budget.describe(),
        )
    }
}

/// Reads the `train/update` column of the last row of `metrics.csv`.
fn learner_updates(run_dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(run_dir.join("metrics.csv")).ok()?;
    let mut lines = text.lines();
    let header = lines.next()?;
    let column = header.split(',').position(|c| c == "train/update")?;
    let last = text.lines().last()?;
    last.split(',')
        .nth(column)?
        .parse::<f64>()
        .ok()
        .map(|v| v as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_update_count_is_the_last_row_of_the_learner_metrics() {
        let dir = std::env::temp_dir().join(format!("mmrl-monitor-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(learner_updates(&dir), None, "no metrics.csv yet");
        std::fs::write(
            dir.join("metrics.csv"),
            "agent_step,frame,train/update,losses/critic_loss\n10,20,100,0.5\n20,40,200.0,0.4\n",
        )
        .unwrap();
        assert_eq!(learner_updates(&dir), Some(200));
        std::fs::write(dir.join("metrics.csv"), "agent_step,loss\n1,2\n").unwrap();
        assert_eq!(learner_updates(&dir), None, "no update column");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
