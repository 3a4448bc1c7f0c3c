//! The launcher's progress line: how much of a run's budget is spent and when it ends.
//!
//! A run stops at whichever budget it reaches first, `run.max_env_steps` (agent steps over
//! all actors) or `run.max_seconds` (wall time), so the share spent is the larger of the
//! two shares and the ETA the sooner of the two ends: the steps left at the current rate,
//! or the seconds left.

use std::time::Duration;

/// How far a run is through its budget.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BudgetProgress {
    /// Share of the budget spent, in [0, 1].
    pub share: f64,
    /// Seconds until the budget is reached; None while the step rate is unknown and the
    /// wall-time budget is unbounded.
    pub eta_s: Option<f64>,
}

impl BudgetProgress {
    /// The progress after `env_steps` of `max_env_steps` and `elapsed` of `max_seconds`,
    /// stepping at `steps_per_s` now.
    pub fn of(
        env_steps: u64,
        max_env_steps: u64,
        elapsed: Duration,
        max_seconds: f64,
        steps_per_s: f64,
    ) -> Self {
        let elapsed = elapsed.as_secs_f64();
        let step_share = if max_env_steps == 0 {
            1.0
        } else {
            env_steps as f64 / max_env_steps as f64
        };
        let time_share = if max_seconds.is_finite() && max_seconds > 0.0 {
            elapsed / max_seconds
        } else {
            0.0
        };
        let by_steps = (steps_per_s > 0.0 && steps_per_s.is_finite())
            .then(|| max_env_steps.saturating_sub(env_steps) as f64 / steps_per_s);
        let by_time = max_seconds
            .is_finite()
            .then(|| (max_seconds - elapsed).max(0.0));
        let eta_s = match (by_steps, by_time) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        BudgetProgress {
            share: step_share.max(time_share).clamp(0.0, 1.0),
            eta_s,
        }
    }

    /// `37% of budget, ETA 12m05s` (`ETA -` while unknown).
    pub fn describe(&self) -> String {
        let eta = self.eta_s.map_or_else(|| "-".to_string(), format_duration);
        format!("{:.0}% of budget, ETA {eta}", 100.0 * self.share)
    }
}

/// `45s`, `12m05s`, `3h07m`.
pub fn format_duration(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s}s"),
        60..3600 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, (s % 3600) / 60),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sooner_budget_sets_the_eta_and_the_larger_share_is_shown() {
        // 250 of 1000 steps at 10/s: 75 s left by steps; 100 of 1800 s by time.
        let p = BudgetProgress::of(250, 1000, Duration::from_secs(100), 1800.0, 10.0);
        assert!((p.share - 0.25).abs() < 1e-12);
        assert_eq!(p.eta_s, Some(75.0));
        assert_eq!(p.describe(), "25% of budget, ETA 1m15s");
        // Slow stepping: the wall-time budget ends first and its share is the larger.
        let p = BudgetProgress::of(100, 1000, Duration::from_secs(1500), 1800.0, 0.1);
        assert!((p.share - 1500.0 / 1800.0).abs() < 1e-12);
        assert_eq!(p.eta_s, Some(300.0));
    }

    #[test]
    fn unknown_rates_and_spent_budgets_are_shown_plainly() {
        let p = BudgetProgress::of(0, 1000, Duration::ZERO, f64::INFINITY, 0.0);
        assert_eq!((p.share, p.eta_s), (0.0, None));
        assert_eq!(p.describe(), "0% of budget, ETA -");
        let p = BudgetProgress::of(0, 1000, Duration::from_secs(10), 60.0, 0.0);
        assert_eq!(
            p.eta_s,
            Some(50.0),
            "no steps yet: the wall-time budget gives the ETA"
        );
        let p = BudgetProgress::of(1200, 1000, Duration::from_secs(10), 60.0, 5.0);
        assert_eq!(
            (p.share, p.eta_s),
            (1.0, Some(0.0)),
            "past the budget: all spent, nothing left"
        );
    }

    #[test]
    fn durations_read_as_seconds_minutes_or_hours() {
        assert_eq!(format_duration(44.6), "45s");
        assert_eq!(format_duration(725.0), "12m05s");
        assert_eq!(format_duration(3.0 * 3600.0 + 7.0 * 60.0 + 59.0), "3h07m");
        assert_eq!(format_duration(-3.0), "0s");
    }
}
