//! The item lifecycle: a step becomes an item (sampleable) once its n-step window exists,
//! leaves the selector when its frame stack loses a step to eviction or it was sampled
//! `max_times_sampled` times, and its priority can be updated by the learner.

use super::*;

impl Table {
    /// After step `id` arrived: its n-th predecessor becomes an item (when `with_nth`),
    /// and when the episode ends here, every nearer predecessor too.
    pub(super) fn release_ready(&self, state: &mut State, id: u64, ends: bool, with_nth: bool) {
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
    pub(super) fn make_item(&self, state: &mut State, id: u64) -> u64 {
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

    pub(super) fn remove_item(&self, state: &mut State, id: u64) {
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
    pub(super) fn evict(&self, state: &mut State, id: u64) {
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

    /// Records one sample of an item; drops it once `max_times_sampled` is reached.
    /// Returns true when it was dropped.
    pub(super) fn sampled_once(&self, state: &mut State, key: u64) -> bool {
        let slot = self.slot(key);
        state.meta[slot].times_sampled += 1;
        let max = self.config.max_times_sampled;
        if max > 0 && state.meta[slot].times_sampled >= max {
            self.remove_item(state, key);
            return true;
        }
        false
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
}
