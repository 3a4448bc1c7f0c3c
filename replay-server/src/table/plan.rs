//! Sample planning: the batch layout a request asks for, and which step ids each row of a
//! batch reads (frame stacks and n-step windows of transitions, windows of sequences),
//! chosen by the selector under the table lock.

use super::*;

/// Step ids a batch reads, row-major.
pub(super) struct Plan {
    /// What each row is.
    pub(super) kind: PlanKind,
    /// The step ids each row reads, `width` per row.
    pub(super) ids: Vec<u64>,
    /// Ids per row.
    pub(super) width: usize,
}

#[derive(Debug, Clone, Copy)]
pub(super) enum PlanKind {
    /// A transition: the stack at t (`depth` frames) and at t + m.
    Transitions {
        /// The frame stack.
        depth: usize,
    },
    /// A sequence of `len` steps.
    Sequences {
        /// Steps per sequence.
        len: usize,
    },
}

impl Table {
    pub(super) fn request_layout(
        &self,
        request: &SampleRequest,
    ) -> Result<BatchLayout, (Reason, String)> {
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
            sample_kind::TRANSITIONS => {
                BatchLayout::transitions_of(&self.spec, batch, request.modalities)
            }
            _ => BatchLayout::sequences_of(
                &self.spec,
                batch,
                request.sequence_len as usize,
                request.modalities,
            ),
        })
    }

    /// The frame-stack ids ending at `id`, oldest first, repeating the episode's first.
    pub(super) fn stack_ids(&self, state: &State, id: u64, out: &mut [u64]) {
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

    pub(super) fn plan_transitions(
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
        // Importance weights (N·P)^-β normalised by the batch maximum; 1 for uniform. Only
        // for a request that asked for the item info.
        if layout.array(crate::batch_names::PRIORITY_WEIGHT).is_some() {
            write_priority_weights(
                out,
                layout,
                &probabilities,
                state.selector.len(),
                &self.config,
            );
        }
        Ok(Plan {
            kind: PlanKind::Transitions { depth },
            ids,
            width,
        })
    }

    pub(super) fn plan_sequences(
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
    pub(super) fn window_exists(&self, state: &State, id: u64, len: usize) -> bool {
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
    pub(super) fn sequence_ids(&self, state: &State, id: u64, out: &mut [u64]) -> bool {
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
}

/// The prioritized selector's importance weights `(N·P)^-β`, normalised by the batch
/// maximum (1 for the other selectors), into `priority_weight`.
fn write_priority_weights(
    out: &mut [Out],
    layout: &BatchLayout,
    probabilities: &[f64],
    items: u64,
    config: &ReplayConfig,
) {
    let count = items.max(1) as f64;
    let beta = config.importance_exponent;
    let weights: Vec<f64> = probabilities
        .iter()
        .map(|&p| (count * p).powf(-beta))
        .collect();
    let max = weights.iter().copied().fold(f64::MIN_POSITIVE, f64::max);
    for (row, weight) in weights.iter().enumerate() {
        let value = if config.selector == SelectorKind::Prioritized {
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
}
