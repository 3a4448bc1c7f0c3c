//! Property tests: random streams of interleaved episodes from several actors (terminals,
//! truncations, restarts, dead actors, refused gaps) with eviction wrap-around, against a
//! brute-force reference: the item set, every n-step return, discount, frame stack and
//! sequence must equal the reference's.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use common::{Driver, Reference, check_sequences, check_transitions, spec};
use mmrl_replay::config::RateLimiterConfig;
use mmrl_replay::{Reason, ReplayConfig, SampleError, SelectorKind, Table};
use mmrl_shared::batch::BatchView;
use mmrl_shared::wire::{SCHEMA_VERSION, SampleRequest, sample_kind};
use proptest::prelude::*;

fn request(
    table: &Table,
    kind: u32,
    batch: u32,
    n_step: u32,
    len: u32,
    gamma: f32,
) -> SampleRequest {
    SampleRequest {
        schema_version: SCHEMA_VERSION,
        kind,
        batch,
        n_step,
        sequence_len: len,
        timeout_ms: 0,
        gamma,
        modalities: 0,
        request_id: 1,
        layout_hash: table.spec().layout_hash,
    }
}

fn run(
    seed: u64,
    capacity: u64,
    n_step: u32,
    frame_stack: u32,
    selector: SelectorKind,
    actors: u32,
    workers: usize,
) {
    let spec = spec(frame_stack);
    let config = ReplayConfig {
        capacity,
        n_step,
        selector,
        workers,
        rate_limiter: RateLimiterConfig {
            min_size_to_sample: 1,
            ..Default::default()
        },
        ..Default::default()
    };
    let table = Table::new(spec, &config).unwrap();
    assert_eq!(table.capacity(), capacity);
    let reference = Reference::new(capacity, n_step as usize, frame_stack as usize);
    let mut driver = Driver::new(seed, actors, 2, reference, spec);
    let mut out = Vec::new();
    for event in 0..(capacity as usize * 8) {
        driver.event(&table);
        if event % 7 != 0 {
            continue;
        }
        let reference = &driver.reference;
        assert_eq!(
            table.item_keys(),
            reference.items(),
            "item set after event {event}"
        );
        let n = 1 + driver.rng.below(u64::from(n_step)) as u32;
        let gamma = [0.99f32, 1.0, 0.5][driver.rng.below(3) as usize];
        let req = request(&table, sample_kind::TRANSITIONS, 12, n, 0, gamma);
        out.resize(table.response_bytes(&req).unwrap(), 0);
        match table.sample_into(&req, &mut out) {
            Ok(_) => check_transitions(
                reference,
                &BatchView::parse(&out).unwrap(),
                n as usize,
                gamma,
            ),
            Err(SampleError::Timeout { .. }) => {
                assert!(reference.items().is_empty(), "timeout with items")
            }
            Err(err) => panic!("transitions: {err}"),
        }
        let len = 1 + driver.rng.below(5) as u32;
        let req = request(&table, sample_kind::SEQUENCES, 6, 0, len, 0.0);
        out.resize(table.response_bytes(&req).unwrap(), 0);
        let reference = &driver.reference;
        match table.sample_into(&req, &mut out) {
            Ok(_) => check_sequences(reference, &BatchView::parse(&out).unwrap(), len as usize),
            Err(SampleError::Timeout { .. }) => assert!(reference.items().is_empty()),
            Err(SampleError::Rejected {
                reason: Reason::SequenceUnavailable,
                ..
            }) => {
                let any = reference
                    .items()
                    .into_iter()
                    .any(|id| reference.sequence(id, len as usize).is_some());
                assert!(!any, "a sequence of {len} existed but none was served");
            }
            Err(err) => panic!("sequences: {err}"),
        }
    }
    let stats = table.stats();
    assert_eq!(stats.size, driver.reference.next_id().min(capacity));
    assert_eq!(stats.inserts, driver.reference.next_id());
}

fn selector() -> impl Strategy<Value = SelectorKind> {
    prop_oneof![
        Just(SelectorKind::Uniform),
        Just(SelectorKind::Prioritized),
        Just(SelectorKind::Fifo),
        Just(SelectorKind::Lifo),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn table_matches_the_reference(
        seed in any::<u64>(),
        capacity in 8u64..48,
        n_step in 1u32..5,
        frame_stack in 1u32..4,
        selector in selector(),
        actors in 1u32..4,
        workers in 1usize..4,
    ) {
        run(seed, capacity, n_step, frame_stack, selector, actors, workers);
    }
}

#[test]
fn long_stream_with_many_wraps() {
    run(12345, 64, 3, 3, SelectorKind::Uniform, 3, 2);
}
