//! The table's sizes ([`Geometry`]): how many steps a config's byte budget leaves room
//! for, and how many ring slots hold them (the capacity plus slack for readers' pins).

use super::*;

/// Sizes derived from the config.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Geometry {
    /// Steps held (logical capacity).
    pub capacity: u64,
    /// Ring slots (capacity plus slack for in-flight readers).
    pub slots: u64,
}

/// Bytes each stored step costs beside its ring record: its metadata and its entry in
/// a selector of `kind`.
pub(super) fn step_overhead(kind: SelectorKind) -> usize {
    let selector = match kind {
        SelectorKind::Uniform => 12,
        SelectorKind::Prioritized => 32,
        SelectorKind::Fifo | SelectorKind::Lifo => 24,
    };
    std::mem::size_of::<StepMeta>() + selector
}

impl Geometry {
    /// Checks a config against a spec (zero sizes, exponents, the byte budget, the rate
    /// limiter's deadlocks) and derives the sizes and the limiter from it.
    pub(super) fn check(
        spec: EnvSpec,
        config: &ReplayConfig,
    ) -> Result<(Geometry, RateLimiter), TableError> {
        if config.capacity == 0 {
            return Err(TableError::Zero { field: "capacity" });
        }
        if config.n_step == 0 {
            return Err(TableError::Zero { field: "n_step" });
        }
        for (name, value) in [
            ("priority_exponent", config.priority_exponent),
            ("importance_exponent", config.importance_exponent),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(TableError::BadExponent { name, value });
            }
        }
        let layout = spec.step_layout();
        let record = layout.total.max(1).next_multiple_of(64);
        let per_step = record + step_overhead(config.selector);
        let fits = config.byte_budget / per_step as u64;
        // Keep room in the budget for the ring's slack slots (about 1/32 of the capacity).
        let mut capacity = config.capacity.min(fits.saturating_sub((fits / 33).max(8)));
        let needed = u64::from(spec.frame_stack) + u64::from(config.n_step) + 1;
        if capacity < needed {
            return Err(TableError::BudgetTooSmall {
                budget: config.byte_budget,
                per_step,
                fits,
                needed,
            });
        }
        capacity = capacity.max(needed);
        let slack = (capacity / 32)
            .max(8)
            .min(fits.saturating_sub(capacity))
            .max(1);
        let geometry = Geometry {
            capacity,
            slots: capacity + slack,
        };
        let limiter = RateLimiter::new(&config.rate_limiter, capacity, config.max_times_sampled)?;
        Ok((geometry, limiter))
    }
}
