//! `ReplayConfig`: every setting of the replay server's table, rate limiter, batch workers
//! and checkpoints, with defaults from the MERL / DrQ-v2 papers (capacity 10^6, 3-step
//! returns, 4000 seed frames at action repeat 2 = 2000 agent steps before sampling).

use serde::{Deserialize, Serialize};

/// How items are chosen for a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SelectorKind {
    /// Uniform over transitions (every sampleable step equally likely).
    Uniform,
    /// Proportional to `priority^priority_exponent` (sum tree); new items get the largest
    /// priority seen so far.
    Prioritized,
    /// Oldest items first (batch position k gets the k-th oldest).
    Fifo,
    /// Newest items first (batch position k gets the k-th newest).
    Lifo,
}

/// Reverb's rate limiter: `min_size_to_sample` plus an optional samples-per-insert ratio
/// held within an error buffer. Inserts and samples count items (sampleable steps).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RateLimiterConfig {
    /// Items the table must hold before any sample is served (DrQ-v2: 4000 seed frames at
    /// action repeat 2).
    pub min_size_to_sample: u64,
    /// Target samples per inserted item; `None` leaves only the min-size rule (Reverb's
    /// `MinSize` limiter, what DrQ-v2 and MERL do).
    pub samples_per_insert: Option<f64>,
    /// How far `inserts × samples_per_insert − samples` may stray from its value at
    /// `min_size_to_sample`, in samples, either way. Must be at least
    /// `max(1, samples_per_insert)` and at least the largest batch, or the two sides can
    /// deadlock.
    pub error_buffer: f64,
    /// Longest an insert waits for the limiter before the call returns a timeout (the
    /// server then retries; actors are held by backpressure meanwhile), in milliseconds.
    pub insert_timeout_ms: u64,
}

impl Default for RateLimiterConfig {
    fn default() -> Self {
        RateLimiterConfig {
            min_size_to_sample: 2000,
            samples_per_insert: None,
            error_buffer: 1.0e4,
            insert_timeout_ms: 1000,
        }
    }
}

/// Checkpoint settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    /// Folder of the checkpoint files (`runs/<run-id>/replay` by the launcher); `None`
    /// turns checkpoints off.
    pub dir: Option<std::path::PathBuf>,
    /// Seconds between incremental checkpoints (one more is written on SIGTERM).
    pub period_s: f64,
    /// Seconds between appends of the insert journal (each fsynced; see
    /// `replay-server/src/journal.rs`): a killed server loses at most the steps of the last
    /// period and of the append in flight, not everything since its last checkpoint. 0
    /// turns the journal off.
    pub journal_period_s: f64,
    /// Restore the newest complete checkpoint found in `dir` on start (torn files are
    /// skipped; a checkpoint of another table layout is an error). When false, or when no
    /// complete checkpoint is found, the table starts empty and the old files are removed.
    pub restore: bool,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        CheckpointConfig {
            dir: None,
            period_s: 300.0,
            journal_period_s: 0.25,
            restore: true,
        }
    }
}

/// The replay server's configuration (the `[replay]` table of the run config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Steps the table holds at most (MERL: 10^6).
    pub capacity: u64,
    /// Bytes the table's storage may take at most (frames, vectors, per-step metadata and
    /// selector); the step capacity shrinks to fit (logged). 8 GiB holds about 390 000
    /// steps of 84×84×3 frames; raise it on hosts with the memory for the papers' 10^6.
    pub byte_budget: u64,
    /// Longest n-step window a transition request may ask for; a step becomes sampleable
    /// once this many later steps exist or its episode ended (MERL: 3).
    pub n_step: u32,
    /// How items are selected.
    pub selector: SelectorKind,
    /// Items are removed after this many samples; 0 means never.
    pub max_times_sampled: u32,
    /// Prioritized selector: exponent α applied to priorities sent by the learner.
    pub priority_exponent: f64,
    /// Prioritized selector: exponent β of the importance weights (`priority_weight`).
    pub importance_exponent: f64,
    /// The rate limiter.
    pub rate_limiter: RateLimiterConfig,
    /// Threads that assemble one batch (rows are split between them); 0 means every core.
    pub workers: usize,
    /// Batches a learner keeps requested ahead: the server holds up to 4 × this many
    /// requests (waiting for the limiter or queued) and assembles each, in arrival order,
    /// straight into its loaned response, so a learner with this many requests in flight
    /// finds the next batch ready while it trains on the last.
    pub prefetch: usize,
    /// Seed of the selectors' random numbers.
    pub seed: u64,
    /// Checkpoints.
    pub checkpoint: CheckpointConfig,
    /// Seconds between published (and logged) stats.
    pub stats_period_s: f64,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            capacity: 1_000_000,
            byte_budget: 8 << 30,
            n_step: 3,
            selector: SelectorKind::Uniform,
            max_times_sampled: 0,
            priority_exponent: 0.6,
            importance_exponent: 0.4,
            rate_limiter: RateLimiterConfig::default(),
            workers: 0,
            prefetch: crate::wire::DEFAULT_PREFETCH,
            seed: 0,
            checkpoint: CheckpointConfig::default(),
            stats_period_s: 10.0,
        }
    }
}

impl ReplayConfig {
    /// Worker threads to use (`workers`, or every core when 0).
    pub fn worker_count(&self) -> usize {
        if self.workers > 0 {
            self.workers
        } else {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_values_and_parse_from_empty_toml() {
        let config: ReplayConfig = toml::from_str("").unwrap();
        assert_eq!(config, ReplayConfig::default());
        assert_eq!(config.capacity, 1_000_000);
        assert_eq!(config.n_step, 3);
        assert_eq!(config.rate_limiter.min_size_to_sample, 2000);
    }

    #[test]
    fn unknown_fields_are_refused_by_name() {
        let err = toml::from_str::<ReplayConfig>("capacty = 5")
            .unwrap_err()
            .to_string();
        assert!(err.contains("capacty"), "{err}");
        let err = toml::from_str::<ReplayConfig>("[rate_limiter]\nmin_size = 5")
            .unwrap_err()
            .to_string();
        assert!(err.contains("min_size"), "{err}");
    }

    #[test]
    fn selector_and_limiter_parse() {
        let config: ReplayConfig = toml::from_str(
            "selector = \"prioritized\"\n[rate_limiter]\nsamples_per_insert = 4.0\nerror_buffer = 512.0\n",
        )
        .unwrap();
        assert_eq!(config.selector, SelectorKind::Prioritized);
        assert_eq!(config.rate_limiter.samples_per_insert, Some(4.0));
        assert_eq!(config.rate_limiter.error_buffer, 512.0);
    }
}
