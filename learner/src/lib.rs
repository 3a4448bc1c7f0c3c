//! mmrl-learner: the learner process's library. Agents ([`merl`] for MERL, DrQ-v2 and
//! DDPG-state through its switches; [`sac`] for SAC-state; [`coral`] for CoRAL, trained on
//! sub-sequences; its model-based variant in [`coral_imagination`]) behind the
//! [`agent::Agent`] trait, over a small core ([`critic`]: the twin Q; [`sac_core`]: the
//! SAC update; [`optim`]: Adam, the gradient clip, Polyak averaging); the sample contract
//! ([`source`]) and the batch formats ([`batch`], [`sequences`]); the replay client
//! ([`replay_client`]); the update loop with metrics, weight publishing and checkpoints
//! ([`run`]); and small synthetic tasks and sources for the tests and benchmarks
//! ([`synthetic`]).

pub mod agent;
pub mod batch;
pub mod config;
pub mod coral;
pub mod coral_imagination;
pub mod critic;
pub mod device;
pub mod merl;
pub mod optim;
pub mod replay_client;
pub mod run;
pub mod sac;
pub mod sac_core;
pub mod sequences;
pub mod source;
pub mod synthetic;
