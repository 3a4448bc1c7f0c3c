//! The small core the agents share: [`critic`] (the twin Q of every agent), [`sac_core`]
//! (the SAC update of SAC-state and CoRAL, the tanh-Gaussian), [`optim`] (Adam, the
//! gradient clip, Polyak averaging).

pub mod critic;
pub mod optim;
pub mod sac_core;
