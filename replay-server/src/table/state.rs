//! What the table lock guards ([`State`]: step metadata, open episodes, the selector, the
//! rate limiter, pins, counters), the ring's geometry, and the table's primitives over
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

    pub(super) fn present(&self, state: &State, id: u64) -> bool {
        id != NONE && id < state.next_id && id >= self.oldest(state)
    }

    pub(super) fn count_reject(&self, reason: Reason) {
        self.lock().counters.rejected.count_slot(reason.stat_slot());
    }
}
