//! The replay server's config: the `[replay]` section's types live in
//! [`mmrl_shared::config::replay`] with the other sections' (the launcher derives some of
//! its keys from the learner's); this module names them for the server's code.

pub use mmrl_shared::config::replay::*;
