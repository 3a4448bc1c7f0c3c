//! Each process role's ports, opened in one call: what an actor or evaluator, and what the
//! replay server, hold of the run's services (the learner's are its weights sender and its
//! sampler's client and listener, opened where each is used).

use super::wake::{Wake, WakeListener, WakeNotifier};
use super::{
    ControlListener, EpisodePublisher, IpcError, ReplayStatsPublisher, ReplayStatsSubscriber,
    RunIpc, SampleServer, StepSubscriber, WeightsSubscriber, names, port,
};
use crate::wire::EnvSpec;

/// An actor's or evaluator's ports (an actor opens its step sender beside them, for its
/// env's spec).
#[derive(Debug)]
pub struct ActorPorts {
    /// New weights versions (latest only).
    pub weights: WeightsSubscriber,
    /// Its episodes' stats.
    pub episodes: EpisodePublisher,
    /// The launcher's control events.
    pub control: ControlListener,
    /// The replay's stats (the run's env-step count).
    pub replay_stats: ReplayStatsSubscriber,
    /// Weights, replay stats and flush answers wake it ([`Wake::Actors`]).
    pub wake: WakeListener,
}

/// The replay server's ports but the listeners its loop waits on ([`ReplayWakeups`]).
#[derive(Debug)]
pub struct ReplayPorts {
    /// The actors' steps.
    pub steps: StepSubscriber,
    /// The learner's sample requests.
    pub sample: SampleServer,
    /// Its stats.
    pub stats: ReplayStatsPublisher,
    /// Wakes the learner's sampler when answers were sent.
    pub learner_wake: WakeNotifier,
    /// Wakes the evaluators (stats) and answers actors' flush requests.
    pub actors_wake: WakeNotifier,
}

/// The listeners the replay server's event loop waits on.
#[derive(Debug)]
pub struct ReplayWakeups {
    /// Steps, sample requests and flush requests ([`Wake::Replay`]).
    pub work: WakeListener,
    /// The launcher's control events.
    pub control: ControlListener,
}

impl RunIpc {
    /// An actor's or evaluator's ports.
    pub fn actor_ports(&self) -> Result<ActorPorts, IpcError> {
        Ok(ActorPorts {
            weights: port(
                names::WEIGHTS,
                "subscriber",
                self.weights()?.subscriber_builder().create(),
            )?,
            episodes: port(
                names::EPISODES,
                "publisher",
                self.episodes()?.publisher_builder().create(),
            )?,
            control: self.control_listener()?,
            replay_stats: self.replay_stats_subscriber()?,
            wake: self.wake_listener(Wake::Actors)?,
        })
    }

    /// The replay server's ports for `spec`; its sample responses start at
    /// `initial_response_bytes` and grow.
    pub fn replay_ports(
        &self,
        spec: &EnvSpec,
        initial_response_bytes: usize,
    ) -> Result<(ReplayPorts, ReplayWakeups), IpcError> {
        let ports = ReplayPorts {
            steps: self.step_subscriber(spec)?,
            sample: self.sample_server(spec, initial_response_bytes)?,
            stats: self.replay_stats_publisher()?,
            learner_wake: self.wake_notifier(Wake::Learner)?,
            actors_wake: self.wake_notifier(Wake::Actors)?,
        };
        let wakeups = ReplayWakeups {
            work: self.wake_listener(Wake::Replay)?,
            control: self.control_listener()?,
        };
        Ok((ports, wakeups))
    }
}
