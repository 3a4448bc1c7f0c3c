//! mmrl-shared: what every mmrl process agrees on.
//!
//! - [`batch`]: the batch response codec (layout, header, reader) of the replay and the learner.
//! - [`config`]: the config model of every section a process reads of another's
//!   (network switches, the learner and its agents), with the typed accessors.
//! - [`wire`]: the `#[repr(C)]` types that cross shared memory, and payload layouts.
//! - [`evaluation`]: the options of an evaluation of a saved policy (launcher and actor).
//! - [`metrics`]: the metric namespace (`train/`, `losses/`, `eval/`, `perf/`, `replay/`)
//!   and the one CSV writer, with `agent_step` and `frame` in every file.
//! - [`ipc`]: the iceoryx2 services of a run (the only code that names them).
//! - [`native`]: where the native libraries and model assets installed by `deploy/setup.sh` are.
//! - [`spec_file`]: the run's EnvSpec as a TOML file for processes that do not link MuJoCo.
//! - [`policy_file`]: a saved policy (actor weights and their header) for evaluation.
//! - [`signals`]: SIGTERM/SIGINT as a stop flag.
//! - [`validate`]: checks of everything read from shared memory, with typed rejection reasons.
//! - `nets` (feature `nets`): tch network modules shared by the learner and the actors.

pub mod batch;
pub mod config;
pub mod evaluation;
pub mod ipc;
pub mod metrics;
pub mod native;
#[cfg(feature = "nets")]
pub mod nets;
pub mod policy_file;
pub mod signals;
pub mod spec_file;
pub mod validate;
pub mod wire;
