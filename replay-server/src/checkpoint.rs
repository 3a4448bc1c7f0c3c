//! Incremental checkpoints (written next).
