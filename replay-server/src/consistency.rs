//! A full consistency check of a [`Table`] (`mmrl-replay --verify` runs it on a restored
//! checkpoint; the soak benchmark runs that at its end): every stored step passes the same
//! validation as an insert (finite numbers, actions in bounds, flags), the episode links
//! agree both ways and never cross an episode, actor or env slot, nothing follows an
//! episode's end, and every sampleable item has its frame stack and its n-step window
//! (or its episode's end) in the table, so every window a batch can be built from is valid;
//! and no step is stored twice (one (actor, env slot, episode, step index) per stored step).

use mmrl_shared::validate::check_step;
use mmrl_shared::wire::step_flags;

use crate::table::{NONE, Table};

/// What a consistency check found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ConsistencyReport {
    /// Steps checked (the live window).
    pub steps: u64,
    /// Sampleable items among them, every window checked.
    pub items: u64,
    /// Episode ends stored (terminal or truncated).
    pub episode_ends: u64,
    /// Of them, truncated ones (time limits and closed episodes of dead actors).
    pub truncated: u64,
    /// Episodes still open (their actor may send more).
    pub open_episodes: u64,
    /// Problems found (the first 20, each naming the step id), empty when consistent.
    pub problems: Vec<String>,
    /// Problems found in all.
    pub problem_count: u64,
}

impl ConsistencyReport {
    fn problem(&mut self, text: String) {
        self.problem_count += 1;
        if self.problems.len() < 20 {
            self.problems.push(text);
        }
    }

    /// Whether no problem was found.
    pub fn is_consistent(&self) -> bool {
        self.problem_count == 0
    }
}

impl std::fmt::Display for ConsistencyReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} steps, {} items (windows checked), {} episode ends ({} truncated), {} open episodes, {} problems",
            self.steps,
            self.items,
            self.episode_ends,
            self.truncated,
            self.open_episodes,
            self.problem_count
        )?;
        for problem in &self.problems {
            write!(f, "\n  {problem}")?;
        }
        Ok(())
    }
}

impl Table {
    /// Checks every stored step, link and item (see the module doc). Takes the table lock
    /// for the whole walk: meant for a restored checkpoint or a quiet table.
    pub fn check_consistency(&self) -> ConsistencyReport {
        let store = self.store();
        let mut report = ConsistencyReport::default();
        let (oldest, end) = (store.oldest(), store.end());
        let ends = |flags: u8| flags & (step_flags::TERMINAL | step_flags::TRUNCATED) != 0;
        let payload_len = self.layout.total;
        // Where each (actor, env slot, episode, step index) was first seen.
        let mut seen = std::collections::HashMap::new();
        for id in oldest..end {
            report.steps += 1;
            let meta = *store.slot_meta(id);
            if meta.id != id {
                report.problem(format!("step {id}: its slot holds step {}", meta.id));
                continue;
            }
            let place = (meta.actor, meta.env_slot, meta.episode, meta.step_index);
            if let Some(first) = seen.insert(place, id) {
                report.problem(format!(
                    "step {id}: stored twice (also as step {first}): actor {} slot {} \
                     episode {} step {}",
                    place.0, place.1, place.2, place.3
                ));
            }
            // The table marks the last stored step of an episode it closes (a dead actor,
            // a gap) TRUNCATED after the insert; on a FIRST step (a one-step episode) that
            // mark meets a flag an actor may not send with it: check what was inserted.
            let inserted_flags = if meta.flags & step_flags::FIRST != 0 {
                meta.flags & !step_flags::TRUNCATED
            } else {
                meta.flags
            };
            let header = meta.header(self.spec.layout_hash, inserted_flags);
            let payload = &store.record(id)[..payload_len];
            if let Err(why) = check_step(&self.spec, &header, payload) {
                report.problem(format!("step {id}: fails validation: {why}"));
            }
            let first = meta.flags & step_flags::FIRST != 0;
            if first && (meta.prev != NONE || meta.step_index != 0) {
                report.problem(format!(
                    "step {id}: FIRST with a predecessor or index {}",
                    meta.step_index
                ));
            }
            if !first && meta.prev == NONE {
                report.problem(format!("step {id}: not FIRST and no predecessor"));
            }
            if let Some(prev) = store.meta(meta.prev) {
                let same = (prev.actor, prev.env_slot, prev.episode)
                    == (meta.actor, meta.env_slot, meta.episode);
                if !same
                    || prev.step_index.wrapping_add(1) != meta.step_index
                    || prev.next != id
                    || ends(prev.flags)
                {
                    report.problem(format!(
                        "step {id}: broken link from step {} (same episode {same}, indices {} -> {}, its next {}, it ended {})",
                        meta.prev,
                        prev.step_index,
                        meta.step_index,
                        prev.next,
                        ends(prev.flags)
                    ));
                }
            }
            if meta.next != NONE && (meta.next <= id || meta.next >= end) {
                report.problem(format!(
                    "step {id}: next {} is outside the table",
                    meta.next
                ));
            }
            if ends(meta.flags) {
                report.episode_ends += 1;
                if meta.flags & step_flags::TRUNCATED != 0 {
                    report.truncated += 1;
                }
                if meta.next != NONE {
                    report.problem(format!(
                        "step {id}: its episode ended but step {} follows",
                        meta.next
                    ));
                }
                if meta.item {
                    report.problem(format!(
                        "step {id}: the last step of an episode is sampleable"
                    ));
                }
            }
            if meta.item {
                report.items += 1;
                // The frame stack: back to FIRST or frame_stack - 1 steps, all stored.
                let mut current = meta;
                for _ in 1..u64::from(self.spec.frame_stack) {
                    if current.flags & step_flags::FIRST != 0 {
                        break;
                    }
                    let Some(prev) = store.meta(current.prev) else {
                        report.problem(format!(
                            "item {id}: its frame stack reaches the missing step {}",
                            current.prev
                        ));
                        break;
                    };
                    current = *prev;
                }
                // The n-step window: n_step later steps, or the episode's end before them.
                let mut current = meta;
                let n_step = self.config.n_step;
                for k in 1..=n_step {
                    if ends(current.flags) && k > 1 {
                        break;
                    }
                    let Some(&next) = store.meta(current.next) else {
                        report.problem(format!(
                            "item {id}: its {}-step window stops after {} steps without an episode end",
                            n_step,
                            k - 1
                        ));
                        break;
                    };
                    if next.episode != meta.episode
                        || next.actor != meta.actor
                        || next.env_slot != meta.env_slot
                    {
                        report.problem(format!(
                            "item {id}: its window crosses into another episode at step {}",
                            current.next
                        ));
                        break;
                    }
                    current = next;
                }
            }
        }
        for ((actor, env_slot), open) in store.open_episodes() {
            report.open_episodes += 1;
            if let Some(last) = store.meta(open.last_id)
                && (ends(last.flags)
                    || last.next != NONE
                    || (last.actor, last.env_slot) != (actor, env_slot))
            {
                report.problem(format!(
                    "open episode of actor {actor} slot {env_slot}: its last step {} ended or has a successor",
                    open.last_id
                ));
            }
        }
        report
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ReplayConfig;
    use crate::config::RateLimiterConfig;
    use mmrl_shared::wire::{EnvSpec, EnvSpecParams, SCHEMA_VERSION, StepHeader};

    fn table() -> Table {
        let spec = EnvSpec::new(&EnvSpecParams {
            task: "test/tiny",
            image: (1, 2, 2),
            proprio_size: 2,
            state_size: 1,
            action_low: &[-1.0],
            action_high: &[1.0],
            frame_stack: 2,
        })
        .unwrap();
        let config = ReplayConfig {
            capacity: 64,
            n_step: 2,
            workers: 1,
            rate_limiter: RateLimiterConfig {
                min_size_to_sample: 1,
                insert_timeout_ms: 50,
                ..Default::default()
            },
            ..Default::default()
        };
        Table::new(spec, &config).unwrap()
    }

    fn insert(table: &Table, actor: u32, episode: u64, index: u32, flags: u8) {
        let layout = table.spec.step_layout();
        let mut payload = vec![0u8; layout.total];
        layout
            .write(&mut payload, &[index as u8; 4], &[1.0, 2.0], &[3.0], &[0.5])
            .unwrap();
        let header = StepHeader {
            schema_version: SCHEMA_VERSION,
            actor,
            env_slot: 0,
            step_index: index,
            episode,
            policy_version: 0,
            layout_hash: table.spec.layout_hash,
            reward: 1.0,
            discount: if flags & step_flags::TERMINAL != 0 {
                0.0
            } else {
                1.0
            },
            flags,
            reserved: [0; 7],
        };
        table.insert(&header, &payload).unwrap();
    }

    #[test]
    fn a_table_built_by_inserts_is_consistent_and_broken_links_are_found() {
        let table = table();
        for actor in 0..2 {
            for index in 0..6 {
                let flags = match index {
                    0 => step_flags::FIRST,
                    5 if actor == 0 => step_flags::TERMINAL,
                    _ => 0,
                };
                insert(&table, actor, 0, index, flags);
            }
        }
        // Actor 1 "dies": its open episode ends as truncated.
        assert_eq!(table.close_actor(1), 1);
        // Actor 2 dies right after the first step of an episode: a one-step episode,
        // FIRST and (by the table) TRUNCATED, is consistent.
        insert(&table, 2, 0, 0, step_flags::FIRST);
        assert_eq!(table.close_actor(2), 1);
        insert(&table, 0, 1, 0, step_flags::FIRST);
        let report = table.check_consistency();
        assert!(report.is_consistent(), "{report}");
        assert_eq!(
            (
                report.steps,
                report.episode_ends,
                report.truncated,
                report.open_episodes
            ),
            (14, 3, 2, 1)
        );
        assert!(report.items >= 8, "{report}");

        // Corrupt a link, an end and a payload: each is named.
        {
            let mut store = table.store();
            store.meta_mut(3).prev = 1;
            store.meta_mut(5).next = 12;
            store.meta_mut(7).reward = f32::NAN;
        }
        let report = table.check_consistency();
        assert!(!report.is_consistent());
        let text = report.to_string();
        assert!(text.contains("step 3: broken link"), "{text}");
        assert!(text.contains("step 5: its episode ended"), "{text}");
        assert!(text.contains("step 7: fails validation"), "{text}");
    }

    #[test]
    fn a_step_stored_twice_is_found() {
        let table = table();
        for index in 0..3 {
            let flags = if index == 0 { step_flags::FIRST } else { 0 };
            insert(&table, 0, 4, index, flags);
        }
        assert!(table.check_consistency().is_consistent());
        // Step 2 rewritten as a copy of step 1 (its links kept, so only the copy is wrong).
        table.store().meta_mut(2).step_index = 1;
        let text = table.check_consistency().to_string();
        assert!(
            text.contains("step 2: stored twice (also as step 1)"),
            "{text}"
        );
    }
}
