//! The learner's config: the `[learner]` section's types live in
//! [`mmrl_shared::config::learner`] (the launcher and the actors read the same types);
//! this module names them for the learner's code. Presets live in `learner/configs/*.toml`,
//! each a full [`LearnerConfig`]. The device a config names is resolved on this host by
//! [`crate::device`].

pub use mmrl_shared::config::ConfigError;
pub use mmrl_shared::config::learner::*;
