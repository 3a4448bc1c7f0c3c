//! mmrl-replay: the replay server's table as a transport-independent library — ring
//! storage with frames stored once, episode tracking, selectors, a Reverb rate limiter,
//! n-step transition and sequence assembly straight into response memory, incremental
//! checkpoints and an insert journal — and (in `main.rs`) the `mmrl-replay` process that wires it to the
//! iceoryx2 services.
//!
//! - [`config`]: [`ReplayConfig`], the serde config.
//! - [`table`]: [`Table`], storage, items, sampling.
//! - [`selector`], [`limiter`], [`ring`]: its parts.
//! - [`intake`]: [`Intake`], received steps taken round-robin across actors.
//! - the batch response codec is `mmrl_shared::batch` (the learner encodes with it too).
//! - [`checkpoint`]: incremental checkpoints and restore.
//! - [`journal`]: the insert journal between checkpoints, replayed on restore.
//! - [`consistency`]: a full check of a table's steps, links and windows.

pub mod checkpoint;
pub mod config;
pub mod consistency;
pub mod intake;
pub mod journal;
pub mod limiter;
pub mod ring;
pub mod selector;
pub mod table;

pub(crate) use mmrl_shared::wire::array_names as batch_names;

pub use config::{ReplayConfig, SelectorKind};
pub use intake::Intake;
pub use table::{InsertError, Reason, SampleError, SampleSummary, Table};
