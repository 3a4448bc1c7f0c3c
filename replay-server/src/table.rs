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

use std::collections::HashMap;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use mmrl_shared::wire::{
    EnvSpec, ReplayStats, SCHEMA_VERSION, SampleRequest, StepHeader, StepLayout, batch_status,
    sample_kind, step_flags,
};

use mmrl_shared::validate::{
    OpenStream, REJECTION_KINDS, Rejection, RejectionCounts, RequestLimits, StreamEvent,
    check_sample_request, check_step, episode_order,
};

use std::mem::MaybeUninit;

use crate::batch::{
    ArraySpec, BatchLayout, ENCODED_HEADER_BYTES, HEADER_BYTES, empty_header, encode_header,
};

type Out = MaybeUninit<u8>;

/// Writes an encoded header into possibly uninitialized response memory.
fn put_header(header: &mmrl_shared::wire::BatchHeader, out: &mut [Out]) {
    let mut bytes = [0u8; ENCODED_HEADER_BYTES];
    encode_header(header, &mut bytes);
    out[..ENCODED_HEADER_BYTES].write_copy_of_slice(&bytes);
}

fn zero(out: &mut [Out]) {
    for byte in out {
        byte.write(0);
    }
}
use crate::config::{ReplayConfig, SelectorKind};
use crate::limiter::{LimiterError, RateLimiter};
use crate::ring::{Ring, RingAllocError};
use crate::selector::{Selector, SplitMix64};

#[cfg(target_endian = "big")]
compile_error!("the replay table copies little-endian wire f32s verbatim into batches");

/// "No step" in links.
pub const NONE: u64 = u64::MAX;
/// Largest batch a request may ask for.
pub const MAX_BATCH: u32 = 1 << 16;

/// Why a step or request was refused. Validation failures are the shared
/// [`Rejection`]s (their code indexes `ReplayStats::rejected_by_reason`); the rest are
/// the table's own refusals of a well-formed request, counted under
/// [`TABLE_REFUSAL_SLOT`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reason {
    /// A field read from shared memory failed validation.
    Invalid(Rejection),
    /// The response buffer is too small for the batch.
    BufferTooSmall,
    /// No episode in the table is long enough for the requested sequence.
    SequenceUnavailable,
    /// A priority update that is negative or not finite.
    BadPriority,
}

/// `rejected_by_reason` slot of the table's own refusals (after the shared codes).
pub const TABLE_REFUSAL_SLOT: usize = REJECTION_KINDS;

impl Reason {
    /// The `detail` code of a REJECTED batch header: the [`Rejection::code`], or 32 +
    /// the table refusal's index.
    pub fn code(self) -> u32 {
        match self {
            Reason::Invalid(rejection) => rejection.code() as u32,
            Reason::BufferTooSmall => 32,
            Reason::SequenceUnavailable => 33,
            Reason::BadPriority => 34,
        }
    }

    /// Index into `ReplayStats::rejected_by_reason`.
    pub fn stat_slot(self) -> usize {
        match self {
            Reason::Invalid(rejection) => rejection.code(),
            _ => TABLE_REFUSAL_SLOT,
        }
    }

    /// A short name for logs.
    pub fn name(self) -> &'static str {
        match self {
            Reason::Invalid(rejection) => Rejection::name_of(rejection.code()),
            Reason::BufferTooSmall => "buffer_too_small",
            Reason::SequenceUnavailable => "sequence_unavailable",
            Reason::BadPriority => "bad_priority",
        }
    }
}

/// Why a table could not be built.
#[derive(Debug, thiserror::Error)]
pub enum TableError {
    /// The rate-limiter settings were refused.
    #[error("rate limiter: {0}")]
    Limiter(#[from] LimiterError),
    /// The ring could not be allocated.
    #[error(transparent)]
    Alloc(#[from] RingAllocError),
    /// A setting that must be at least 1 is 0.
    #[error("{field} must be at least 1")]
    Zero {
        /// The setting (`capacity`, `n_step`).
        field: &'static str,
    },
    /// The byte budget holds fewer steps than one item's frame stack and n-step window.
    #[error(
        "byte_budget {budget} holds {fits} steps of {per_step} bytes; the table needs at \
         least frame_stack + n_step + 1 = {needed}"
    )]
    BudgetTooSmall {
        /// The configured `byte_budget` in bytes.
        budget: u64,
        /// Bytes one step takes (ring record, metadata, selector entry).
        per_step: usize,
        /// Steps the budget holds.
        fits: u64,
        /// Steps the table needs at least (`frame_stack + n_step + 1`).
        needed: u64,
    },
    /// A priority or importance exponent is negative or not finite.
    #[error("{name} = {value} must be a finite number >= 0")]
    BadExponent {
        /// The setting (`priority_exponent`, `importance_exponent`).
        name: &'static str,
        /// Its configured value.
        value: f64,
    },
}

/// Why an insert did not store the step.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InsertError {
    /// The step failed validation or came out of its episode's order.
    #[error("step rejected ({}): {detail}", reason.name())]
    Rejected {
        /// Why, as counted in the stats.
        reason: Reason,
        /// What was wrong, for logs.
        detail: String,
    },
    /// The insert waited its whole timeout.
    #[error("insert waited {waited_ms} ms for {why} and timed out")]
    Timeout {
        /// Milliseconds waited.
        waited_ms: u64,
        /// What it waited for (the rate limiter, or a batch reading the oldest slot).
        why: &'static str,
    },
    /// The insert would have to wait, and its timeout is 0.
    #[error("insert would wait for {why}")]
    WouldWait {
        /// What it would wait for (the rate limiter, or a batch reading the oldest slot).
        why: &'static str,
    },
    /// The table is shutting down.
    #[error("the table is shutting down")]
    Shutdown,
}

/// Why a sample request was not served (a header saying so was written when it fits).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SampleError {
    /// The request failed validation or cannot be served by this table.
    #[error("request rejected ({}): {detail}", reason.name())]
    Rejected {
        /// Why, as counted in the stats and sent in the header's `detail`.
        reason: Reason,
        /// What was wrong, for logs.
        detail: String,
    },
    /// The request waited its whole timeout.
    #[error("sample waited {waited_ms} ms for {why} and timed out")]
    Timeout {
        /// Milliseconds waited.
        waited_ms: u64,
        /// What it waited for (the rate limiter, or items in the table).
        why: &'static str,
    },
    /// The table is shutting down.
    #[error("the table is shutting down")]
    Shutdown,
}

/// What a served batch held.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleSummary {
    /// Rows.
    pub rows: usize,
    /// Bytes of the response used.
    pub bytes: usize,
    /// Whether the request had to wait for the rate limiter or an empty table.
    pub waited: bool,
}

/// Per-step metadata (the payload lives in the ring).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StepMeta {
    /// Global id held by this slot, or NONE.
    pub id: u64,
    /// Previous step of the episode, or NONE at its first step.
    pub prev: u64,
    /// Next step of the episode, or NONE (not arrived, or the episode ended here).
    pub next: u64,
    pub episode: u64,
    pub policy_version: u64,
    pub actor: u32,
    pub env_slot: u32,
    pub step_index: u32,
    pub times_sampled: u32,
    pub reward: f32,
    pub discount: f32,
    pub flags: u8,
    /// Held by the selector.
    pub item: bool,
}

impl StepMeta {
    pub(crate) const EMPTY: StepMeta = StepMeta {
        id: NONE,
        prev: NONE,
        next: NONE,
        episode: 0,
        policy_version: 0,
        actor: 0,
        env_slot: 0,
        step_index: 0,
        times_sampled: 0,
        reward: 0.0,
        discount: 0.0,
        flags: 0,
        item: false,
    };

    fn ends(&self) -> bool {
        self.flags & (step_flags::TERMINAL | step_flags::TRUNCATED) != 0
    }
}

/// The open episode of one (actor, env slot).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct OpenEpisode {
    pub episode: u64,
    pub last_id: u64,
    pub last_index: u32,
}

/// Event counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct Counters {
    pub steps_inserted: u64,
    pub items_sampled: u64,
    pub batches: u64,
    pub insert_waits: u64,
    pub sample_waits: u64,
    pub insert_timeouts: u64,
    pub sample_timeouts: u64,
    pub episodes_truncated: u64,
    pub rejected: RejectionCounts,
}

/// Everything behind the table lock.
#[derive(Debug)]
pub(crate) struct State {
    pub next_id: u64,
    pub meta: Vec<StepMeta>,
    pub episodes: HashMap<(u32, u32), OpenEpisode>,
    pub selector: Selector,
    pub limiter: RateLimiter,
    /// In-flight readers: (pin id, oldest step id they read).
    pub pins: Vec<(u64, u64)>,
    pub next_pin: u64,
    pub rng: SplitMix64,
    pub counters: Counters,
    pub shutdown: bool,
    /// With a journal attached: the episodes closed as truncated since its last append,
    /// as (`next_id` when it happened, the episode's last step id), in order.
    pub truncations: Option<Vec<(u64, u64)>>,
}

/// Sizes derived from the config.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Geometry {
    /// Steps held (logical capacity).
    pub capacity: u64,
    /// Ring slots (capacity plus slack for in-flight readers).
    pub slots: u64,
}

/// The replay table (see the module doc).
#[derive(Debug)]
pub struct Table {
    pub(crate) spec: EnvSpec,
    pub(crate) layout: StepLayout,
    pub(crate) config: ReplayConfig,
    pub(crate) geometry: Geometry,
    pub(crate) ring: Ring,
    pub(crate) state: Mutex<State>,
    changed: Condvar,
    frame_stack: u64,
    n_step: u32,
    workers: usize,
}

fn recover<T>(result: std::sync::LockResult<T>) -> T {
    result.unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl Table {
    /// Builds an empty table for `spec`, checking the config (rate-limiter deadlocks,
    /// budget) and allocating the ring.
    pub fn new(spec: EnvSpec, config: &ReplayConfig) -> Result<Self, TableError> {
        let (geometry, limiter) = Self::check(spec, config)?;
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
        Self::check(spec, config).map(|(geometry, _)| geometry.capacity)
    }

    fn check(spec: EnvSpec, config: &ReplayConfig) -> Result<(Geometry, RateLimiter), TableError> {
        if config.capacity == 0 {
            return Err(TableError::Zero { field: "capacity" });
        }
        if config.n_step == 0 {
            return Err(TableError::Zero { field: "n_step" });
        }
        for (name, value) in [
            ("priority_exponent", config.priority_exponent),
            ("importance_exponent", config.importance_exponent),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(TableError::BadExponent { name, value });
            }
        }
        let layout = spec.step_layout();
        let record = layout.total.max(1).next_multiple_of(64);
        let selector_bytes = match config.selector {
            SelectorKind::Uniform => 12,
            SelectorKind::Prioritized => 32,
            SelectorKind::Fifo | SelectorKind::Lifo => 24,
        };
        let per_step = record + std::mem::size_of::<StepMeta>() + selector_bytes;
        let fits = config.byte_budget / per_step as u64;
        // Keep room in the budget for the ring's slack slots (about 1/32 of the capacity).
        let mut capacity = config.capacity.min(fits.saturating_sub((fits / 33).max(8)));
        let needed = u64::from(spec.frame_stack) + u64::from(config.n_step) + 1;
        if capacity < needed {
            return Err(TableError::BudgetTooSmall {
                budget: config.byte_budget,
                per_step,
                fits,
                needed,
            });
        }
        capacity = capacity.max(needed);
        let slack = (capacity / 32)
            .max(8)
            .min(fits.saturating_sub(capacity))
            .max(1);
        let geometry = Geometry {
            capacity,
            slots: capacity + slack,
        };
        let limiter = RateLimiter::new(&config.rate_limiter, capacity, config.max_times_sampled)?;
        Ok((geometry, limiter))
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
        let selector = match self.config.selector {
            SelectorKind::Uniform => 12,
            SelectorKind::Prioritized => 32,
            SelectorKind::Fifo | SelectorKind::Lifo => 24,
        };
        self.ring.record_bytes() + std::mem::size_of::<StepMeta>() + selector
    }

    /// Response bytes a request needs (header included), or the rejection.
    pub fn response_bytes(&self, request: &SampleRequest) -> Result<usize, SampleError> {
        self.request_layout(request)
            .map(|layout| layout.total)
            .map_err(|(reason, detail)| SampleError::Rejected { reason, detail })
    }

    pub(crate) fn lock(&self) -> MutexGuard<'_, State> {
        recover(self.state.lock())
    }

    pub(crate) fn notify(&self) {
        self.changed.notify_all();
    }

    /// Wakes every waiter with a shutdown answer; later inserts and samples fail.
    pub fn shutdown(&self) {
        self.lock().shutdown = true;
        self.notify();
    }

    /// Pins steps from `oldest_read` on: no insert overwrites their slots until unpinned.
    pub(crate) fn pin(&self, state: &mut State, oldest_read: u64) -> u64 {
        let pin = state.next_pin;
        state.next_pin += 1;
        state.pins.push((pin, oldest_read));
        pin
    }

    /// Moves a pin forward (a reader that finished its oldest steps).
    pub(crate) fn repin(&self, pin: u64, oldest_read: u64) {
        let mut state = self.lock();
        if let Some(entry) = state.pins.iter_mut().find(|(id, _)| *id == pin) {
            entry.1 = oldest_read;
        }
        drop(state);
        self.notify();
    }

    /// Drops a pin.
    pub(crate) fn unpin(&self, pin: u64) {
        let mut state = self.lock();
        state.pins.retain(|&(id, _)| id != pin);
        drop(state);
        self.notify();
    }

    pub(crate) fn slot(&self, id: u64) -> usize {
        (id % self.geometry.slots) as usize
    }

    pub(crate) fn oldest(&self, state: &State) -> u64 {
        state.next_id.saturating_sub(self.geometry.capacity)
    }

    fn present(&self, state: &State, id: u64) -> bool {
        id != NONE && id < state.next_id && id >= self.oldest(state)
    }

    fn count_reject(&self, reason: Reason) {
        self.lock().counters.rejected.count_slot(reason.stat_slot());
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

    /// Closes, as truncated, the open episode whose last step is `last_id` (a journaled
    /// truncation during a restore); false when no open episode ends there.
    pub(crate) fn close_restored(&self, last_id: u64) -> bool {
        let mut state = self.lock();
        let Some(key) = state
            .episodes
            .iter()
            .find(|(_, open)| open.last_id == last_id)
            .map(|(key, _)| *key)
        else {
            return false;
        };
        if let Some(open) = state.episodes.remove(&key) {
            self.truncate_open(&mut state, open);
        }
        drop(state);
        self.notify();
        true
    }

    fn admit(
        &self,
        header: &StepHeader,
        payload: &[u8],
        timeout: Duration,
        limited: bool,
    ) -> Result<u64, InsertError> {
        if let Err(rejection) = check_step(&self.spec, header, payload) {
            let reason = Reason::Invalid(rejection);
            self.count_reject(reason);
            let detail = match rejection {
                Rejection::LayoutHash { .. } => format!("{rejection}; replay table: {}", self.spec),
                _ => rejection.to_string(),
            };
            return Err(InsertError::Rejected { reason, detail });
        }
        let start = Instant::now();
        let deadline = start + timeout;
        let mut state = self.lock();
        let mut waited = false;
        loop {
            if state.shutdown {
                return Err(InsertError::Shutdown);
            }
            let limiter_ok = !limited || state.limiter.can_insert(1);
            let id = state.next_id;
            let reused = id.checked_sub(self.geometry.slots);
            let pin_ok = reused.is_none_or(|old| state.pins.iter().all(|&(_, min)| min > old));
            if limiter_ok && pin_ok {
                break;
            }
            if timeout.is_zero() {
                return Err(InsertError::WouldWait {
                    why: if limiter_ok {
                        "a batch reading the oldest slot"
                    } else {
                        "the rate limiter"
                    },
                });
            }
            if !waited {
                waited = true;
                state.counters.insert_waits += 1;
            }
            let now = Instant::now();
            if now >= deadline {
                state.counters.insert_timeouts += 1;
                return Err(InsertError::Timeout {
                    waited_ms: (now - start).as_millis() as u64,
                    why: if limiter_ok {
                        "a batch reading the oldest slot"
                    } else {
                        "the rate limiter"
                    },
                });
            }
            state = recover(self.changed.wait_timeout(state, deadline - now)).0;
        }
        let key = (header.actor, header.env_slot);
        let open = state.episodes.get(&key).copied();
        let prev = match episode_order(
            open.map(|open| OpenStream {
                episode: open.episode,
                last_index: open.last_index,
            }),
            header,
        ) {
            Ok(StreamEvent::Starts { .. }) => {
                if let Some(open) = state.episodes.remove(&key) {
                    tracing::warn!(
                        actor = key.0,
                        slot = key.1,
                        episode = open.episode,
                        "a new episode began while one was open (the actor restarted); the \
                         open episode ends as truncated"
                    );
                    self.truncate_open(&mut state, open);
                }
                NONE
            }
            Ok(StreamEvent::Continues) => open.map_or(NONE, |open| open.last_id),
            Err(rejection) => {
                let reason = Reason::Invalid(rejection);
                state.counters.rejected.count_slot(reason.stat_slot());
                let detail = match state.episodes.remove(&key) {
                    Some(open) => {
                        self.truncate_open(&mut state, open);
                        format!(
                            "actor {} slot {}: step {} of episode {} after step {} of episode \
                             {}; the open episode was closed as truncated",
                            key.0,
                            key.1,
                            header.step_index,
                            header.episode,
                            open.last_index,
                            open.episode
                        )
                    }
                    None => format!(
                        "actor {} slot {}: step {} of episode {} without an open episode \
                         (its FIRST step is missing)",
                        key.0, key.1, header.step_index, header.episode
                    ),
                };
                drop(state);
                self.notify();
                return Err(InsertError::Rejected { reason, detail });
            }
        };
        let id = state.next_id;
        state.next_id = id + 1;
        if let Some(evicted) = (id + 1).checked_sub(self.geometry.capacity + 1) {
            self.evict(&mut state, evicted);
        }
        let slot = self.slot(id);
        state.meta[slot] = StepMeta {
            id,
            prev,
            next: NONE,
            episode: header.episode,
            policy_version: header.policy_version,
            actor: header.actor,
            env_slot: header.env_slot,
            step_index: header.step_index,
            times_sampled: 0,
            reward: header.reward,
            discount: header.discount,
            flags: header.flags,
            item: false,
        };
        // SAFETY: under the lock; the loop above saw no pin on the step this slot held.
        unsafe { self.ring.record_mut(slot)[..payload.len()].copy_from_slice(payload) };
        if prev != NONE {
            let prev_slot = self.slot(prev);
            if state.meta[prev_slot].id == prev {
                state.meta[prev_slot].next = id;
            }
        }
        let ends = header.flags & (step_flags::TERMINAL | step_flags::TRUNCATED) != 0;
        if ends {
            state.episodes.remove(&key);
        } else {
            state.episodes.insert(
                key,
                OpenEpisode {
                    episode: header.episode,
                    last_id: id,
                    last_index: header.step_index,
                },
            );
        }
        self.release_ready(&mut state, id, ends, true);
        state.counters.steps_inserted += 1;
        drop(state);
        self.notify();
        Ok(id)
    }

    /// Closes every open episode of an actor as truncated (it died or restarted); returns
    /// how many were closed.
    pub fn close_actor(&self, actor: u32) -> usize {
        let mut state = self.lock();
        let mut keys: Vec<(u32, u32)> = state
            .episodes
            .keys()
            .filter(|key| key.0 == actor)
            .copied()
            .collect();
        keys.sort_unstable();
        for key in &keys {
            if let Some(open) = state.episodes.remove(key) {
                self.truncate_open(&mut state, open);
            }
        }
        drop(state);
        self.notify();
        keys.len()
    }

    /// Marks the last step of an open episode truncated and makes the steps whose window
    /// it shortened sampleable.
    fn truncate_open(&self, state: &mut State, open: OpenEpisode) {
        state.counters.episodes_truncated += 1;
        let next_id = state.next_id;
        if let Some(truncations) = &mut state.truncations {
            truncations.push((next_id, open.last_id));
        }
        if !self.present(state, open.last_id) {
            return;
        }
        let slot = self.slot(open.last_id);
        state.meta[slot].flags |= step_flags::TRUNCATED;
        self.release_ready(state, open.last_id, true, false);
    }

    /// After step `id` arrived: its n-th predecessor becomes an item (when `with_nth`),
    /// and when the episode ends here, every nearer predecessor too.
    fn release_ready(&self, state: &mut State, id: u64, ends: bool, with_nth: bool) {
        let mut current = id;
        let mut made = 0;
        for k in 1..=self.n_step {
            let prev = state.meta[self.slot(current)].prev;
            if !self.present(state, prev) {
                break;
            }
            current = prev;
            if (k == self.n_step && with_nth) || (k < self.n_step && ends) {
                made += self.make_item(state, current);
            }
        }
        state.limiter.inserted(made);
    }

    /// Makes step `id` an item if it and the steps of its frame stack are present.
    fn make_item(&self, state: &mut State, id: u64) -> u64 {
        if !self.present(state, id) || state.meta[self.slot(id)].item {
            return 0;
        }
        let mut current = id;
        for _ in 1..self.frame_stack {
            let meta = &state.meta[self.slot(current)];
            if meta.flags & step_flags::FIRST != 0 {
                break;
            }
            if !self.present(state, meta.prev) {
                return 0;
            }
            current = meta.prev;
        }
        let slot = self.slot(id);
        state.meta[slot].item = true;
        state.selector.insert(id, slot, None);
        1
    }

    fn remove_item(&self, state: &mut State, id: u64) {
        let slot = self.slot(id);
        if state.meta[slot].id == id && state.meta[slot].item {
            state.meta[slot].item = false;
            state
                .selector
                .remove(id, slot, self.geometry.slots as usize);
            state.limiter.deleted(1);
        }
    }

    /// Step `id` left the table: drop its item and the items whose stack reaches it.
    fn evict(&self, state: &mut State, id: u64) {
        let slot = self.slot(id);
        if state.meta[slot].id != id {
            return;
        }
        self.remove_item(state, id);
        let mut current = id;
        for _ in 1..self.frame_stack {
            let next = state.meta[self.slot(current)].next;
            if next == NONE {
                break;
            }
            self.remove_item(state, next);
            current = next;
        }
    }

    /// Actors that have an open episode in the table, ascending.
    pub fn actors_with_open_episodes(&self) -> Vec<u32> {
        let state = self.lock();
        let mut actors: Vec<u32> = state.episodes.keys().map(|key| key.0).collect();
        actors.sort_unstable();
        actors.dedup();
        actors
    }

    /// Sets priorities of items by key (the learner's TD errors); keys no longer held are
    /// skipped. Returns how many were applied.
    pub fn update_priorities(&self, updates: &[(u64, f64)]) -> Result<usize, SampleError> {
        let mut state = self.lock();
        let mut applied = 0;
        for &(key, priority) in updates {
            if !(priority.is_finite() && priority >= 0.0) {
                state
                    .counters
                    .rejected
                    .count_slot(Reason::BadPriority.stat_slot());
                return Err(SampleError::Rejected {
                    reason: Reason::BadPriority,
                    detail: format!("priority {priority} for key {key}"),
                });
            }
            if self.present(&state, key) && state.meta[self.slot(key)].item {
                let slot = self.slot(key);
                state
                    .selector
                    .set_priority(slot, priority.powf(self.config.priority_exponent));
                applied += 1;
            }
        }
        Ok(applied)
    }

    fn request_layout(&self, request: &SampleRequest) -> Result<BatchLayout, (Reason, String)> {
        let max_batch = self.lock().limiter.max_batch().min(u64::from(MAX_BATCH)) as u32;
        let limits = RequestLimits {
            max_batch,
            max_n_step: self.n_step,
            max_sequence_len: self.geometry.capacity.min(u64::from(u32::MAX)) as u32,
        };
        if let Err(rejection) = check_sample_request(&self.spec, request, &limits) {
            let detail = match rejection {
                Rejection::RequestField { field: "batch", .. } if max_batch < MAX_BATCH => format!(
                    "{rejection}: the rate limiter's error buffer admits at most {max_batch} \
                     samples at once, a larger batch would wait forever"
                ),
                Rejection::LayoutHash { .. } => format!("{rejection}; replay table: {}", self.spec),
                _ => rejection.to_string(),
            };
            return Err((Reason::Invalid(rejection), detail));
        }
        let batch = request.batch as usize;
        Ok(match request.kind {
            sample_kind::TRANSITIONS => BatchLayout::transitions(&self.spec, batch),
            _ => BatchLayout::sequences(&self.spec, batch, request.sequence_len as usize),
        })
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
        match self.sample_impl(request, out, workers) {
            Ok((summary, layout)) => {
                zero(&mut out[ENCODED_HEADER_BYTES..HEADER_BYTES]);
                let mut end = HEADER_BYTES;
                for array in &layout.arrays {
                    zero(&mut out[end..array.offset]);
                    end = array.offset + layout.rows * array.row_bytes;
                }
                zero(&mut out[end..]);
                Ok(summary)
            }
            Err(err) => {
                if err == SampleError::Shutdown && out.len() >= HEADER_BYTES {
                    let header = empty_header(
                        batch_status::SHUTDOWN,
                        0,
                        request.request_id,
                        self.spec.layout_hash,
                    );
                    put_header(&header, out);
                }
                let written = if out.len() >= HEADER_BYTES {
                    ENCODED_HEADER_BYTES
                } else {
                    0
                };
                zero(&mut out[written..]);
                Err(err)
            }
        }
    }

    fn sample_impl(
        &self,
        request: &SampleRequest,
        out: &mut [Out],
        workers: usize,
    ) -> Result<(SampleSummary, BatchLayout), SampleError> {
        let reject = |table: &Table, out: &mut [Out], reason: Reason, detail: String| {
            table.count_reject(reason);
            if out.len() >= HEADER_BYTES {
                let header = empty_header(
                    batch_status::REJECTED,
                    reason.code(),
                    request.request_id,
                    table.spec.layout_hash,
                );
                put_header(&header, out);
            }
            Err(SampleError::Rejected { reason, detail })
        };
        let layout = match self.request_layout(request) {
            Ok(layout) => layout,
            Err((reason, detail)) => return reject(self, out, reason, detail),
        };
        if out.len() < layout.total {
            let detail = format!(
                "response of {} bytes, the batch needs {}",
                out.len(),
                layout.total
            );
            return reject(self, out, Reason::BufferTooSmall, detail);
        }
        let rows = layout.rows;
        let start = Instant::now();
        let deadline = start + Duration::from_millis(u64::from(request.timeout_ms));
        let mut state = self.lock();
        let need_items = if self.config.max_times_sampled > 0 {
            rows as u64
        } else {
            1
        };
        let mut waited = false;
        loop {
            if state.shutdown {
                return Err(SampleError::Shutdown);
            }
            let limiter_ok = state.limiter.can_sample(rows as u64);
            if limiter_ok && state.selector.len() >= need_items {
                break;
            }
            if !waited {
                waited = true;
                state.counters.sample_waits += 1;
            }
            let now = Instant::now();
            if now >= deadline {
                state.counters.sample_timeouts += 1;
                let header = empty_header(
                    batch_status::TIMEOUT,
                    0,
                    request.request_id,
                    self.spec.layout_hash,
                );
                put_header(&header, out);
                return Err(SampleError::Timeout {
                    waited_ms: (now - start).as_millis() as u64,
                    why: if limiter_ok {
                        "items in the table"
                    } else {
                        "the rate limiter"
                    },
                });
            }
            state = recover(self.changed.wait_timeout(state, deadline - now)).0;
        }
        let plan = match request.kind {
            sample_kind::TRANSITIONS => self.plan_transitions(&mut state, request, &layout, out),
            _ => self.plan_sequences(&mut state, request, &layout, out),
        };
        let plan = match plan {
            Ok(plan) => plan,
            Err((reason, detail)) => {
                drop(state);
                return reject(self, out, reason, detail);
            }
        };
        state.limiter.sampled(rows as u64);
        state.counters.items_sampled += rows as u64;
        state.counters.batches += 1;
        let oldest_read = plan.ids.iter().copied().min().unwrap_or(NONE);
        let pin = self.pin(&mut state, oldest_read);
        drop(state);
        self.notify();

        self.copy_rows(&plan, &layout, out, workers.max(1).min(rows));

        self.unpin(pin);
        put_header(
            &layout.header(request.request_id, self.spec.layout_hash),
            out,
        );
        Ok((
            SampleSummary {
                rows,
                bytes: layout.total,
                waited,
            },
            layout,
        ))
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

    /// Records one sample of an item; drops it once `max_times_sampled` is reached.
    /// Returns true when it was dropped.
    fn sampled_once(&self, state: &mut State, key: u64) -> bool {
        let slot = self.slot(key);
        state.meta[slot].times_sampled += 1;
        let max = self.config.max_times_sampled;
        if max > 0 && state.meta[slot].times_sampled >= max {
            self.remove_item(state, key);
            return true;
        }
        false
    }

    /// The frame-stack ids ending at `id`, oldest first, repeating the episode's first.
    fn stack_ids(&self, state: &State, id: u64, out: &mut [u64]) {
        let depth = out.len();
        let mut current = id;
        out[depth - 1] = id;
        for index in (0..depth - 1).rev() {
            let meta = &state.meta[self.slot(current)];
            if meta.flags & step_flags::FIRST == 0 && meta.prev != NONE {
                current = meta.prev;
            }
            out[index] = current;
        }
    }

    fn plan_transitions(
        &self,
        state: &mut State,
        request: &SampleRequest,
        layout: &BatchLayout,
        out: &mut [Out],
    ) -> Result<Plan, (Reason, String)> {
        let rows = layout.rows;
        let depth = self.frame_stack as usize;
        let width = 2 * depth + 3;
        let mut ids = vec![0u64; rows * width];
        let mut probabilities = vec![1.0f64; rows];
        let gamma = request.gamma;
        let base = state.next_id.saturating_sub(self.geometry.slots);
        let slots = self.geometry.slots as usize;
        let mut offset = 0;
        for row in 0..rows {
            let Some(key) = state.selector.pick(&mut state.rng, offset, 0, slots, base) else {
                return Err((
                    Reason::SequenceUnavailable,
                    "the table ran out of items mid-batch".into(),
                ));
            };
            probabilities[row] = state.selector.probability(self.slot(key));
            let row_ids = &mut ids[row * width..(row + 1) * width];
            self.stack_ids(state, key, &mut row_ids[..depth]);
            let mut reward = 0.0f32;
            let mut discount = 1.0f32;
            let mut current = key;
            let mut action_id = NONE;
            for _ in 0..request.n_step {
                let meta = &state.meta[self.slot(current)];
                if meta.ends() || meta.next == NONE {
                    break;
                }
                let next = state.meta[self.slot(meta.next)];
                if action_id == NONE {
                    action_id = meta.next;
                }
                reward += discount * next.reward;
                discount *= gamma * next.discount;
                current = meta.next;
            }
            self.stack_ids(state, current, &mut row_ids[depth..2 * depth]);
            row_ids[2 * depth] = key;
            row_ids[2 * depth + 1] = if action_id == NONE { key } else { action_id };
            row_ids[2 * depth + 2] = current;
            write_f32(out, layout, crate::batch_names::REWARD, row, reward);
            write_f32(out, layout, crate::batch_names::DISCOUNT, row, discount);
            write_u64(out, layout, crate::batch_names::KEY, row, key);
            if !self.sampled_once(state, key) {
                offset += 1;
            }
        }
        // Importance weights (N·P)^-β normalised by the batch maximum; 1 for uniform.
        let count = state.selector.len().max(1) as f64;
        let beta = self.config.importance_exponent;
        let weights: Vec<f64> = probabilities
            .iter()
            .map(|&p| (count * p).powf(-beta))
            .collect();
        let max = weights.iter().copied().fold(f64::MIN_POSITIVE, f64::max);
        for (row, weight) in weights.iter().enumerate() {
            let value = if self.config.selector == SelectorKind::Prioritized {
                weight / max
            } else {
                1.0
            };
            write_f32(
                out,
                layout,
                crate::batch_names::PRIORITY_WEIGHT,
                row,
                value as f32,
            );
        }
        Ok(Plan {
            kind: PlanKind::Transitions { depth },
            ids,
            width,
        })
    }

    fn plan_sequences(
        &self,
        state: &mut State,
        request: &SampleRequest,
        layout: &BatchLayout,
        out: &mut [Out],
    ) -> Result<Plan, (Reason, String)> {
        let rows = layout.rows;
        let len = request.sequence_len as usize;
        let mut ids = vec![0u64; rows * len];
        let base = state.next_id.saturating_sub(self.geometry.slots);
        let slots = self.geometry.slots as usize;
        let ordered = matches!(state.selector, Selector::Fifo(_) | Selector::Lifo(_));
        let mut offset = 0;
        for row in 0..rows {
            // Random picks first (rejection sampling keeps the selector's distribution over
            // the items that start a long enough window); FIFO/LIFO walk their order.
            let attempts = if ordered {
                state.selector.len() as usize
            } else {
                64
            };
            let mut found = None;
            for attempt in 0..attempts {
                let Some(key) = state
                    .selector
                    .pick(&mut state.rng, offset, attempt, slots, base)
                else {
                    break;
                };
                if self.sequence_ids(state, key, &mut ids[row * len..(row + 1) * len]) {
                    found = Some((key, attempt));
                    break;
                }
            }
            if found.is_none() && !ordered {
                // Few items start a long enough window: choose uniformly among those that do.
                let starts: Vec<u64> = (self.oldest(state)..state.next_id)
                    .filter(|&id| {
                        let meta = &state.meta[self.slot(id)];
                        meta.item && self.window_exists(state, id, len)
                    })
                    .collect();
                if !starts.is_empty() {
                    let key = starts[state.rng.below(starts.len() as u64) as usize];
                    self.sequence_ids(state, key, &mut ids[row * len..(row + 1) * len]);
                    found = Some((key, 0));
                }
            }
            let Some((key, attempt)) = found else {
                return Err((
                    Reason::SequenceUnavailable,
                    format!("no item starts {len} steps of one episode"),
                ));
            };
            for step in 0..len {
                let meta = state.meta[self.slot(ids[row * len + step])];
                let at = row * len + step;
                write_f32(out, layout, crate::batch_names::REWARD, at, meta.reward);
                write_f32(out, layout, crate::batch_names::DISCOUNT, at, meta.discount);
                write_u8(
                    out,
                    layout,
                    crate::batch_names::FIRST,
                    at,
                    u8::from(meta.flags & step_flags::FIRST != 0),
                );
                write_u8(
                    out,
                    layout,
                    crate::batch_names::TERMINAL,
                    at,
                    u8::from(meta.flags & step_flags::TERMINAL != 0),
                );
            }
            write_u64(out, layout, crate::batch_names::KEY, row, key);
            if !self.sampled_once(state, key) {
                offset += 1 + attempt;
            }
        }
        Ok(Plan {
            kind: PlanKind::Sequences { len },
            ids,
            width: len,
        })
    }

    /// True when `len` steps of one episode start at `id`.
    fn window_exists(&self, state: &State, id: u64, len: usize) -> bool {
        let mut current = id;
        for _ in 1..len {
            let meta = &state.meta[self.slot(current)];
            if meta.ends() || meta.next == NONE {
                return false;
            }
            current = meta.next;
        }
        true
    }

    /// Fills `out` with the ids of the sequence starting at `id`; false when the episode
    /// has fewer steps from there.
    fn sequence_ids(&self, state: &State, id: u64, out: &mut [u64]) -> bool {
        let mut current = id;
        let len = out.len();
        for (index, slot_id) in out.iter_mut().enumerate() {
            *slot_id = current;
            if index + 1 < len {
                let meta = &state.meta[self.slot(current)];
                if meta.ends() || meta.next == NONE {
                    return false;
                }
                current = meta.next;
            }
        }
        true
    }

    /// Copies the per-step payload parts of a plan into the response, rows split between
    /// `workers` threads.
    fn copy_rows(&self, plan: &Plan, layout: &BatchLayout, out: &mut [Out], workers: usize) {
        let names: &[&str] = match plan.kind {
            PlanKind::Transitions { .. } => &[
                crate::batch_names::OBS,
                crate::batch_names::PROPRIO,
                crate::batch_names::STATE,
                crate::batch_names::ACTION,
                crate::batch_names::NEXT_OBS,
                crate::batch_names::NEXT_PROPRIO,
                crate::batch_names::NEXT_STATE,
            ],
            PlanKind::Sequences { .. } => &[
                crate::batch_names::FRAMES,
                crate::batch_names::PROPRIO,
                crate::batch_names::STATE,
                crate::batch_names::ACTION,
            ],
        };
        let arrays: Vec<ArraySpec> = names
            .iter()
            .filter_map(|name| layout.array(name).copied())
            .collect();
        let rows = layout.rows;
        let bounds: Vec<usize> = (0..=workers).map(|w| w * rows / workers).collect();
        let mut parts = split_rows(out, &arrays, rows, &bounds);
        if workers == 1 {
            if let Some(slices) = parts.pop() {
                self.copy_part(plan, 0..rows, slices);
            }
            return;
        }
        std::thread::scope(|scope| {
            let mut handles = Vec::with_capacity(workers);
            let mut first = None;
            for (worker, slices) in parts.into_iter().enumerate() {
                let range = bounds[worker]..bounds[worker + 1];
                if worker == 0 {
                    first = Some((range, slices));
                } else {
                    handles.push(scope.spawn(move || self.copy_part(plan, range, slices)));
                }
            }
            if let Some((range, slices)) = first {
                self.copy_part(plan, range, slices);
            }
        });
    }

    fn copy_part(&self, plan: &Plan, rows: std::ops::Range<usize>, mut slices: Vec<&mut [Out]>) {
        let l = &self.layout;
        let frame = l.frame_len;
        let proprio = l.proprio_offset..l.state_offset;
        let state = l.state_offset..l.action_offset;
        let action = l.action_offset..l.total;
        // SAFETY: `sample` pinned every id of the plan (from its oldest id on) under the
        // table lock before `copy_rows` and unpins only after it returns, and no insert
        // reuses a slot a pin covers, so no thread writes the records read here while
        // their slices (used within this call) live.
        let record = |id: u64| unsafe { self.ring.record(self.slot(id)) };
        match plan.kind {
            PlanKind::Transitions { depth } => {
                let [obs, prop, st, act, next_obs, next_prop, next_st] = &mut slices[..] else {
                    return;
                };
                for (local, row) in rows.enumerate() {
                    let ids = &plan.ids[row * plan.width..(row + 1) * plan.width];
                    let stack = depth * frame;
                    for (index, &id) in ids[..depth].iter().enumerate() {
                        obs[local * stack + index * frame..][..frame]
                            .write_copy_of_slice(&record(id)[..frame]);
                    }
                    for (index, &id) in ids[depth..2 * depth].iter().enumerate() {
                        next_obs[local * stack + index * frame..][..frame]
                            .write_copy_of_slice(&record(id)[..frame]);
                    }
                    let (key, action_id, next) =
                        (ids[2 * depth], ids[2 * depth + 1], ids[2 * depth + 2]);
                    copy_row(prop, local, &record(key)[proprio.clone()]);
                    copy_row(st, local, &record(key)[state.clone()]);
                    copy_row(act, local, &record(action_id)[action.clone()]);
                    copy_row(next_prop, local, &record(next)[proprio.clone()]);
                    copy_row(next_st, local, &record(next)[state.clone()]);
                }
            }
            PlanKind::Sequences { len } => {
                let [frames, prop, st, act] = &mut slices[..] else {
                    return;
                };
                for (local, row) in rows.enumerate() {
                    for step in 0..len {
                        let id = plan.ids[row * len + step];
                        let at = local * len + step;
                        let data = record(id);
                        frames[at * frame..][..frame].write_copy_of_slice(&data[..frame]);
                        copy_row(prop, at, &data[proprio.clone()]);
                        copy_row(st, at, &data[state.clone()]);
                        copy_row(act, at, &data[action.clone()]);
                    }
                }
            }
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

/// Step ids a batch reads, row-major.
struct Plan {
    kind: PlanKind,
    ids: Vec<u64>,
    width: usize,
}

#[derive(Debug, Clone, Copy)]
enum PlanKind {
    Transitions { depth: usize },
    Sequences { len: usize },
}

fn copy_row(out: &mut [Out], row: usize, data: &[u8]) {
    out[row * data.len()..][..data.len()].write_copy_of_slice(data);
}

fn write_f32(out: &mut [Out], layout: &BatchLayout, name: &str, index: usize, value: f32) {
    if let Some(array) = layout.array(name) {
        out[array.offset + 4 * index..][..4].write_copy_of_slice(&value.to_le_bytes());
    }
}

fn write_u64(out: &mut [Out], layout: &BatchLayout, name: &str, index: usize, value: u64) {
    if let Some(array) = layout.array(name) {
        out[array.offset + 8 * index..][..8].write_copy_of_slice(&value.to_le_bytes());
    }
}

fn write_u8(out: &mut [Out], layout: &BatchLayout, name: &str, index: usize, value: u8) {
    if let Some(array) = layout.array(name) {
        out[array.offset + index].write(value);
    }
}

/// Splits the regions of `arrays` (by increasing offset) into per-worker row ranges.
fn split_rows<'a>(
    out: &'a mut [Out],
    arrays: &[ArraySpec],
    rows: usize,
    bounds: &[usize],
) -> Vec<Vec<&'a mut [Out]>> {
    let workers = bounds.len() - 1;
    let mut parts: Vec<Vec<&'a mut [Out]>> = (0..workers)
        .map(|_| Vec::with_capacity(arrays.len()))
        .collect();
    let mut rest: &'a mut [Out] = out;
    let mut at = 0;
    for array in arrays {
        let tail = std::mem::take(&mut rest);
        let (_, tail) = tail.split_at_mut(array.offset - at);
        let (mut region, tail) = tail.split_at_mut(rows * array.row_bytes);
        rest = tail;
        at = array.offset + rows * array.row_bytes;
        for (worker, part) in parts.iter_mut().enumerate() {
            let bytes = (bounds[worker + 1] - bounds[worker]) * array.row_bytes;
            let (chunk, remaining) = std::mem::take(&mut region).split_at_mut(bytes);
            part.push(chunk);
            region = remaining;
        }
    }
    parts
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::batch::BatchView;
    use crate::config::RateLimiterConfig;
    use mmrl_shared::wire::EnvSpecParams;
    use std::sync::Arc;

    fn spec() -> EnvSpec {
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

    fn config(capacity: u64, min_size: u64) -> ReplayConfig {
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

    fn step(
        table: &Table,
        actor: u32,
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
            episode: 0,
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

    fn request(table: &Table, batch: u32, n_step: u32, timeout_ms: u32) -> SampleRequest {
        SampleRequest {
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::TRANSITIONS,
            batch,
            n_step,
            sequence_len: 0,
            timeout_ms,
            gamma: 0.5,
            reserved: 0,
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
    fn a_pinned_slot_is_never_overwritten() {
        let table = Table::new(spec(), &config(16, 1)).unwrap();
        let slots = table.geometry.slots;
        step(&table, 0, 0, step_flags::FIRST, 0.0).unwrap();
        let pin = {
            let mut state = table.lock();
            table.pin(&mut state, 0)
        };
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
        table.unpin(pin);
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
