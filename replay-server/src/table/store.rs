//! The store's API for the code that reads or rebuilds a whole table rather than serving
//! steps: checkpoints, the journal and the consistency check. [`Store`] is the table
//! under its lock, read-only but for the journal's truncation log, and ends in a [`Pin`]
//! for copying records without the lock; [`Restore`] fills a fresh table from files and
//! sets everything mutable at once ([`Durable`]). Nothing outside the table touches
//! [`State`] itself.

use std::ops::Range;

use super::*;
use crate::limiter::LimiterCounters;

/// The sampling state of one live step: what a checkpoint keeps of it beside its record
/// (the record's metadata is immutable once stored, but for the TRUNCATED mark).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ItemState {
    /// The step's flags now (a closed episode's last step gains TRUNCATED).
    pub flags: u8,
    /// Held by the selector.
    pub item: bool,
    /// Times the step was sampled.
    pub times_sampled: u32,
    /// Its priority (1 without a prioritized selector).
    pub priority: f64,
}

/// Everything mutable of a table beside its records, as of one cut: what a checkpoint
/// writes after the records and a restore sets.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Durable {
    /// One entry per live step, oldest first.
    pub live: Vec<ItemState>,
    /// Open episodes by (actor, env slot), sorted by that key.
    pub episodes: Vec<((u32, u32), OpenEpisode)>,
    /// Each stream's last closed episode, sorted by (actor, env slot).
    pub closed: Vec<((u32, u32), OpenStream)>,
    /// The rate limiter's counters.
    pub limiter: LimiterCounters,
    /// The sampling generator's state.
    pub rng: u64,
    /// Event counters.
    pub counters: Counters,
    /// The prioritized selector's running maximum (1 for other selectors).
    pub max_priority: f64,
}

/// The table under its lock (see the module doc). Hold it briefly: inserts and samples
/// wait while it lives.
#[derive(Debug)]
pub(crate) struct Store<'t> {
    table: &'t Table,
    state: MutexGuard<'t, State>,
}

impl Table {
    /// Locks the table for reading its store.
    pub(crate) fn store(&self) -> Store<'_> {
        Store {
            table: self,
            state: self.lock(),
        }
    }

    /// Locks a table nobody has inserted into yet for a restore; `None` once it holds a
    /// step.
    pub(crate) fn restore(&self) -> Option<Restore<'_>> {
        let state = self.lock();
        (state.next_id == 0 && state.pins.is_empty()).then_some(Restore { table: self, state })
    }
}

impl<'t> Store<'t> {
    /// Id the next stored step gets: the table holds `oldest()..end()`.
    pub(crate) fn end(&self) -> u64 {
        self.state.next_id
    }

    /// Id of the oldest stored step.
    pub(crate) fn oldest(&self) -> u64 {
        self.table.oldest(&self.state)
    }

    /// The metadata of step `id` when it is stored.
    pub(crate) fn meta(&self, id: u64) -> Option<&StepMeta> {
        self.table
            .present(&self.state, id)
            .then(|| &self.state.meta[self.table.slot(id)])
    }

    /// The metadata in the slot step `id` would use, whatever it holds (a check compares
    /// its `id`).
    pub(crate) fn slot_meta(&self, id: u64) -> &StepMeta {
        &self.state.meta[self.table.slot(id)]
    }

    /// Copies of the metadata of the stored steps in `ids`, in order.
    pub(crate) fn metas(&self, ids: Range<u64>) -> Vec<StepMeta> {
        ids.map(|id| *self.slot_meta(id)).collect()
    }

    /// The record of step `id` read under the lock; blank when it is not stored.
    pub(crate) fn record(&self, id: u64) -> &[u8] {
        self.table.record_locked(&self.state, id)
    }

    /// The open episodes, in no order.
    pub(crate) fn open_episodes(&self) -> impl Iterator<Item = ((u32, u32), OpenEpisode)> + '_ {
        self.state.episodes.iter().map(|(key, open)| (*key, *open))
    }

    /// Everything mutable beside the records, as of now.
    pub(crate) fn durable(&self) -> Durable {
        let state = &*self.state;
        let live = (self.oldest()..state.next_id)
            .map(|id| {
                let slot = self.table.slot(id);
                let meta = &state.meta[slot];
                ItemState {
                    flags: meta.flags,
                    item: meta.item,
                    times_sampled: meta.times_sampled,
                    priority: state.selector.priority(slot),
                }
            })
            .collect();
        let mut episodes: Vec<_> = self.open_episodes().collect();
        episodes.sort_by_key(|(key, _)| *key);
        let mut closed: Vec<_> = state.closed.iter().map(|(key, c)| (*key, *c)).collect();
        closed.sort_by_key(|(key, _)| *key);
        let max_priority = match &state.selector {
            Selector::Prioritized { max_priority, .. } => *max_priority,
            _ => 1.0,
        };
        Durable {
            live,
            episodes,
            closed,
            limiter: state.limiter.counters,
            rng: state.rng.0,
            counters: state.counters,
            max_priority,
        }
    }

    /// Starts logging the episodes the table closes as truncated (the journal replays
    /// them where they happened).
    pub(crate) fn log_truncations(&mut self) {
        self.state.truncations = Some(Vec::new());
    }

    /// Moves the truncations logged since the last call onto `into`, as (`end()` when it
    /// happened, the episode's last step id), in order.
    pub(crate) fn take_truncations(&mut self, into: &mut Vec<(u64, u64)>) {
        if let Some(taken) = self.state.truncations.as_mut() {
            into.append(taken);
        }
    }

    /// Unlocks the table, keeping the steps stored from `oldest` on readable through the
    /// returned pin.
    pub(crate) fn pin(mut self, oldest: u64) -> Pin<'t> {
        self.table.pin(&mut self.state, oldest)
    }

    /// The metadata of stored step `id`, writable (tests that corrupt a table).
    #[cfg(test)]
    pub(crate) fn meta_mut(&mut self, id: u64) -> &mut StepMeta {
        let slot = self.table.slot(id);
        &mut self.state.meta[slot]
    }
}

/// A fresh table locked for a restore ([`Table::restore`]): records first, in id order,
/// then [`Restore::finish`].
#[derive(Debug)]
pub(crate) struct Restore<'t> {
    table: &'t Table,
    state: MutexGuard<'t, State>,
}

impl Restore<'_> {
    /// Stores the record of step `id` with `fill` and its metadata. `None` when the slot
    /// cannot be written (it is never, in a fresh table).
    pub(crate) fn record<R>(
        &mut self,
        id: u64,
        meta: StepMeta,
        fill: impl FnOnce(&mut [u8]) -> R,
    ) -> Option<R> {
        let result = self.table.fill_record(&mut self.state, id, fill)?;
        let slot = self.table.slot(id);
        self.state.meta[slot] = meta;
        Some(result)
    }

    /// Sets the table to hold `end - durable.live.len()..end` with the mutable state
    /// `durable`: the items back in the selector with their priorities, the episode links
    /// forward, the open episodes, the limiter, the generator and the counters.
    pub(crate) fn finish(mut self, end: u64, durable: Durable) {
        let table = self.table;
        let state = &mut *self.state;
        state.next_id = end;
        let oldest = table.oldest(state);
        for (id, live) in (oldest..end).zip(&durable.live) {
            let slot = table.slot(id);
            let meta = &mut state.meta[slot];
            meta.flags = live.flags;
            meta.times_sampled = live.times_sampled;
            meta.item = live.item;
            let prev = meta.prev;
            if live.item {
                state.selector.insert(id, slot, Some(live.priority));
            }
            if prev != NONE && prev >= oldest {
                state.meta[table.slot(prev)].next = id;
            }
        }
        state.episodes = durable.episodes.into_iter().collect();
        state.closed = durable.closed.into_iter().collect();
        state.limiter.counters = durable.limiter;
        state.rng = SplitMix64(durable.rng);
        state.counters = durable.counters;
        if let Selector::Prioritized { max_priority, .. } = &mut state.selector {
            *max_priority = durable.max_priority;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{config, request, spec, step};
    use super::*;

    /// Everything a table holds, read through its store.
    fn contents(table: &Table) -> (u64, u64, Vec<StepMeta>, Vec<Vec<u8>>, Durable) {
        let store = table.store();
        let (oldest, end) = (store.oldest(), store.end());
        let records = (oldest..end).map(|id| store.record(id).to_vec()).collect();
        (
            oldest,
            end,
            store.metas(oldest..end),
            records,
            store.durable(),
        )
    }

    #[test]
    fn a_table_restored_from_its_store_holds_the_same_steps_links_items_and_state() {
        let table = Table::new(spec(), &config(8, 1)).unwrap();
        for index in 0..7 {
            step(
                &table,
                0,
                index,
                if index == 0 { step_flags::FIRST } else { 0 },
                1.0,
            )
            .unwrap();
        }
        step(&table, 0, 7, step_flags::TERMINAL, 1.0).unwrap();
        for index in 0..5 {
            step(
                &table,
                1,
                index,
                if index == 0 { step_flags::FIRST } else { 0 },
                2.0,
            )
            .unwrap();
        }
        let req = request(&table, 3, 2, 0);
        let mut out = vec![0u8; table.response_bytes(&req).unwrap()];
        table.sample_into(&req, &mut out).unwrap();
        let (oldest, end, metas, records, durable) = contents(&table);
        assert_eq!((oldest, end), (5, 13), "capacity 8 of 13 steps");
        assert!(durable.live.iter().any(|live| live.times_sampled > 0));
        assert_eq!(durable.episodes.len(), 1, "actor 1's episode is open");
        assert!(
            table.restore().is_none(),
            "a table holding steps is not restored into"
        );

        let copy = Table::new(spec(), &config(8, 1)).unwrap();
        let mut restore = copy.restore().unwrap();
        for (id, (meta, record)) in (oldest..end).zip(metas.iter().zip(&records)) {
            // What a file keeps of a step: its immutable metadata, as it arrived.
            let stored = StepMeta {
                next: NONE,
                times_sampled: 0,
                item: false,
                ..*meta
            };
            restore
                .record(id, stored, |slot| slot.copy_from_slice(record))
                .unwrap();
        }
        restore.finish(end, durable.clone());
        assert_eq!(contents(&copy), (oldest, end, metas, records, durable));
        assert_eq!(copy.item_keys(), table.item_keys());
        assert!(copy.check_consistency().is_consistent());
    }
}
