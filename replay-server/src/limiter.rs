//! The rate limiter, with Reverb's semantics: inserts are free until the table holds
//! `min_size_to_sample` items; after that `inserts × samples_per_insert − samples` must
//! stay within `[min_diff, max_diff]` = offset ∓ `error_buffer` (offset =
//! `min_size_to_sample × samples_per_insert`). An insert that would push the difference
//! above `max_diff` waits for samples (the actors are ahead); a sample that would pull it
//! below `min_diff` waits for inserts (the learner is ahead). Configurations that can
//! deadlock are refused by [`RateLimiter::new`] with the reason.

use crate::config::RateLimiterConfig;

/// Why a rate-limiter configuration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimiterError {
    /// `samples_per_insert` is not a finite number above 0; holds it.
    #[error("samples_per_insert must be a finite number > 0, got {0}")]
    BadRatio(f64),
    /// `error_buffer` is negative or not finite; holds it.
    #[error("error_buffer must be a finite number >= 0, got {0}")]
    BadErrorBuffer(f64),
    /// `error_buffer` is below `max(1, samples_per_insert)`, so after one insert neither
    /// inserts nor samples could go on.
    #[error(
        "error_buffer {error_buffer} is smaller than max(1, samples_per_insert = {ratio}): \
         after one insert neither side could move, a deadlock"
    )]
    BufferTooSmall {
        /// The configured `error_buffer`.
        error_buffer: f64,
        /// The configured `samples_per_insert`.
        ratio: f64,
    },
    /// `min_size_to_sample` is 0.
    #[error("min_size_to_sample must be at least 1 (a sample needs an item)")]
    ZeroMinSize,
    /// `min_size_to_sample` is above the table's capacity, so no sample would ever be
    /// served.
    #[error(
        "min_size_to_sample {min_size} exceeds the table capacity {capacity}: the table can \
         never hold enough items, samples would wait forever"
    )]
    MinSizeAboveCapacity {
        /// The configured `min_size_to_sample`.
        min_size: u64,
        /// The table's capacity in items.
        capacity: u64,
    },
    /// `samples_per_insert` is above `max_times_sampled`: items are removed before the
    /// ratio is met, and inserts and samples would both wait.
    #[error(
        "samples_per_insert {ratio} exceeds max_times_sampled {max_times}: items are removed \
         before the ratio is met, so inserts and samples would both wait (deadlock)"
    )]
    RatioAboveMaxTimesSampled {
        /// The configured `samples_per_insert`.
        ratio: f64,
        /// The configured `max_times_sampled`.
        max_times: u32,
    },
}

/// Counters the limiter decides from; checkpointed and restored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LimiterCounters {
    /// Items inserted (made sampleable) since the table began.
    pub inserts: u64,
    /// Items sampled since the table began.
    pub samples: u64,
    /// Items removed (evicted or sampled out) since the table began.
    pub deletes: u64,
}

/// The limiter's rule and counters.
#[derive(Debug, Clone, PartialEq)]
pub struct RateLimiter {
    min_size: u64,
    ratio: f64,
    min_diff: f64,
    max_diff: f64,
    /// The counters.
    pub counters: LimiterCounters,
}

impl RateLimiter {
    /// Checks the configuration against the table's capacity (items) and
    /// `max_times_sampled` (0 = unlimited).
    pub fn new(
        config: &RateLimiterConfig,
        capacity: u64,
        max_times_sampled: u32,
    ) -> Result<Self, LimiterError> {
        if config.min_size_to_sample == 0 {
            return Err(LimiterError::ZeroMinSize);
        }
        if config.min_size_to_sample > capacity {
            return Err(LimiterError::MinSizeAboveCapacity {
                min_size: config.min_size_to_sample,
                capacity,
            });
        }
        let (ratio, min_diff, max_diff) = match config.samples_per_insert {
            None => (1.0, f64::NEG_INFINITY, f64::INFINITY),
            Some(ratio) => {
                if !(ratio.is_finite() && ratio > 0.0) {
                    return Err(LimiterError::BadRatio(ratio));
                }
                let buffer = config.error_buffer;
                if !(buffer.is_finite() && buffer >= 0.0) {
                    return Err(LimiterError::BadErrorBuffer(buffer));
                }
                if buffer < ratio.max(1.0) {
                    return Err(LimiterError::BufferTooSmall {
                        error_buffer: buffer,
                        ratio,
                    });
                }
                if max_times_sampled > 0 && ratio > f64::from(max_times_sampled) {
                    return Err(LimiterError::RatioAboveMaxTimesSampled {
                        ratio,
                        max_times: max_times_sampled,
                    });
                }
                let offset = config.min_size_to_sample as f64 * ratio;
                (ratio, offset - buffer, offset + buffer)
            }
        };
        Ok(RateLimiter {
            min_size: config.min_size_to_sample,
            ratio,
            min_diff,
            max_diff,
            counters: LimiterCounters::default(),
        })
    }

    /// Items held now.
    pub fn size(&self) -> u64 {
        self.counters.inserts.saturating_sub(self.counters.deletes)
    }

    /// True when `count` more inserts are allowed now.
    pub fn can_insert(&self, count: u64) -> bool {
        let c = &self.counters;
        if (c.inserts + count).saturating_sub(c.deletes) <= self.min_size {
            return true;
        }
        let diff = (c.inserts + count) as f64 * self.ratio - c.samples as f64;
        diff <= self.max_diff
    }

    /// True when `count` more samples are allowed now.
    pub fn can_sample(&self, count: u64) -> bool {
        let c = &self.counters;
        if self.size() < self.min_size {
            return false;
        }
        let diff = c.inserts as f64 * self.ratio - c.samples as f64 - count as f64;
        diff >= self.min_diff
    }

    /// The largest batch that can ever be admitted (the span of the error buffer), or
    /// `u64::MAX` without a ratio. A larger batch would wait forever.
    pub fn max_batch(&self) -> u64 {
        let span = self.max_diff - self.min_diff;
        if span.is_finite() {
            span.floor() as u64
        } else {
            u64::MAX
        }
    }

    /// Records inserts.
    pub fn inserted(&mut self, count: u64) {
        self.counters.inserts += count;
    }

    /// Records samples.
    pub fn sampled(&mut self, count: u64) {
        self.counters.samples += count;
    }

    /// Records removed items.
    pub fn deleted(&mut self, count: u64) {
        self.counters.deletes += count;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(min: u64, ratio: Option<f64>, buffer: f64) -> RateLimiterConfig {
        RateLimiterConfig {
            min_size_to_sample: min,
            samples_per_insert: ratio,
            error_buffer: buffer,
            insert_timeout_ms: 10,
        }
    }

    #[test]
    fn min_size_gates_samples_only() {
        let mut limiter = RateLimiter::new(&config(3, None, 0.0), 100, 0).unwrap();
        assert!(!limiter.can_sample(1));
        limiter.inserted(2);
        assert!(!limiter.can_sample(1));
        limiter.inserted(1);
        assert!(limiter.can_sample(1000));
        assert!(limiter.can_insert(1000));
        limiter.deleted(1);
        assert!(!limiter.can_sample(1), "size dropped below min_size");
    }

    #[test]
    fn ratio_holds_the_side_that_is_ahead() {
        // Reverb SampleToInsertRatio(2, min 2, buffer 4): offset 4, diff in [0, 8].
        let mut limiter = RateLimiter::new(&config(2, Some(2.0), 4.0), 100, 0).unwrap();
        limiter.inserted(2);
        assert!(limiter.can_sample(4));
        assert!(!limiter.can_sample(5), "diff would drop below min_diff 0");
        // Inserting: 3 items -> diff 6, 4 items -> diff 8 (allowed), 5 -> 10 (refused).
        assert!(limiter.can_insert(2));
        assert!(!limiter.can_insert(3));
        limiter.inserted(2);
        assert!(!limiter.can_insert(1), "actors ahead must wait");
        limiter.sampled(2);
        assert!(limiter.can_insert(1), "a sample frees the insert side");
        limiter.sampled(6);
        assert!(!limiter.can_sample(1), "learner ahead must wait");
        assert_eq!(limiter.max_batch(), 8);
    }

    #[test]
    fn deadlocking_configs_are_refused_with_the_reason() {
        assert_eq!(
            RateLimiter::new(&config(0, None, 0.0), 10, 0),
            Err(LimiterError::ZeroMinSize)
        );
        assert!(matches!(
            RateLimiter::new(&config(20, None, 0.0), 10, 0),
            Err(LimiterError::MinSizeAboveCapacity {
                min_size: 20,
                capacity: 10
            })
        ));
        let err = RateLimiter::new(&config(1, Some(4.0), 2.0), 10, 0).unwrap_err();
        assert!(err.to_string().contains("deadlock"), "{err}");
        assert!(matches!(
            RateLimiter::new(&config(1, Some(4.0), 8.0), 10, 2),
            Err(LimiterError::RatioAboveMaxTimesSampled { .. })
        ));
        assert!(matches!(
            RateLimiter::new(&config(1, Some(-1.0), 8.0), 10, 0),
            Err(LimiterError::BadRatio(_))
        ));
    }
}
