//! What the table lock guards ([`State`]: step metadata, open episodes, the selector, the
//! rate limiter, pins, counters) and the table's primitives over
//! them: locking and waking, the one wait loop shared by insert and sample
//! ([`Table::wait_for`]), pins (the guard that keeps a batch's oldest slots from being
//! overwritten while they are copied), and slot arithmetic.

use super::*;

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

    /// The wire header of this step with `flags` (the table keeps every field of it but
    /// the layout hash, which is the table's): what re-inserting (the journal's replay) and
    /// re-validating (the consistency check) a stored step start from.
    pub(crate) fn header(&self, layout_hash: u64, flags: u8) -> StepHeader {
        StepHeader {
            schema_version: SCHEMA_VERSION,
            actor: self.actor,
            env_slot: self.env_slot,
            step_index: self.step_index,
            episode: self.episode,
            policy_version: self.policy_version,
            layout_hash,
            reward: self.reward,
            discount: self.discount,
            flags,
            reserved: [0; 7],
        }
    }

    pub(super) fn ends(&self) -> bool {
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
    /// Steps dropped as repeats of steps the table already holds (a host's resend).
    pub repeats: u64,
    pub rejected: RejectionCounts,
}

/// Everything behind the table lock.
#[derive(Debug)]
pub(crate) struct State {
    pub next_id: u64,
    pub meta: Vec<StepMeta>,
    pub episodes: HashMap<(u32, u32), OpenEpisode>,
    /// The last closed episode of each (actor, env slot) that ever closed one, kept for
    /// good: how a step sent again is known as a repeat.
    pub closed: HashMap<(u32, u32), OpenStream>,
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

pub(super) fn recover<T>(result: std::sync::LockResult<T>) -> T {
    result.unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Who waits on the table: the counters it bumps and how a zero timeout answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Waiter {
    /// An insert: a zero timeout answers [`WaitEnd::WouldWait`] at once, without counting
    /// a wait (the server then holds the step: backpressure).
    Insert,
    /// A sample request: a zero timeout counts a wait and times out.
    Sample,
}

/// Why [`Table::wait_for`] gave up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum WaitEnd {
    /// The table is shutting down.
    Shutdown,
    /// An insert with a zero timeout would have had to wait for `why`.
    WouldWait {
        /// What holds it back.
        why: &'static str,
    },
    /// The timeout passed while `why` held the waiter back.
    TimedOut {
        /// How long it waited, milliseconds.
        waited_ms: u64,
        /// What held it back.
        why: &'static str,
    },
}

impl Table {
    /// The one wait loop of the table, shared by insert and sample: holds the lock and
    /// returns it (and whether it waited) once `blocked` says nothing holds the waiter
    /// back, sleeping on the table's condition variable in between (every insert, sample,
    /// unpin and shutdown wakes it), for at most `timeout`. Counts the waiter's first wait
    /// and its timeout.
    pub(super) fn wait_for<'t>(
        &'t self,
        mut state: MutexGuard<'t, State>,
        waiter: Waiter,
        timeout: Duration,
        blocked: impl Fn(&State) -> Option<&'static str>,
    ) -> Result<(MutexGuard<'t, State>, bool), WaitEnd> {
        let start = Instant::now();
        let deadline = start + timeout;
        let mut waited = false;
        loop {
            if state.shutdown {
                return Err(WaitEnd::Shutdown);
            }
            let Some(why) = blocked(&state) else {
                return Ok((state, waited));
            };
            if waiter == Waiter::Insert && timeout.is_zero() {
                return Err(WaitEnd::WouldWait { why });
            }
            if !waited {
                waited = true;
                match waiter {
                    Waiter::Insert => state.counters.insert_waits += 1,
                    Waiter::Sample => state.counters.sample_waits += 1,
                }
            }
            let now = Instant::now();
            if now >= deadline {
                match waiter {
                    Waiter::Insert => state.counters.insert_timeouts += 1,
                    Waiter::Sample => state.counters.sample_timeouts += 1,
                }
                return Err(WaitEnd::TimedOut {
                    waited_ms: (now - start).as_millis() as u64,
                    why,
                });
            }
            state = recover(self.changed.wait_timeout(state, deadline - now)).0;
        }
    }

    pub(crate) fn lock(&self) -> MutexGuard<'_, State> {
        recover(self.state.lock())
    }

    pub(crate) fn notify(&self) {
        self.changed.notify_all();
    }

    /// Pins the steps stored now from `oldest` on (under the lock `state`): until the pin
    /// is dropped no insert reuses their slots, so their records can be read without the
    /// lock ([`Pin::record`]).
    pub(crate) fn pin<'t>(&'t self, state: &mut State, oldest: u64) -> Pin<'t> {
        let id = state.next_pin;
        state.next_pin += 1;
        state.pins.push((id, oldest));
        Pin {
            table: self,
            id,
            oldest,
            end: state.next_id,
        }
    }

    /// The record of step `id` read under the table lock (`state` is the proof: no insert
    /// runs while it is held); a blank record when `id` is not stored.
    pub(crate) fn record_locked<'s>(&'s self, state: &'s State, id: u64) -> &'s [u8] {
        if !self.present(state, id) {
            return self.ring.blank();
        }
        // SAFETY: the caller holds the table lock (it lent `state`), and every write of a
        // record happens under that lock (`fill_record`), so nothing writes this record
        // while the returned slice, bound to the lock's borrow, lives.
        unsafe { self.ring.record(self.slot(id)) }
    }

    /// Writes the record of step `id` with `fill`, under the table lock (`state`). Refused
    /// (None) when a reader's pin may still read the slot: the slot's previous step is
    /// pinned, or `id` itself is already stored while pins exist. An insert writes the next
    /// id after its wait saw no pin on the slot; a restore writes into a table nobody reads.
    pub(crate) fn fill_record<R>(
        &self,
        state: &mut State,
        id: u64,
        fill: impl FnOnce(&mut [u8]) -> R,
    ) -> Option<R> {
        let id_free = id >= state.next_id || state.pins.is_empty();
        if !(self.slot_reusable(state, id) && id_free) {
            return None;
        }
        // SAFETY: under the table lock (`state`); no pin covers the slot's previous step or
        // this step, and readers read a record only under the lock or through a pin that
        // covers it, so no other reference to this record exists while `fill` runs.
        Some(fill(unsafe { self.ring.record_mut(self.slot(id)) }))
    }

    /// Whether the slot of step `id` may be written: no reader's pin covers the step the
    /// slot holds now (`id - slots`).
    pub(super) fn slot_reusable(&self, state: &State, id: u64) -> bool {
        id.checked_sub(self.geometry.slots)
            .is_none_or(|old| state.pins.iter().all(|&(_, oldest)| oldest > old))
    }

    fn repin(&self, pin: u64, oldest: u64) {
        let mut state = self.lock();
        if let Some(entry) = state.pins.iter_mut().find(|(id, _)| *id == pin) {
            entry.1 = oldest;
        }
        drop(state);
        self.notify();
    }

    fn unpin(&self, pin: u64) {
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

    pub(super) fn present(&self, state: &State, id: u64) -> bool {
        id != NONE && id < state.next_id && id >= self.oldest(state)
    }

    pub(super) fn count_reject(&self, reason: Reason) {
        self.lock().counters.rejected.count_slot(reason.stat_slot());
    }
}

/// A reader's pin on the ring ([`Table::pin`]): the one way to read stored records
/// without the table lock. While it lives no insert reuses the slot of a step it covers
/// (from `oldest` to the steps stored when it was taken); dropping it releases them (it
/// takes the table lock: never drop one while holding the lock).
#[derive(Debug)]
pub(crate) struct Pin<'t> {
    table: &'t Table,
    id: u64,
    oldest: u64,
    /// `next_id` when the pin was taken: the steps below it were stored.
    end: u64,
}

impl Pin<'_> {
    /// The record of step `id`; a blank record for a step the pin does not cover.
    pub(crate) fn record(&self, id: u64) -> &[u8] {
        if id < self.oldest || id >= self.end {
            return self.table.ring.blank();
        }
        // SAFETY: the step was stored before the pin was taken (id < end, under the lock,
        // so its write happened before), and no insert reuses its slot while the pin holds
        // `oldest <= id` (`fill_record` and the insert's wait check every pin). The slice
        // borrows the pin, so `advance` or drop cannot end the cover while it lives.
        unsafe { self.table.ring.record(self.table.slot(id)) }
    }

    /// Releases the steps before `oldest` (a reader done with them); inserts waiting for
    /// their slots go on.
    pub(crate) fn advance(&mut self, oldest: u64) {
        self.oldest = oldest.max(self.oldest);
        self.table.repin(self.id, self.oldest);
    }
}

impl Drop for Pin<'_> {
    fn drop(&mut self) {
        self.table.unpin(self.id);
    }
}
