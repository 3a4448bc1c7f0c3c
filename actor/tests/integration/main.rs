//! `mmrl-actor`'s integration tests: one test binary with a module per area, so the crate's
//! native libraries (libtorch, MuJoCo) are linked once, not once per file.

mod cli;
mod dmc_parity;
mod jaco_env;
mod jaco_expert;
mod jaco_render;
