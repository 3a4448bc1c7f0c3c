//! The actor process's error ([`ProcessError`]), shared by the process loop, its policies
//! and its environments' setup.

use mmrl_shared::ipc::IpcError;

use crate::env::EnvError;

/// Why the actor process failed.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    /// A config (or a file it names) cannot be read, parsed or used.
    #[error("cannot read config {path}: {detail}")]
    Config {
        /// The config file, or the section at fault.
        path: String,
        /// What is wrong.
        detail: String,
    },
    /// The environment failed.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The shared-memory transport failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// Building the policy network or loading its weights failed.
    #[error("policy network: {0}")]
    Net(#[from] mmrl_shared::nets::NetError),
    /// A libtorch call failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// Any other failure, in words: a message not received, sent or accepted (control,
    /// weights, steps, episodes), a policy without trained weights or given inputs of the
    /// wrong size, a result that cannot be serialized.
    #[error("{0}")]
    Transport(String),
}
