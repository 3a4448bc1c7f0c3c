//! Inserts racing batch assembly on a tiny ring: the inserter laps the ring many times
//! while large batches are copied, and every frame of every served row must still be the
//! frame of the step the row names (a window being served is never overwritten).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use mmrl_replay::config::RateLimiterConfig;
use mmrl_replay::{ReplayConfig, Table};
use mmrl_shared::batch::BatchView;
use mmrl_shared::wire::{
    EnvSpec, EnvSpecParams, SCHEMA_VERSION, SampleRequest, StepHeader, sample_kind, step_flags,
};

const FRAME: usize = 3 * 16 * 16;

fn spec() -> EnvSpec {
    EnvSpec::new(&EnvSpecParams {
        task: "test/stress",
        image: (3, 16, 16),
        proprio_size: 1,
        state_size: 0,
        action_low: &[-1.0],
        action_high: &[1.0],
        frame_stack: 3,
    })
    .unwrap()
}

/// A frame that names its step: the id in the first 8 bytes, its low byte after.
fn frame(id: u64) -> Vec<u8> {
    let mut out = vec![id as u8; FRAME];
    out[..8].copy_from_slice(&id.to_le_bytes());
    out
}

fn id_of(frame: &[u8]) -> u64 {
    let id = u64::from_le_bytes(frame[..8].try_into().unwrap());
    assert!(
        frame[8..].iter().all(|&b| b == id as u8),
        "frame of step {id} is torn"
    );
    id
}

#[test]
fn inserts_never_overwrite_a_window_being_served() {
    let spec = spec();
    let config = ReplayConfig {
        capacity: 64,
        n_step: 3,
        workers: 2,
        rate_limiter: RateLimiterConfig {
            min_size_to_sample: 1,
            insert_timeout_ms: 5000,
            ..Default::default()
        },
        ..Default::default()
    };
    let table = Arc::new(Table::new(spec, &config).unwrap());
    let stop = Arc::new(AtomicBool::new(false));
    let inserter = {
        let (table, stop) = (Arc::clone(&table), Arc::clone(&stop));
        std::thread::spawn(move || {
            let layout = spec.step_layout();
            let mut payload = vec![0u8; layout.total];
            let mut id = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let index = (id % 50) as u32;
                let flags = match index {
                    0 => step_flags::FIRST,
                    49 => step_flags::TERMINAL,
                    _ => 0,
                };
                let header = StepHeader {
                    schema_version: SCHEMA_VERSION,
                    actor: 0,
                    env_slot: 0,
                    step_index: index,
                    episode: id / 50,
                    policy_version: 0,
                    layout_hash: spec.layout_hash,
                    reward: 1.0,
                    discount: if flags == step_flags::TERMINAL {
                        0.0
                    } else {
                        1.0
                    },
                    flags,
                    reserved: [0; 7],
                };
                layout
                    .write(&mut payload, &frame(id), &[id as f32], &[], &[0.0])
                    .unwrap();
                assert_eq!(table.insert(&header, &payload).unwrap(), id);
                id += 1;
            }
            id
        })
    };
    let request = SampleRequest {
        schema_version: SCHEMA_VERSION,
        kind: sample_kind::TRANSITIONS,
        batch: 512,
        n_step: 3,
        sequence_len: 0,
        timeout_ms: 1000,
        gamma: 0.9,
        modalities: 0,
        request_id: 0,
        layout_hash: spec.layout_hash,
    };
    let mut out = vec![0u8; table.response_bytes(&request).unwrap()];
    let started = Instant::now();
    let mut batches = 0;
    while started.elapsed() < Duration::from_millis(1500) {
        table.sample_into(&request, &mut out).unwrap();
        batches += 1;
        let view = BatchView::parse(&out).unwrap();
        let keys = view.u64s("key").unwrap();
        let obs = view.u8s("obs").unwrap();
        let next_obs = view.u8s("next_obs").unwrap();
        let proprio = view.f32s("proprio").unwrap();
        for (row, &key) in keys.iter().enumerate() {
            let stack = &obs[row * 3 * FRAME..(row + 1) * 3 * FRAME];
            let ids: Vec<u64> = stack.chunks_exact(FRAME).map(id_of).collect();
            assert_eq!(ids[2], key, "newest frame of row {row}");
            let first = key - key % 50;
            let want: Vec<u64> = (0..3)
                .map(|back| key.saturating_sub(2 - back).max(first))
                .collect();
            assert_eq!(ids, want, "stack of {key}");
            assert_eq!(proprio[row], key as f32);
            let next = id_of(&next_obs[(row * 3 + 2) * FRAME..(row * 3 + 3) * FRAME]);
            assert_eq!(next, (key + 3).min(first + 49), "next obs of {key}");
        }
    }
    stop.store(true, Ordering::Relaxed);
    let inserted = inserter.join().unwrap();
    assert!(batches > 3, "{batches} batches");
    assert!(
        inserted > 10 * 64,
        "the inserter lapped the ring ({inserted} steps)"
    );
}
