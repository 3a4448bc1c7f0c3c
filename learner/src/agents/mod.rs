//! The agents, one file each, as their papers write them: [`merl`] (MERL, and DrQ-v2 and
//! DDPG-state through its switches), [`sac`] (SAC-state, CoRAL's ProprioSAC), [`coral`]
//! (CoRAL's representation and its model-free SAC) and [`coral_imagination`] (CoRAL's
//! model-based behaviour). Each implements [`crate::agent::Agent`] over [`crate::core`].

pub mod coral;
pub mod coral_imagination;
pub mod merl;
pub mod sac;
