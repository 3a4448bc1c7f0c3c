//! mmrl-learner: the learner process's library. Agents ([`merl`] for MERL, DrQ-v2 and
//! DDPG-state through its switches; [`sac`] for SAC-state; [`coral`] for CoRAL, trained on
//! sub-sequences; its model-based variant in [`coral_imagination`]) behind the [`agent::Agent`] trait, the batch formats ([`batch`],
//! [`sequences`]), the optimiser ([`optim`]), the update loop with
//! metrics, weight publishing and checkpoints ([`run`]), and a small synthetic
//! two-modality task for the learning test and benchmarks ([`synthetic`]).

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
pub mod synthetic;
