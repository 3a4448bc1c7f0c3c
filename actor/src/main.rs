//! The `mmrl-actor` binary (placeholder while the library lands).
fn main() {}
