//! `mmrl-replay`'s integration tests: one test binary with a module per area, so the crate's
//! native libraries (libtorch, MuJoCo) are linked once, not once per file.

mod checkpoint;
mod common;
mod process;
mod reference_model;
mod stress;
