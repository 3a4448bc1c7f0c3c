//! Batch assembly: the rows of a plan copied from the ring straight into the caller's
//! (possibly uninitialised) response memory, split across worker threads by row range,
//! outside the table lock (the plan's pin keeps the slots it reads).

use super::*;

pub(super) type Out = MaybeUninit<u8>;

/// Writes an encoded header into possibly uninitialized response memory.
pub(super) fn put_header(header: &mmrl_shared::wire::BatchHeader, out: &mut [Out]) {
    let mut bytes = [0u8; ENCODED_HEADER_BYTES];
    encode_header(header, &mut bytes);
    out[..ENCODED_HEADER_BYTES].write_copy_of_slice(&bytes);
}

pub(super) fn zero(out: &mut [Out]) {
    for byte in out {
        byte.write(0);
    }
}

/// Writes `data` as row `row` of an array the request asked for (`None`: left out).
pub(super) fn copy_row(out: &mut Option<&mut [Out]>, row: usize, data: &[u8]) {
    if let Some(out) = out {
        out[row * data.len()..][..data.len()].write_copy_of_slice(data);
    }
}

pub(super) fn write_f32(
    out: &mut [Out],
    layout: &BatchLayout,
    name: &str,
    index: usize,
    value: f32,
) {
    if let Some(array) = layout.array(name) {
        out[array.offset + 4 * index..][..4].write_copy_of_slice(&value.to_le_bytes());
    }
}

pub(super) fn write_u64(
    out: &mut [Out],
    layout: &BatchLayout,
    name: &str,
    index: usize,
    value: u64,
) {
    if let Some(array) = layout.array(name) {
        out[array.offset + 8 * index..][..8].write_copy_of_slice(&value.to_le_bytes());
    }
}

pub(super) fn write_u8(out: &mut [Out], layout: &BatchLayout, name: &str, index: usize, value: u8) {
    if let Some(array) = layout.array(name) {
        out[array.offset + index].write(value);
    }
}

/// Splits the regions of `arrays` (by increasing offset; `None` for an array the request
/// left out) into per-worker row ranges: per worker, one slot per array.
pub(super) fn split_rows<'a>(
    out: &'a mut [Out],
    arrays: &[Option<ArraySpec>],
    rows: usize,
    bounds: &[usize],
) -> Vec<Vec<Option<&'a mut [Out]>>> {
    let workers = bounds.len() - 1;
    let mut parts: Vec<Vec<Option<&'a mut [Out]>>> = (0..workers)
        .map(|_| Vec::with_capacity(arrays.len()))
        .collect();
    let mut rest: &'a mut [Out] = out;
    let mut at = 0;
    for array in arrays {
        let Some(array) = array else {
            parts.iter_mut().for_each(|part| part.push(None));
            continue;
        };
        let tail = std::mem::take(&mut rest);
        let (_, tail) = tail.split_at_mut(array.offset - at);
        let (mut region, tail) = tail.split_at_mut(rows * array.row_bytes);
        rest = tail;
        at = array.offset + rows * array.row_bytes;
        for (worker, part) in parts.iter_mut().enumerate() {
            let bytes = (bounds[worker + 1] - bounds[worker]) * array.row_bytes;
            let (chunk, remaining) = std::mem::take(&mut region).split_at_mut(bytes);
            part.push(Some(chunk));
            region = remaining;
        }
    }
    parts
}

impl Table {
    /// Copies the per-step payload parts of a plan into the response, rows split between
    /// `workers` threads, reading the records through `pin` (which covers the plan).
    pub(super) fn copy_rows(
        &self,
        plan: &Plan,
        pin: &Pin<'_>,
        layout: &BatchLayout,
        out: &mut [Out],
        workers: usize,
    ) {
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
        // The arrays the request asked for (a modality left out has none).
        let arrays: Vec<Option<ArraySpec>> = names
            .iter()
            .map(|name| layout.array(name).copied())
            .collect();
        let rows = layout.rows;
        let bounds: Vec<usize> = (0..=workers).map(|w| w * rows / workers).collect();
        let mut parts = split_rows(out, &arrays, rows, &bounds);
        if workers == 1 {
            if let Some(slices) = parts.pop() {
                self.copy_part(plan, pin, 0..rows, slices);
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
                    handles.push(scope.spawn(move || self.copy_part(plan, pin, range, slices)));
                }
            }
            if let Some((range, slices)) = first {
                self.copy_part(plan, pin, range, slices);
            }
        });
    }

    pub(super) fn copy_part(
        &self,
        plan: &Plan,
        pin: &Pin<'_>,
        rows: std::ops::Range<usize>,
        mut slices: Vec<Option<&mut [Out]>>,
    ) {
        let l = &self.layout;
        let frame = l.frame_len;
        let proprio = l.proprio_offset..l.state_offset;
        let state = l.state_offset..l.action_offset;
        let action = l.action_offset..l.total;
        let record = |id: u64| pin.record(id);
        match plan.kind {
            PlanKind::Transitions { depth } => {
                let [obs, prop, st, act, next_obs, next_prop, next_st] = &mut slices[..] else {
                    return;
                };
                let stack = depth * frame;
                let copy_stack = |out: &mut Option<&mut [Out]>, local: usize, ids: &[u64]| {
                    if let Some(out) = out {
                        for (index, &id) in ids.iter().enumerate() {
                            out[local * stack + index * frame..][..frame]
                                .write_copy_of_slice(&record(id)[..frame]);
                        }
                    }
                };
                for (local, row) in rows.enumerate() {
                    let ids = &plan.ids[row * plan.width..(row + 1) * plan.width];
                    copy_stack(obs, local, &ids[..depth]);
                    copy_stack(next_obs, local, &ids[depth..2 * depth]);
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
                        copy_row(frames, at, &data[..frame]);
                        copy_row(prop, at, &data[proprio.clone()]);
                        copy_row(st, at, &data[state.clone()]);
                        copy_row(act, at, &data[action.clone()]);
                    }
                }
            }
        }
    }
}
