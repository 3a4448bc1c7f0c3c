//! mmrl-tests: multi-process tests of mmrl. The tests in `tests/` start real processes
//! (the `ipc-peer` binary of this crate, later the mmrl binaries) that talk over real
//! iceoryx2 shared memory; this library holds what both sides share.

use mmrl_shared::wire::{EnvSpec, EnvSpecParams, SpecError};

/// The step spec of the IPC tests and benchmark: one 84×84×3 frame, 42 proprio (the Jaco
/// vector), 9 actions (the Jaco arm and hand), no privileged state.
pub fn real_size_spec(proprio_size: u32) -> Result<EnvSpec, SpecError> {
    EnvSpec::new(&EnvSpecParams {
        task: "test/real-size",
        image: (3, 84, 84),
        proprio_size,
        state_size: 0,
        action_low: &[-1.0; 9],
        action_high: &[1.0; 9],
        frame_stack: 3,
    })
}

/// The deterministic frame byte `index` of step `step` of `actor`.
pub fn frame_byte(actor: u32, step: u64, index: usize) -> u8 {
    ((u64::from(actor) * 31 + step * 7 + index as u64) % 251) as u8
}

/// The deterministic proprio value `index` of step `step` of `actor`.
pub fn proprio_value(actor: u32, step: u64, index: usize) -> f32 {
    (actor as f32) * 1000.0 + (step % 1000) as f32 + index as f32 * 0.001
}

/// Steps per episode in the peer's stream.
pub const EPISODE_LEN: u64 = 100;

/// The action every step of the peer's `publish` stream carries, in every dimension.
pub const PUBLISH_ACTION: f32 = 0.25;
