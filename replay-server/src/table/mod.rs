//! The replay table: every step stored once in a preallocated ring keyed by a global step
//! id, episodes tracked per (actor, env slot) as links between steps, items (sampleable
//! steps) held by a [`Selector`], a Reverb [`RateLimiter`], and batch assembly — frame
//! stacks, n-step windows and sequences built at sample time by index, written straight
//! into the caller's response slice by worker threads.
//!
//! Semantics (step t holds o_t, a_{t-1}, r_t, d_t; see `mmrl_shared::wire`):
//! - Step t is an *item* once its n-step window exists: `n_step` later steps of its
//!   episode arrived, or the episode ended (terminal or truncated) before that. The last
//!   step of an episode is never an item (no action follows it).
//! - A transition at t with request n ≤ `n_step`: m = min(n, steps to episode end),
//!   action a_{t+1} (stored on step t+1), reward Σ_{k=1..m} γ^{k-1}(Π_{j<k} d_{t+j}) r_{t+k},
//!   discount γ^m Π_{j≤m} d_{t+j} (0 after a terminal, nonzero through a truncation), obs
//!   the stack at t and next obs the stack at t+m. A stack of depth S holds the frames of
//!   t−S+1..t, oldest first (channels concatenated), repeating the episode's first frame
//!   before the episode start (DrQ-v2).
//! - A sequence of length L starting at item t holds t..t+L−1 of one episode.
//! - Eviction is FIFO by step id: the table holds the newest `capacity` steps. Evicting a
//!   step removes the items whose frame stack needs it. The ring has a few more slots
//!   than the capacity, and a batch being copied pins the oldest step it reads: an insert
//!   that would overwrite a pinned slot waits, so no window being served is ever broken.
//! - An actor that dies (`close_actor`), or a FIRST step for a slot whose episode is still
//!   open, closes the open episode as truncated.
//!
//! This file is the table's public API; its parts, after Reverb's seams: [`geometry`]
//! (sizes from the config), [`state`] (what the lock guards, the one wait loop, pins,
//! slots), [`store`] (the store's API for checkpoints, the journal and the consistency
//! check), [`episodes`] (an insert's admission and episode order, truncation), [`items`]
//! (the item lifecycle and priorities), [`sample`] (a request from admission to the
//! response), [`plan`] (which steps each row of a batch reads), [`assemble`] (the
//! parallel copy into the response), [`errors`].

use std::collections::HashMap;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use mmrl_shared::wire::{
    EnvSpec, ReplayStats, SCHEMA_VERSION, SampleRequest, StepHeader, StepLayout, batch_status,
    sample_kind, step_flags,
};

use mmrl_shared::validate::{
    OpenStream, REJECTION_KINDS, Rejection, RejectionCounts, RequestLimits, StreamEvent,
    StreamPosition, check_sample_request, check_step, episode_order,
};

use std::mem::MaybeUninit;

use mmrl_shared::batch::{
    ArraySpec, BatchLayout, ENCODED_HEADER_BYTES, HEADER_BYTES, empty_header, encode_header,
};

use crate::config::{ReplayConfig, SelectorKind};
use crate::limiter::{LimiterError, RateLimiter};
use crate::ring::{Ring, RingAllocError};
use crate::selector::{Selector, SplitMix64};

mod assemble;
mod episodes;
mod errors;
mod geometry;
mod items;
mod plan;
mod sample;
mod state;
mod store;

use assemble::{Out, put_header, write_f32, write_u8, write_u64, zero};
pub use errors::{InsertError, Reason, SampleError, SampleSummary, TABLE_REFUSAL_SLOT, TableError};
use geometry::Geometry;
use plan::{Plan, PlanKind};
use state::State;
pub(crate) use state::{Counters, OpenEpisode, Pin, StepMeta};
use state::{WaitEnd, Waiter};
pub(crate) use store::{Durable, ItemState};

#[cfg(target_endian = "big")]
compile_error!("the replay table copies little-endian wire f32s verbatim into batches");

/// "No step" in links.
pub const NONE: u64 = u64::MAX;
/// Largest batch a request may ask for.
pub const MAX_BATCH: u32 = 1 << 16;

/// The replay table (see the module doc).
#[derive(Debug)]
pub struct Table {
    pub(crate) spec: EnvSpec,
    pub(crate) layout: StepLayout,
    pub(crate) config: ReplayConfig,
    pub(crate) geometry: Geometry,
    ring: Ring,
    state: Mutex<State>,
    changed: Condvar,
    frame_stack: u64,
    n_step: u32,
    workers: usize,
}

impl Table {
    /// Builds an empty table for `spec`, checking the config (rate-limiter deadlocks,
    /// budget) and allocating the ring.
    pub fn new(spec: EnvSpec, config: &ReplayConfig) -> Result<Self, TableError> {
        let (geometry, limiter) = Geometry::check(spec, config)?;
        let layout = spec.step_layout();
        if geometry.capacity < config.capacity {
            tracing::warn!(
                requested = config.capacity,
                capacity = geometry.capacity,
                byte_budget = config.byte_budget,
                "the byte budget caps the replay capacity"
            );
        }
        let ring = Ring::new(geometry.slots as usize, layout.total)?;
        let state = State {
            next_id: 0,
            meta: vec![StepMeta::EMPTY; geometry.slots as usize],
            episodes: HashMap::new(),
            closed: HashMap::new(),
            selector: Selector::new(config.selector, geometry.slots as usize),
            limiter,
            pins: Vec::new(),
            next_pin: 0,
            rng: SplitMix64(config.seed ^ 0x05ee_d0f7_ab1e),
            counters: Counters::default(),
            shutdown: false,
            truncations: None,
        };
        Ok(Table {
            spec,
            layout,
            config: config.clone(),
            geometry,
            ring,
            state: Mutex::new(state),
            changed: Condvar::new(),
            frame_stack: u64::from(spec.frame_stack),
            n_step: config.n_step,
            workers: config.worker_count(),
        })
    }

    /// Checks a config against a spec without allocating anything: the step capacity the
    /// byte budget leaves, and the rate limiter (deadlocks refused with the reason).
    /// Returns the capacity in steps.
    pub fn check_config(spec: EnvSpec, config: &ReplayConfig) -> Result<u64, TableError> {
        Geometry::check(spec, config).map(|(geometry, _)| geometry.capacity)
    }

    /// The table's spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Steps the table holds at most (after the byte budget).
    pub fn capacity(&self) -> u64 {
        self.geometry.capacity
    }

    /// Bytes of storage per stored step (ring record, metadata, selector entry).
    pub fn bytes_per_step(&self) -> usize {
        self.ring.record_bytes() + geometry::step_overhead(self.config.selector)
    }

    /// Response bytes a request needs (header included), or the rejection.
    pub fn response_bytes(&self, request: &SampleRequest) -> Result<usize, SampleError> {
        self.request_layout(request)
            .map(|layout| layout.total)
            .map_err(|(reason, detail)| SampleError::Rejected { reason, detail })
    }

    /// Wakes every waiter with a shutdown answer; later inserts and samples fail.
    pub fn shutdown(&self) {
        self.lock().shutdown = true;
        self.notify();
    }

    /// Stores one step from the wire. Waits (up to the limiter's `insert_timeout_ms`) while
    /// the rate limiter holds inserts back or a batch still reads the slot it would reuse.
    /// Returns the step's global id.
    pub fn insert(&self, header: &StepHeader, payload: &[u8]) -> Result<u64, InsertError> {
        let timeout = Duration::from_millis(self.config.rate_limiter.insert_timeout_ms);
        self.insert_with_timeout(header, payload, timeout)
    }

    /// [`Table::insert`] with its own wait limit; a zero timeout never waits and answers
    /// [`InsertError::WouldWait`] without counting a wait (the server then holds the step
    /// and stops draining: backpressure).
    pub fn insert_with_timeout(
        &self,
        header: &StepHeader,
        payload: &[u8],
        timeout: Duration,
    ) -> Result<u64, InsertError> {
        self.admit(header, payload, timeout, true)
    }

    /// Stores one step of the journal during a restore: as [`Table::insert`], but the rate
    /// limiter does not hold it back (the samples that balanced it were never journaled)
    /// and it never waits.
    pub(crate) fn insert_restored(
        &self,
        header: &StepHeader,
        payload: &[u8],
    ) -> Result<u64, InsertError> {
        self.admit(header, payload, Duration::ZERO, false)
    }

    /// Serves one request into `out` (header at the start, arrays after it; see
    /// [`crate::batch`]) with every worker thread. On refusal or timeout a header saying
    /// so is written when `out` holds one.
    pub fn sample_into(
        &self,
        request: &SampleRequest,
        out: &mut [u8],
    ) -> Result<SampleSummary, SampleError> {
        self.sample_into_with(request, out, self.workers)
    }

    /// [`Table::sample_into`] with a given number of worker threads.
    pub fn sample_into_with(
        &self,
        request: &SampleRequest,
        out: &mut [u8],
        workers: usize,
    ) -> Result<SampleSummary, SampleError> {
        // SAFETY: MaybeUninit<u8> has the layout of u8, and the table writes only
        // initialized bytes through this view, so `out` stays initialized.
        let out = unsafe { &mut *(out as *mut [u8] as *mut [Out]) };
        self.sample_into_uninit(request, out, workers)
    }

    /// [`Table::sample_into_with`] into uninitialized memory (a loaned response, without
    /// zeroing it first). Every byte of `out` is initialized when this returns, whatever
    /// the result: arrays, header, and zeros in the gaps.
    pub fn sample_into_uninit(
        &self,
        request: &SampleRequest,
        out: &mut [Out],
        workers: usize,
    ) -> Result<SampleSummary, SampleError> {
        self.sample(request, out, workers)
    }

    /// True when a batch of `batch` items would be served now without waiting.
    pub fn ready_to_sample(&self, batch: u32) -> bool {
        let state = self.lock();
        let need = if self.config.max_times_sampled > 0 {
            u64::from(batch)
        } else {
            1
        };
        !state.shutdown
            && state.limiter.can_sample(u64::from(batch))
            && state.selector.len() >= need
    }

    /// Counts a wait of a side held outside the table (the server holding a step or a
    /// request instead of blocking in the table); `timed_out` counts its timeout too.
    pub fn note_wait(&self, inserting: bool, timed_out: bool) {
        let mut state = self.lock();
        let c = &mut state.counters;
        match (inserting, timed_out) {
            (true, false) => c.insert_waits += 1,
            (true, true) => c.insert_timeouts += 1,
            (false, false) => c.sample_waits += 1,
            (false, true) => c.sample_timeouts += 1,
        }
    }

    /// Telemetry as published on the `episodes` side.
    pub fn stats(&self) -> ReplayStats {
        let state = self.lock();
        let size = state.next_id.min(self.geometry.capacity);
        let c = &state.counters;
        ReplayStats {
            schema_version: SCHEMA_VERSION,
            reserved: 0,
            size,
            bytes: size * self.bytes_per_step() as u64,
            inserts: c.steps_inserted,
            samples: c.items_sampled,
            insert_waits: c.insert_waits,
            sample_waits: c.sample_waits,
            rejected: c.rejected.total(),
            rejected_by_reason: c.rejected.by_reason,
            pending_requests: 0,
            stale_dropped: 0,
            repeats_dropped: c.repeats,
        }
    }

    /// Items (sampleable steps) held now.
    pub fn item_count(&self) -> u64 {
        self.lock().selector.len()
    }

    /// Keys of every item held now, ascending (diagnostics and tests).
    pub fn item_keys(&self) -> Vec<u64> {
        let state = self.lock();
        let start = self.oldest(&state);
        (start..state.next_id)
            .filter(|&id| state.meta[self.slot(id)].item)
            .collect()
    }

    /// Id the next stored step gets (steps inserted since the table began).
    pub fn next_id(&self) -> u64 {
        self.lock().next_id
    }

    /// The limiter's counters.
    pub fn limiter_counters(&self) -> crate::limiter::LimiterCounters {
        self.lock().limiter.counters
    }

    /// Timeouts so far: (inserts, samples).
    pub fn timeouts(&self) -> (u64, u64) {
        let state = self.lock();
        (
            state.counters.insert_timeouts,
            state.counters.sample_timeouts,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RateLimiterConfig;
    use mmrl_shared::batch::BatchView;
    use mmrl_shared::wire::EnvSpecParams;
    use std::sync::Arc;

    pub(super) fn spec() -> EnvSpec {
        EnvSpec::new(&EnvSpecParams {
            task: "test/tiny",
            image: (1, 2, 2),
            proprio_size: 2,
            state_size: 1,
            action_low: &[-1.0],
            action_high: &[1.0],
            frame_stack: 2,
        })
        .unwrap()
    }

    pub(super) fn config(capacity: u64, min_size: u64) -> ReplayConfig {
        ReplayConfig {
            capacity,
            n_step: 2,
            workers: 2,
            rate_limiter: RateLimiterConfig {
                min_size_to_sample: min_size,
                insert_timeout_ms: 50,
                ..Default::default()
            },
            ..Default::default()
        }
    }

    /// Inserts step `index` of actor `actor` (slot 0) as an actor would number it: a FIRST
    /// starts the stream's next episode, any other step belongs to its newest one.
    pub(super) fn step(
        table: &Table,
        actor: u32,
        index: u32,
        flags: u8,
        reward: f32,
    ) -> Result<u64, InsertError> {
        let newest = {
            let state = table.lock();
            let key = (actor, 0);
            let open = state.episodes.get(&key).map(|open| open.episode);
            let closed = state.closed.get(&key).map(|closed| closed.episode);
            open.max(closed)
        };
        let episode = match newest {
            Some(newest) if flags & step_flags::FIRST != 0 => newest + 1,
            Some(newest) => newest,
            None => 0,
        };
        step_of(table, actor, episode, index, flags, reward)
    }

    /// Inserts step `index` of episode `episode` of actor `actor` (slot 0).
    pub(super) fn step_of(
        table: &Table,
        actor: u32,
        episode: u64,
        index: u32,
        flags: u8,
        reward: f32,
    ) -> Result<u64, InsertError> {
        let spec = table.spec;
        let layout = spec.step_layout();
        let mut payload = vec![0u8; layout.total];
        let v = index as f32;
        layout
            .write(
                &mut payload,
                &[index as u8; 4],
                &[v, -v],
                &[v * 10.0],
                &[0.5],
            )
            .unwrap();
        let header = StepHeader {
            schema_version: SCHEMA_VERSION,
            actor,
            env_slot: 0,
            step_index: index,
            episode,
            policy_version: 0,
            layout_hash: spec.layout_hash,
            reward,
            discount: if flags & step_flags::TERMINAL != 0 {
                0.0
            } else {
                1.0
            },
            flags,
            reserved: [0; 7],
        };
        table.insert(&header, &payload)
    }

    pub(super) fn request(
        table: &Table,
        batch: u32,
        n_step: u32,
        timeout_ms: u32,
    ) -> SampleRequest {
        SampleRequest {
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::TRANSITIONS,
            batch,
            n_step,
            sequence_len: 0,
            timeout_ms,
            gamma: 0.5,
            modalities: 0,
            request_id: 9,
            layout_hash: table.spec.layout_hash,
        }
    }

    #[test]
    fn items_appear_once_their_window_exists() {
        let table = Table::new(spec(), &config(100, 1)).unwrap();
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        step(&table, 0, 1, 0, 1.0).unwrap();
        assert_eq!(table.item_count(), 0, "n_step 2: step 0 needs step 2");
        step(&table, 0, 2, 0, 2.0).unwrap();
        assert_eq!(table.item_keys(), vec![0]);
        step(&table, 0, 3, step_flags::TERMINAL, 4.0).unwrap();
        assert_eq!(
            table.item_keys(),
            vec![0, 1, 2],
            "the terminal releases the nearer steps"
        );
    }

    #[test]
    fn n_step_return_stops_at_a_terminal() {
        let table = Table::new(spec(), &config(100, 1)).unwrap();
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        step(&table, 0, 1, 0, 1.0).unwrap();
        step(&table, 0, 2, step_flags::TERMINAL, 2.0).unwrap();
        let req = request(&table, 64, 2, 0);
        let mut out = vec![0u8; table.response_bytes(&req).unwrap()];
        table.sample_into(&req, &mut out).unwrap();
        let view = BatchView::parse(&out).unwrap();
        let keys = view.u64s("key").unwrap();
        let rewards = view.f32s("reward").unwrap();
        let discounts = view.f32s("discount").unwrap();
        let obs = view.u8s("obs").unwrap();
        for row in 0..64 {
            match keys[row] {
                0 => {
                    assert_eq!(rewards[row], 1.0 + 0.5 * 2.0);
                    assert_eq!(discounts[row], 0.0);
                    assert_eq!(&obs[row * 8..row * 8 + 8], &[0, 0, 0, 0, 0, 0, 0, 0]);
                }
                1 => {
                    assert_eq!(rewards[row], 2.0);
                    assert_eq!(discounts[row], 0.0);
                    assert_eq!(&obs[row * 8..row * 8 + 8], &[0, 0, 0, 0, 1, 1, 1, 1]);
                }
                key => panic!("key {key} is not an item"),
            }
        }
    }

    #[test]
    fn bad_steps_are_rejected_and_counted_by_reason() {
        let table = Table::new(spec(), &config(100, 1)).unwrap();
        let err = step(&table, 0, 1, 0, 0.0).unwrap_err();
        assert!(
            matches!(
                err,
                InsertError::Rejected {
                    reason: Reason::Invalid(Rejection::EpisodeOrder { .. }),
                    ..
                }
            ),
            "{err}"
        );
        let err = step(&table, 0, 0, step_flags::FIRST, f32::NAN).unwrap_err();
        assert!(
            matches!(
                err,
                InsertError::Rejected {
                    reason: Reason::Invalid(Rejection::NonFiniteReward),
                    ..
                }
            ),
            "{err}"
        );
        let err = step(
            &table,
            0,
            0,
            step_flags::FIRST | step_flags::TERMINAL | step_flags::TRUNCATED,
            0.0,
        )
        .unwrap_err();
        assert!(
            matches!(
                err,
                InsertError::Rejected {
                    reason: Reason::Invalid(Rejection::ConflictingFlags(_)),
                    ..
                }
            ),
            "{err}"
        );
        let header = StepHeader {
            schema_version: SCHEMA_VERSION,
            actor: 0,
            env_slot: 0,
            step_index: 0,
            episode: 0,
            policy_version: 0,
            layout_hash: 1234,
            reward: 0.0,
            discount: 1.0,
            flags: step_flags::FIRST,
            reserved: [0; 7],
        };
        let err = table.insert(&header, &[0u8; 3]).unwrap_err();
        assert!(err.to_string().contains("layout hash"), "{err}");
        let stats = table.stats();
        assert_eq!(stats.rejected, 4);
        assert_eq!(stats.rejected_by_reason[10], 1, "episode order");
        assert_eq!(stats.rejected_by_reason[1], 1, "layout hash");
        assert_eq!(stats.size, 0);
    }

    #[test]
    fn sampler_waits_for_min_size_then_is_served() {
        let table = Arc::new(Table::new(spec(), &config(100, 3)).unwrap());
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        let req = request(&table, 4, 1, 30);
        let mut out = vec![0u8; table.response_bytes(&req).unwrap()];
        let err = table.sample_into(&req, &mut out).unwrap_err();
        assert!(matches!(err, SampleError::Timeout { .. }), "{err}");
        assert_eq!(
            BatchView::parse(&out).unwrap().header.status,
            batch_status::TIMEOUT
        );
        // The header handed back is the one written (the server sends it as the user
        // header without decoding the payload).
        assert_eq!(
            err.header(req.request_id, table.spec.layout_hash),
            BatchView::parse(&out).unwrap().header
        );
        let inserter = {
            let table = Arc::clone(&table);
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(50));
                for index in 1..6 {
                    step(&table, 0, index, 0, 1.0).unwrap();
                }
            })
        };
        let req = request(&table, 4, 1, 5000);
        let summary = table.sample_into(&req, &mut out).unwrap();
        assert!(summary.waited);
        inserter.join().unwrap();
        assert_eq!(
            BatchView::parse(&out).unwrap().header.status,
            batch_status::OK
        );
        assert_eq!(summary.header, BatchView::parse(&out).unwrap().header);
        assert_eq!(table.stats().sample_waits, 2);
        assert_eq!(table.timeouts().1, 1);
    }

    #[test]
    fn inserter_waits_for_samples_under_a_ratio() {
        let mut cfg = config(100, 2);
        cfg.rate_limiter.samples_per_insert = Some(1.0);
        cfg.rate_limiter.error_buffer = 4.0;
        let table = Arc::new(Table::new(spec(), &cfg).unwrap());
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        let mut index = 1;
        let blocked = loop {
            match step(&table, 0, index, 0, 1.0) {
                Ok(_) => index += 1,
                Err(err) => break err,
            }
            assert!(index < 50, "the limiter never held the inserter");
        };
        assert!(
            matches!(
                blocked,
                InsertError::Timeout {
                    why: "the rate limiter",
                    ..
                }
            ),
            "{blocked}"
        );
        let items = table.item_count();
        assert_eq!(items, 2 + 4, "min_size 2 plus error buffer 4");
        let sampler = {
            let table = Arc::clone(&table);
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(20));
                let req = request(&table, 3, 1, 1000);
                let mut out = vec![0u8; table.response_bytes(&req).unwrap()];
                table.sample_into(&req, &mut out).unwrap();
            })
        };
        // The timed-out step was not stored; retry it with a wait long enough for the sample.
        let mut retried = Err(InsertError::Shutdown);
        for _ in 0..40 {
            retried = step(&table, 0, index, 0, 1.0);
            if retried.is_ok() {
                break;
            }
        }
        sampler.join().unwrap();
        assert!(retried.is_ok(), "{retried:?}");
        assert!(table.stats().insert_waits >= 2);
    }

    #[test]
    fn oversized_batches_and_deadlocking_configs_are_refused() {
        let mut cfg = config(100, 2);
        cfg.rate_limiter.samples_per_insert = Some(1.0);
        cfg.rate_limiter.error_buffer = 4.0;
        let table = Table::new(spec(), &cfg).unwrap();
        let req = request(&table, 9, 1, 0);
        assert!(table.response_bytes(&req).is_err());
        let mut out = vec![0u8; 1 << 16];
        let err = table.sample_into(&req, &mut out).unwrap_err();
        assert!(err.to_string().contains("wait forever"), "{err}");
        let view = BatchView::parse(&out).unwrap();
        assert_eq!(
            (view.header.status, view.header.detail),
            (batch_status::REJECTED, 12)
        );
        cfg.rate_limiter.min_size_to_sample = 1000;
        let err = Table::new(spec(), &cfg).unwrap_err();
        assert!(err.to_string().contains("never hold enough"), "{err}");
        let err = table
            .sample_into(&request(&table, 2, 3, 0), &mut out)
            .unwrap_err();
        assert!(
            matches!(
                err,
                SampleError::Rejected {
                    reason: Reason::Invalid(Rejection::RequestField {
                        field: "n_step",
                        ..
                    }),
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn a_step_sent_again_is_dropped_as_a_repeat_and_the_stream_goes_on() {
        let table = Table::new(spec(), &config(100, 1)).unwrap();
        let repeat = |table: &Table, episode, index, flags| {
            assert_eq!(
                step_of(table, 0, episode, index, flags, 1.0),
                Err(InsertError::Repeat)
            );
        };
        for index in 0..3 {
            let flags = if index == 0 { step_flags::FIRST } else { 0 };
            step_of(&table, 0, 7, index, flags, 1.0).unwrap();
        }
        // A resend of the open episode from its FIRST: nothing is stored twice, the open
        // episode is not cut, and it goes on at the next index.
        repeat(&table, 7, 0, step_flags::FIRST);
        repeat(&table, 7, 1, 0);
        repeat(&table, 7, 2, 0);
        step_of(&table, 0, 7, 3, step_flags::TERMINAL, 1.0).unwrap();
        // The closed episode's steps again, its last one too.
        repeat(&table, 7, 0, step_flags::FIRST);
        repeat(&table, 7, 3, step_flags::TERMINAL);
        let stats = table.stats();
        assert_eq!(
            (stats.inserts, stats.repeats_dropped, stats.rejected),
            (4, 5, 0)
        );
        assert_eq!(table.lock().counters.episodes_truncated, 0);
        // After the end, a later index of it is still out of order, not a repeat.
        assert!(matches!(
            step_of(&table, 0, 7, 4, 0, 1.0),
            Err(InsertError::Rejected { .. })
        ));
        // An actor that died: its open episode is cut, and its steps that come again later
        // are repeats, not a new copy of the episode.
        step_of(&table, 0, 8, 0, step_flags::FIRST, 1.0).unwrap();
        step_of(&table, 0, 8, 1, 0, 1.0).unwrap();
        assert_eq!(table.close_actor(0), 1);
        repeat(&table, 8, 0, step_flags::FIRST);
        // A restarted actor (another base) starts its own episode.
        step_of(&table, 0, 1 << 40, 0, step_flags::FIRST, 1.0).unwrap();
        assert_eq!(table.stats().inserts, 7);
    }

    #[test]
    fn close_actor_truncates_and_bootstraps() {
        let table = Table::new(spec(), &config(100, 1)).unwrap();
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        step(&table, 0, 1, 0, 1.0).unwrap();
        assert_eq!(table.item_count(), 0);
        assert_eq!(table.close_actor(0), 1);
        assert_eq!(table.item_keys(), vec![0]);
        let req = request(&table, 8, 2, 0);
        let mut out = vec![0u8; table.response_bytes(&req).unwrap()];
        table.sample_into(&req, &mut out).unwrap();
        let view = BatchView::parse(&out).unwrap();
        assert!(
            view.f32s("discount").unwrap().iter().all(|&d| d == 0.5),
            "bootstraps through truncation"
        );
        assert!(view.f32s("reward").unwrap().iter().all(|&r| r == 1.0));
        // The actor comes back mid-episode: refused until a FIRST step.
        assert!(step(&table, 0, 2, 0, 1.0).is_err());
    }

    #[test]
    fn a_pin_reads_only_the_steps_it_covers_and_releases_them_on_advance_and_drop() {
        let table = Table::new(spec(), &config(16, 1)).unwrap();
        for index in 0..4 {
            let flags = if index == 0 { step_flags::FIRST } else { 0 };
            step(&table, 0, index, flags, 1.0).unwrap();
        }
        let mut state = table.lock();
        let mut pin = table.pin(&mut state, 1);
        drop(state);
        step(&table, 0, 4, 0, 1.0).unwrap();
        let blank = |record: &[u8]| record.iter().all(|&b| b == 0);
        // Step 2's frame is [2; 4]: a real record; 0 (before the pin) and 4 (stored after
        // it) are not covered and read blank.
        assert_eq!(&pin.record(2)[..4], &[2; 4]);
        assert!(blank(pin.record(0)) && blank(pin.record(4)));
        assert_eq!(pin.record(3), table.record_locked(&table.lock(), 3));
        // A covered, stored step is never rewritten while pinned.
        assert!(table.fill_record(&mut table.lock(), 2, |_| ()).is_none());
        pin.advance(3);
        assert!(blank(pin.record(2)), "released by advance");
        assert_eq!(table.lock().pins, vec![(0, 3)]);
        drop(pin);
        assert!(table.lock().pins.is_empty(), "released by drop");
        assert!(blank(table.record_locked(&table.lock(), 99)), "not stored");
    }

    #[test]
    fn a_pinned_slot_is_never_overwritten() {
        let table = Table::new(spec(), &config(16, 1)).unwrap();
        let slots = table.geometry.slots;
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        let mut state = table.lock();
        let pin = table.pin(&mut state, 0);
        drop(state);
        for index in 1..slots as u32 {
            step(&table, 0, index, 0, 1.0).unwrap();
        }
        // The next insert would reuse step 0's slot while a reader holds it.
        let err = step(&table, 0, slots as u32, 0, 1.0).unwrap_err();
        assert!(
            matches!(
                err,
                InsertError::Timeout {
                    why: "a batch reading the oldest slot",
                    ..
                }
            ),
            "{err}"
        );
        drop(pin);
        step(&table, 0, slots as u32, 0, 1.0).unwrap();
        assert_eq!(table.stats().size, 16);
    }

    #[test]
    fn the_byte_budget_caps_the_capacity() {
        let mut cfg = config(1000, 1);
        let per_step = Table::new(spec(), &cfg).unwrap().bytes_per_step() as u64;
        cfg.byte_budget = 200 * per_step;
        let table = Table::new(spec(), &cfg).unwrap();
        assert!(
            table.capacity() < 200 && table.capacity() > 150,
            "{}",
            table.capacity()
        );
        assert!(table.geometry.slots * per_step <= cfg.byte_budget);
        cfg.byte_budget = 3 * per_step;
        let err = Table::new(spec(), &cfg).unwrap_err();
        assert!(matches!(err, TableError::BudgetTooSmall { .. }), "{err}");
    }

    #[test]
    fn every_byte_of_the_response_is_written() {
        let table = Table::new(spec(), &config(100, 1)).unwrap();
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        for index in 1..4 {
            step(&table, 0, index, 0, 1.0).unwrap();
        }
        let req = request(&table, 3, 1, 0);
        let total = table.response_bytes(&req).unwrap();
        // Poison the buffer: what the table does not write as data must come back zero.
        let mut out = vec![0xAAu8; total + 100];
        table.sample_into(&req, &mut out).unwrap();
        let layout = BatchLayout::transitions(&table.spec, 3);
        let mut end = HEADER_BYTES;
        assert!(
            out[ENCODED_HEADER_BYTES..HEADER_BYTES]
                .iter()
                .all(|&b| b == 0)
        );
        for array in &layout.arrays {
            assert!(
                out[end..array.offset].iter().all(|&b| b == 0),
                "gap before {}",
                array.name
            );
            end = array.offset + 3 * array.row_bytes;
        }
        assert!(out[end..].iter().all(|&b| b == 0), "tail");
        // A refusal zeroes everything after its header.
        let mut out = vec![0xAAu8; total];
        let mut bad = req;
        bad.kind = 99;
        assert!(table.sample_into(&bad, &mut out).is_err());
        assert!(out[ENCODED_HEADER_BYTES..].iter().all(|&b| b == 0));
    }

    #[test]
    fn a_modality_mask_leaves_the_other_modalities_out_and_copies_the_rest_in_place() {
        use mmrl_shared::wire::modality_bits;
        let table = Table::new(spec(), &config(100, 1)).unwrap();
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        for index in 1..8 {
            step(&table, 0, index, 0, 1.0).unwrap();
        }
        let full = request(&table, 4, 1, 0);
        // Proprio, and the items' keys to check the rows by.
        let masked = SampleRequest {
            modalities: modality_bits::PROPRIO | modality_bits::ITEM_INFO,
            ..full
        };
        let full_bytes = table.response_bytes(&full).unwrap();
        let masked_bytes = table.response_bytes(&masked).unwrap();
        assert!(masked_bytes < full_bytes, "{masked_bytes} vs {full_bytes}");
        // Poisoned: every byte must be written (data or zero gaps).
        let mut out = vec![0xAAu8; masked_bytes];
        table.sample_into(&masked, &mut out).unwrap();
        let view = BatchView::parse(&out).unwrap();
        for absent in ["obs", "next_obs", "state", "next_state"] {
            assert!(view.array(absent).is_none(), "{absent} was sent");
        }
        // Step i's proprio is [i, −i]; item t's next step (n = 1) is t + 1.
        let keys = view.u64s("key").unwrap();
        let proprio = view.f32s("proprio").unwrap();
        let next = view.f32s("next_proprio").unwrap();
        for (row, &key) in keys.iter().enumerate() {
            let v = key as f32;
            assert_eq!(&proprio[2 * row..2 * row + 2], &[v, -v], "row {row}");
            assert_eq!(
                &next[2 * row..2 * row + 2],
                &[v + 1.0, -v - 1.0],
                "row {row}"
            );
        }
        assert_eq!(view.f32s("action").unwrap().len(), 4);
        let layout = BatchLayout::transitions_of(
            &table.spec,
            4,
            modality_bits::PROPRIO | modality_bits::ITEM_INFO,
        );
        let mut end = HEADER_BYTES;
        for array in &layout.arrays {
            assert!(
                out[end..array.offset].iter().all(|&b| b == 0),
                "gap before {}",
                array.name
            );
            end = array.offset + 4 * array.row_bytes;
        }
        assert!(out[end..].iter().all(|&b| b == 0), "tail");
        // Without the item-info bit (what a learner asks for) no key or weight is sent.
        let learner = SampleRequest {
            modalities: modality_bits::PROPRIO,
            ..full
        };
        let mut out = vec![0u8; table.response_bytes(&learner).unwrap()];
        table.sample_into(&learner, &mut out).unwrap();
        let view = BatchView::parse(&out).unwrap();
        for absent in ["key", "priority_weight", "obs"] {
            assert!(view.array(absent).is_none(), "{absent} was sent");
        }
        assert_eq!(view.f32s("proprio").unwrap().len(), 8);
        // A bit no array has is refused.
        let bad = SampleRequest {
            modalities: 16,
            ..full
        };
        assert!(table.response_bytes(&bad).is_err());
    }

    #[test]
    fn priorities_steer_sampling() {
        let mut cfg = config(100, 1);
        cfg.selector = SelectorKind::Prioritized;
        let table = Table::new(spec(), &cfg).unwrap();
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        for index in 1..6 {
            step(&table, 0, index, 0, 1.0).unwrap();
        }
        step(&table, 0, 6, step_flags::TERMINAL, 1.0).unwrap();
        let keys = table.item_keys();
        let updates: Vec<(u64, f64)> = keys
            .iter()
            .map(|&k| (k, if k == 3 { 1000.0 } else { 1e-6 }))
            .collect();
        assert_eq!(table.update_priorities(&updates).unwrap(), keys.len());
        assert!(table.update_priorities(&[(3, f64::NAN)]).is_err());
        let req = request(&table, 100, 1, 0);
        let mut out = vec![0u8; table.response_bytes(&req).unwrap()];
        table.sample_into(&req, &mut out).unwrap();
        let view = BatchView::parse(&out).unwrap();
        let picked = view.u64s("key").unwrap();
        assert!(
            picked.iter().filter(|&&k| k == 3).count() >= 95,
            "{picked:?}"
        );
        let weights = view.f32s("priority_weight").unwrap();
        assert!(weights.iter().all(|&w| w > 0.0 && w <= 1.0));
    }

    #[test]
    fn fifo_with_max_times_sampled_is_a_queue() {
        let mut cfg = config(100, 1);
        cfg.selector = SelectorKind::Fifo;
        cfg.max_times_sampled = 1;
        let table = Table::new(spec(), &cfg).unwrap();
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        for index in 1..5 {
            step(&table, 0, index, 0, 1.0).unwrap();
        }
        step(&table, 0, 5, step_flags::TERMINAL, 1.0).unwrap();
        let req = request(&table, 2, 1, 0);
        let mut out = vec![0u8; table.response_bytes(&req).unwrap()];
        let mut seen = Vec::new();
        for _ in 0..2 {
            table.sample_into(&req, &mut out).unwrap();
            seen.extend(BatchView::parse(&out).unwrap().u64s("key").unwrap());
        }
        assert_eq!(seen, vec![0, 1, 2, 3]);
        assert_eq!(table.item_keys(), vec![4]);
        assert!(
            table.sample_into(&req, &mut out).is_err(),
            "one item left, a batch of 2 waits"
        );
    }
}
