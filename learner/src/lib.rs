//! mmrl-learner: the learner process's library.
//!
//! - [`agents`]: one file per agent ([`agents::merl`] for MERL, DrQ-v2 and DDPG-state
//!   through its switches; [`agents::sac`] for SAC-state; [`agents::coral`] for CoRAL,
//!   trained on sub-sequences; its model-based variant in [`agents::coral_imagination`]),
//!   behind the [`agent::Agent`] trait (with its declarative checkpoint of named parts);
//! - [`core`]: what the agents share ([`core::critic`]: the twin Q; [`core::sac_core`]: the
//!   SAC update; [`core::optim`]: Adam, the gradient clip, Polyak averaging);
//! - [`data`]: the sample contract ([`data::source`]), the batch formats
//!   ([`data::batch`], [`data::sequences`]), the replay client ([`data::replay_client`])
//!   and synthetic tasks and sources for the tests and benchmarks ([`data::synthetic`]);
//! - [`run`]: the update loop with metrics, weight publishing and checkpoints; [`config`]
//!   (the learner's section, from `mmrl_shared::config`) and [`device`].

pub mod agent;
pub mod agents;
pub mod config;
pub mod core;
pub mod data;
pub mod device;
pub mod run;
