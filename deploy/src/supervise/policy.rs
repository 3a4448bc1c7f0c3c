//! The supervisor's decisions, as pure functions of what happened: what to do when a child
//! exits (finish the run, restart it after a backoff, or fail the run) and whether a child
//! that used no CPU time is hung. No process, clock or file is touched here, so every rule
//! is unit-tested below.

use std::time::{Duration, Instant};

use crate::config::{CrashPolicy, RunSection};

/// Longest delay before restarting a crashed actor, seconds (the doubling backoff stops here).
pub const MAX_RESTART_BACKOFF_S: f64 = 60.0;

/// A child that ran this long before it exited was stable: its backoff starts again from
/// `run.restart_backoff_s` (as Kubernetes resets a crash-loop backoff), so one crash an
/// hour is restarted as fast as the first, while a crash loop still backs off.
pub const STABLE_RUN_S: f64 = 60.0;

/// A child's restarts: all of them (bounded by `run.actor_max_restarts`) and those in a
/// row, each after a run shorter than [`STABLE_RUN_S`] (they set the backoff).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Restarts {
    /// Restarts so far.
    pub total: u32,
    /// Restarts since the child last ran for [`STABLE_RUN_S`] or more.
    pub in_a_row: u32,
}

impl Restarts {
    /// The count the next decision sees, after a run of `ran_for` ended: a stable run
    /// clears the ones in a row.
    pub fn after_run(self, ran_for: Duration) -> Restarts {
        if ran_for.as_secs_f64() >= STABLE_RUN_S {
            Restarts {
                in_a_row: 0,
                ..self
            }
        } else {
            self
        }
    }

    /// One restart more.
    pub fn one_more(self) -> Restarts {
        Restarts {
            total: self.total + 1,
            in_a_row: self.in_a_row + 1,
        }
    }
}

/// The processes of a run, as the supervisor tells them apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Kind {
    /// `mmrl-replay`.
    Replay,
    /// `mmrl-learner`.
    Learner,
    /// `mmrl-actor run --index i`.
    Actor(u32),
    /// `mmrl-actor run --eval`.
    Eval,
    /// `mmrl-bridge hub`, on a cluster's hub.
    HubBridge,
    /// `mmrl-bridge host`, on an actor host.
    HostBridge,
}

impl Kind {
    /// The name used in logs, log files and the summary (`actor-3`).
    pub fn name(self) -> String {
        match self {
            Kind::Replay => "replay".into(),
            Kind::Learner => "learner".into(),
            Kind::Actor(i) => format!("actor-{i}"),
            Kind::Eval => "eval".into(),
            Kind::HubBridge | Kind::HostBridge => "bridge".into(),
        }
    }
}

/// What the supervisor does after a child exited.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    /// The run is done (the learner finished its updates).
    Finish(String),
    /// Start the child again after this delay.
    Restart {
        /// The backoff before the new start.
        after: Duration,
    },
    /// The run fails with this reason.
    Fail(String),
}

/// The delay before the next restart of a child that was restarted `restarts` times in a
/// row: actors, the evaluator and the bridge double `run.restart_backoff_s` per restart in a row
/// (capped at [`MAX_RESTART_BACKOFF_S`], or the configured backoff if that is larger); the
/// learner and the replay wait the configured backoff each time (each restart costs them a
/// checkpoint restore, not a crash loop).
pub fn backoff(kind: Kind, restarts: u32, run: &RunSection) -> Duration {
    let seconds = match kind {
        Kind::Learner | Kind::Replay => run.restart_backoff_s,
        // Doubling, capped (a large `actor_max_restarts` must not overflow).
        Kind::Actor(_) | Kind::Eval | Kind::HubBridge | Kind::HostBridge => (run.restart_backoff_s
            * 2f64.powi(restarts.min(30) as i32))
        .min(MAX_RESTART_BACKOFF_S.max(run.restart_backoff_s)),
    };
    Duration::from_secs_f64(seconds)
}

/// What to do when child `kind` exited (`success`: exit status 0; `status`: its
/// description) with `restarts` so far ([`Restarts::after_run`] of the run that ended).
pub fn on_exit(
    kind: Kind,
    success: bool,
    status: &str,
    restarts: Restarts,
    run: &RunSection,
) -> Decision {
    let name = kind.name();
    let may_restart = restarts.total < run.actor_max_restarts;
    match kind {
        Kind::Learner if success => Decision::Finish("the learner finished its updates".into()),
        Kind::Learner | Kind::Replay => {
            let policy = if kind == Kind::Learner {
                run.on_learner_crash
            } else {
                run.on_replay_crash
            };
            if policy == CrashPolicy::Restart && may_restart {
                Decision::Restart {
                    after: backoff(kind, restarts.in_a_row, run),
                }
            } else {
                Decision::Fail(format!("{name} exited ({status})"))
            }
        }
        // An actor host's bridge ends when the hub ends the run.
        Kind::HostBridge if success => Decision::Finish("the hub ended the run".into()),
        Kind::Actor(_) | Kind::Eval | Kind::HubBridge | Kind::HostBridge if may_restart => {
            Decision::Restart {
                after: backoff(kind, restarts.in_a_row, run),
            }
        }
        Kind::Actor(_) | Kind::Eval | Kind::HubBridge | Kind::HostBridge => {
            Decision::Fail(format!("{name} kept crashing ({status})"))
        }
    }
}

/// A child's CPU time as last seen, and since when it has not changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CpuProgress {
    /// CPU time of all its threads, nanoseconds.
    pub used_ns: u64,
    /// When `used_ns` was first seen at this value.
    pub since: Instant,
}

/// Whether a child is hung, from one look at it: its state letter (`/proc/<pid>/stat`) and
/// CPU time `used_ns` at `now`. `progress` is what the previous looks saw (updated here).
/// A child is hung when its CPU time has not moved for `timeout` while it was not
/// runnable; a runnable one (`R`) that gets no CPU is starved by a busy host, not hung, and
/// counts as progressing. Returns the state letter of a hung child.
pub fn hung(
    progress: &mut Option<CpuProgress>,
    state: char,
    used_ns: u64,
    now: Instant,
    timeout: Duration,
) -> Option<char> {
    match progress {
        Some(seen) if seen.used_ns == used_ns && state != 'R' => {
            (now.duration_since(seen.since) >= timeout).then_some(state)
        }
        _ => {
            *progress = Some(CpuProgress {
                used_ns,
                since: now,
            });
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(backoff_s: f64, max_restarts: u32) -> RunSection {
        RunSection {
            restart_backoff_s: backoff_s,
            actor_max_restarts: max_restarts,
            ..RunSection::default()
        }
    }

    #[test]
    fn a_bridge_is_restarted_and_an_actor_host_s_ends_the_run_when_the_hub_does() {
        let settings = run(0.5, 3);
        let once = Restarts::default().after_run(Duration::from_secs(5));
        assert_eq!(
            on_exit(Kind::HostBridge, true, "exit status: 0", once, &settings),
            Decision::Finish("the hub ended the run".into())
        );
        for kind in [Kind::HostBridge, Kind::HubBridge] {
            assert!(matches!(
                on_exit(kind, false, "signal: 9", once, &settings),
                Decision::Restart { .. }
            ));
        }
        // A hub's bridge that exits 0 during the run is started again too.
        assert!(matches!(
            on_exit(Kind::HubBridge, true, "exit status: 0", once, &settings),
            Decision::Restart { .. }
        ));
    }

    #[test]
    fn actors_restart_with_a_doubling_capped_backoff_until_their_restarts_run_out() {
        let settings = run(0.5, 3);
        let mut restarts = Restarts::default();
        let mut delays = Vec::new();
        for _ in 0..4 {
            // Each run shorter than a stable one: a crash loop.
            restarts = restarts.after_run(Duration::from_secs(5));
            delays.push(on_exit(
                Kind::Actor(1),
                false,
                "signal: 9",
                restarts,
                &settings,
            ));
            restarts = restarts.one_more();
        }
        assert_eq!(
            delays[..3],
            [0.5, 1.0, 2.0].map(|s| Decision::Restart {
                after: Duration::from_secs_f64(s)
            })
        );
        assert_eq!(
            delays[3],
            Decision::Fail("actor-1 kept crashing (signal: 9)".into())
        );
        // An exit with status 0 is restarted too: an actor never ends on its own.
        assert!(matches!(
            on_exit(
                Kind::Eval,
                true,
                "exit status: 0",
                Restarts::default(),
                &settings
            ),
            Decision::Restart { .. }
        ));
        // The cap: 60 s, or the configured backoff when that is larger; no overflow.
        let many = run(1.0, u32::MAX);
        assert_eq!(backoff(Kind::Actor(0), 10, &many), Duration::from_secs(60));
        assert_eq!(
            backoff(Kind::Actor(0), 1000, &many),
            Duration::from_secs(60)
        );
        assert_eq!(
            backoff(Kind::Actor(0), 5, &run(90.0, 9)),
            Duration::from_secs(90)
        );
    }

    #[test]
    fn a_stable_run_resets_the_backoff_but_not_the_restart_budget() {
        let settings = run(0.5, 4);
        let looping = Restarts {
            total: 3,
            in_a_row: 3,
        };
        let after_short = looping.after_run(Duration::from_secs(59));
        assert_eq!(
            on_exit(Kind::Actor(0), false, "signal: 9", after_short, &settings),
            Decision::Restart {
                after: Duration::from_secs(4)
            }
        );
        let after_stable = looping.after_run(Duration::from_secs(60));
        assert_eq!(
            after_stable,
            Restarts {
                total: 3,
                in_a_row: 0
            }
        );
        assert_eq!(
            on_exit(Kind::Actor(0), false, "signal: 9", after_stable, &settings),
            Decision::Restart {
                after: Duration::from_millis(500)
            }
        );
        // The budget counts every restart, stable runs or not.
        let spent = Restarts {
            total: 4,
            in_a_row: 0,
        };
        assert!(matches!(
            on_exit(Kind::Actor(0), false, "signal: 9", spent, &settings),
            Decision::Fail(_)
        ));
    }

    #[test]
    fn the_learner_finishes_the_run_or_follows_its_crash_policy_and_the_replay_its_own() {
        let mut settings = run(2.0, 2);
        let none = Restarts::default();
        assert_eq!(
            on_exit(Kind::Learner, true, "exit status: 0", none, &settings),
            Decision::Finish("the learner finished its updates".into())
        );
        // Default policies: stop.
        assert_eq!(
            on_exit(Kind::Learner, false, "exit status: 1", none, &settings),
            Decision::Fail("learner exited (exit status: 1)".into())
        );
        assert_eq!(
            on_exit(Kind::Replay, false, "signal: 9", none, &settings),
            Decision::Fail("replay exited (signal: 9)".into())
        );
        settings.on_learner_crash = CrashPolicy::Restart;
        settings.on_replay_crash = CrashPolicy::Restart;
        // A constant backoff, no doubling, within the same restart budget.
        for total in 0..2 {
            for kind in [Kind::Learner, Kind::Replay] {
                let restarts = Restarts {
                    total,
                    in_a_row: total,
                };
                assert_eq!(
                    on_exit(kind, false, "signal: 9", restarts, &settings),
                    Decision::Restart {
                        after: Duration::from_secs(2)
                    }
                );
            }
        }
        assert!(matches!(
            on_exit(
                Kind::Replay,
                false,
                "signal: 9",
                Restarts {
                    total: 2,
                    in_a_row: 0
                },
                &settings
            ),
            Decision::Fail(_)
        ));
        // A replay server that exits 0 on its own has still gone: the same policy.
        assert!(matches!(
            on_exit(Kind::Replay, true, "exit status: 0", none, &settings),
            Decision::Restart { .. }
        ));
    }

    #[test]
    fn a_child_is_hung_only_after_the_timeout_without_cpu_time_while_not_runnable() {
        let timeout = Duration::from_secs(4);
        let t0 = Instant::now();
        let at = |s: f64| t0 + Duration::from_secs_f64(s);
        let mut progress = None;
        assert_eq!(hung(&mut progress, 'S', 100, at(0.0), timeout), None);
        assert_eq!(hung(&mut progress, 'T', 100, at(3.9), timeout), None);
        assert_eq!(hung(&mut progress, 'T', 100, at(4.0), timeout), Some('T'));
        // CPU time moved: the clock starts again from that look.
        let mut progress = None;
        hung(&mut progress, 'S', 100, at(0.0), timeout);
        assert_eq!(hung(&mut progress, 'S', 101, at(3.0), timeout), None);
        assert_eq!(hung(&mut progress, 'S', 101, at(6.9), timeout), None);
        assert_eq!(hung(&mut progress, 'S', 101, at(7.0), timeout), Some('S'));
        // Runnable but starved: never hung, and the clock restarts.
        let mut progress = None;
        hung(&mut progress, 'S', 5, at(0.0), timeout);
        assert_eq!(hung(&mut progress, 'R', 5, at(100.0), timeout), None);
        assert_eq!(hung(&mut progress, 'S', 5, at(103.0), timeout), None);
        assert_eq!(hung(&mut progress, 'S', 5, at(104.0), timeout), Some('S'));
    }
}
