//! mmrl-actor: MuJoCo environments with camera images and proprioception (the DeepMind
//! Control tasks), their wrappers and perturbations, and the actor process that steps them,
//! runs the policy (feedforward, or CoRAL's RSSM filter) and publishes every step.

pub mod coral_policy;
pub mod dmc;
pub mod env;
pub mod error;
pub mod evaluate;
pub mod jaco;
pub mod perturb;
pub mod process;
pub mod render;
pub mod rewards;
pub mod rng;
pub mod wrappers;

pub use env::{Env, EnvError, TimeStep};
