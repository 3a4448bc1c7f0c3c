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

/// The period of the peer's frame pattern: a frame byte is its index plus an offset, mod 251.
const FRAME_PERIOD: u64 = 251;

/// The deterministic frame byte `index` of step `step` of `actor`.
pub fn frame_byte(actor: u32, step: u64, index: usize) -> u8 {
    ((u64::from(actor) * 31 + step * 7 + index as u64) % FRAME_PERIOD) as u8
}

/// Fills `frame` with step `step` of `actor`: `frame[i] == frame_byte(actor, step, i)`. The
/// pattern repeats every 251 bytes, so it is copied from one period rather than computed a
/// byte at a time (a division per byte made the publishing peer cost about 20 µs a
/// real-size step, a quarter of the 2 cores in the cross-host benchmark).
pub fn fill_frame(frame: &mut [u8], actor: u32, step: u64) {
    // Bytes `k * 251 + j` are all byte `j`: each 251-byte chunk is the first period.
    let period: Vec<u8> = (0..FRAME_PERIOD as usize)
        .map(|j| frame_byte(actor, step, j))
        .collect();
    for chunk in frame.chunks_mut(period.len()) {
        chunk.copy_from_slice(&period[..chunk.len()]);
    }
}

/// The deterministic proprio value `index` of step `step` of `actor`.
pub fn proprio_value(actor: u32, step: u64, index: usize) -> f32 {
    (actor as f32) * 1000.0 + (step % 1000) as f32 + index as f32 * 0.001
}

/// Steps per episode in the peer's stream.
pub const EPISODE_LEN: u64 = 100;

/// The action every step of the peer's `publish` stream carries, in every dimension.
pub const PUBLISH_ACTION: f32 = 0.25;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_filled_frame_is_frame_byte_at_every_index() {
        // A real-size frame (not a multiple of the period) and a short one.
        for len in [84 * 84 * 3, 100] {
            for (actor, step) in [(0, 0), (3, 1), (7, 12_345), (u32::MAX, u64::from(u32::MAX))] {
                let mut frame = vec![0u8; len];
                fill_frame(&mut frame, actor, step);
                let mismatch = (0..len).find(|&i| frame[i] != frame_byte(actor, step, i));
                assert_eq!(mismatch, None, "actor {actor} step {step} len {len}");
            }
        }
    }
}
