//! `mmrl-tests`'s integration tests: one test binary with a module per area, so the crate's
//! native libraries (libtorch, MuJoCo) are linked once, not once per file.

mod bad_input;
mod config_fuzz;
mod coral_run;
mod faults;
mod hosts;
mod ipc;
mod isolation;
mod launcher;
mod support;
