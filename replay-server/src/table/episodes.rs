//! Steps into episodes: an insert's admission (validation, the wait for the limiter and
//! for pinned slots, the one episode-order rule, linking the step to its episode,
//! eviction), and closing open episodes as truncated (a dead actor, a new FIRST, a
//! refused step, a journaled truncation).

use super::state::{WaitEnd, Waiter};
use super::*;

impl Table {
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
            self.truncate_open(&mut state, key, open);
        }
        drop(state);
        self.notify();
        true
    }

    pub(super) fn admit(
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
        // Wait while the limiter holds inserts back or a batch still reads the slot the
        // step would reuse.
        let blocked = |state: &State| {
            let limiter_ok = !limited || state.limiter.can_insert(1);
            let pin_ok = self.slot_reusable(state, state.next_id);
            match (limiter_ok, pin_ok) {
                (true, true) => None,
                (true, false) => Some("a batch reading the oldest slot"),
                (false, _) => Some("the rate limiter"),
            }
        };
        let mut state = match self.wait_for(self.lock(), Waiter::Insert, timeout, blocked) {
            Ok((state, _waited)) => state,
            Err(WaitEnd::Shutdown) => return Err(InsertError::Shutdown),
            Err(WaitEnd::WouldWait { why }) => return Err(InsertError::WouldWait { why }),
            Err(WaitEnd::TimedOut { waited_ms, why }) => {
                return Err(InsertError::Timeout { waited_ms, why });
            }
        };
        let key = (header.actor, header.env_slot);
        let open = state.episodes.get(&key).copied();
        let stream = StreamPosition {
            open: open.map(|open| OpenStream {
                episode: open.episode,
                last_index: open.last_index,
            }),
            closed: state.closed.get(&key).copied(),
        };
        let prev = match episode_order(stream, header) {
            Ok(StreamEvent::Repeat) => {
                state.counters.repeats += 1;
                let repeats = state.counters.repeats;
                if repeats.is_power_of_two() {
                    tracing::info!(
                        actor = key.0,
                        slot = key.1,
                        episode = header.episode,
                        step = header.step_index,
                        repeats,
                        "replay/dropped_repeat: a step the table already holds came again \
                         (a host's resend after a restart); dropped"
                    );
                }
                return Err(InsertError::Repeat);
            }
            Ok(StreamEvent::Starts { .. }) => {
                if let Some(open) = state.episodes.remove(&key) {
                    tracing::warn!(
                        actor = key.0,
                        slot = key.1,
                        episode = open.episode,
                        "a new episode began while one was open (the actor restarted); the \
                         open episode ends as truncated"
                    );
                    self.truncate_open(&mut state, key, open);
                }
                NONE
            }
            Ok(StreamEvent::Continues) => open.map_or(NONE, |open| open.last_id),
            Err(rejection) => {
                let reason = Reason::Invalid(rejection);
                state.counters.rejected.count_slot(reason.stat_slot());
                let detail = match state.episodes.remove(&key) {
                    Some(open) => {
                        self.truncate_open(&mut state, key, open);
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
        // The wait above saw no pin on the step this slot held.
        let written = self.fill_record(&mut state, id, |record| {
            record[..payload.len()].copy_from_slice(payload);
        });
        if written.is_none() {
            return Err(InsertError::WouldWait {
                why: "a batch reading the oldest slot",
            });
        }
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
        if prev != NONE {
            let prev_slot = self.slot(prev);
            if state.meta[prev_slot].id == prev {
                state.meta[prev_slot].next = id;
            }
        }
        let ends = header.flags & (step_flags::TERMINAL | step_flags::TRUNCATED) != 0;
        if ends {
            state.episodes.remove(&key);
            state.closed.insert(
                key,
                OpenStream {
                    episode: header.episode,
                    last_index: header.step_index,
                },
            );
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
                self.truncate_open(&mut state, *key, open);
            }
        }
        drop(state);
        self.notify();
        keys.len()
    }

    /// Marks the last step of the open episode of stream `key` (already taken out of the
    /// open ones) truncated, keeps it as the stream's closed episode, and makes the steps
    /// whose window it shortened sampleable.
    pub(super) fn truncate_open(&self, state: &mut State, key: (u32, u32), open: OpenEpisode) {
        state.counters.episodes_truncated += 1;
        state.closed.insert(
            key,
            OpenStream {
                episode: open.episode,
                last_index: open.last_index,
            },
        );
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

    /// Actors that have an open episode in the table, ascending.
    pub fn actors_with_open_episodes(&self) -> Vec<u32> {
        let state = self.lock();
        let mut actors: Vec<u32> = state.episodes.keys().map(|key| key.0).collect();
        actors.sort_unstable();
        actors.dedup();
        actors
    }
}
