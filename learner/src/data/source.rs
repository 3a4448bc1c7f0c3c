//! The learner's sample contract: a [`Batch`] is n-step transitions (MERL, DrQ-v2,
//! DDPG-state, SAC-state) or sub-sequences (CoRAL); each agent says what it samples
//! ([`Sampling`], from its config: `mmrl_shared::config::learner`), the learner builds its [`BatchSource`] from that,
//! and the source hands over batches of exactly that kind.

use std::time::Duration;

pub use mmrl_shared::config::learner::{SampleKind, Sampling};
use mmrl_shared::ipc;
use mmrl_shared::wire::ReplayStats;

use crate::data::batch::{BatchError, TransitionBatch};
use crate::data::sequences::SequenceBatch;

/// One batch as an agent trains on it.
#[derive(Debug)]
pub enum Batch {
    /// n-step transitions.
    Transitions(TransitionBatch),
    /// Sub-sequences of episodes.
    Sequences(SequenceBatch),
}

impl Batch {
    /// What kind of batch it is, in words (errors).
    pub fn kind(&self) -> &'static str {
        match self {
            Batch::Transitions(_) => TRANSITIONS,
            Batch::Sequences(_) => SEQUENCES,
        }
    }

    /// The transitions, for an agent that trains on them.
    pub fn transitions(&self) -> Result<&TransitionBatch, WrongBatch> {
        match self {
            Batch::Transitions(batch) => Ok(batch),
            other => Err(WrongBatch {
                expected: TRANSITIONS,
                got: other.kind(),
            }),
        }
    }

    /// The sub-sequences, for an agent that trains on them.
    pub fn sequences(&self) -> Result<&SequenceBatch, WrongBatch> {
        match self {
            Batch::Sequences(batch) => Ok(batch),
            other => Err(WrongBatch {
                expected: SEQUENCES,
                got: other.kind(),
            }),
        }
    }
}

/// A batch of another kind than the agent trains on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("this agent trains on {expected}, the batch holds {got}")]
pub struct WrongBatch {
    /// The kind the agent trains on.
    pub expected: &'static str,
    /// The kind it was given.
    pub got: &'static str,
}

const TRANSITIONS: &str = "n-step transitions";
const SEQUENCES: &str = "sub-sequences";

/// Why a batch could not be had.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Opening the run's iceoryx2 services or ports failed.
    #[error(transparent)]
    Ipc(#[from] ipc::IpcError),
    /// A sample request could not be sent or its response not received (or the sampler
    /// thread not started); says why.
    #[error("sample request failed: {0}")]
    Send(String),
    /// The oldest request in flight got no response within this time.
    #[error("no batch response within {0:?}")]
    NoResponse(Duration),
    /// The learner was told to stop (or the sampler thread ended) while it waited.
    #[error("stopped while waiting for a batch")]
    Stopped,
    /// The batch response was refused.
    #[error(transparent)]
    Batch(#[from] BatchError),
    /// Weights could not be put on the `weights` service; says why.
    #[error("weights publish failed: {0}")]
    Publish(String),
}

/// Where batches come from: the replay server, or a generator in-process (tests,
/// benchmarks). A source serves one kind of batch, the one it was built for.
pub trait BatchSource {
    /// The next batch (blocking up to the source's timeout).
    fn next_batch(&mut self) -> Result<Batch, ReplayError>;
    /// Env steps inserted so far, as far as the source knows.
    fn env_steps(&mut self) -> u64;
    /// The replay's latest stats, when the source has a replay.
    fn replay_stats(&mut self) -> Option<ReplayStats> {
        None
    }
}
