//! `mmrl-learner`'s integration tests: one test binary with a module per area, so the crate's
//! native libraries (libtorch, MuJoCo) are linked once, not once per file.

mod coral_probe;
mod device;
mod learning;
mod replay_learning;
