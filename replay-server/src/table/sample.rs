//! One sample request from admission to the written response: the request's layout
//! checked against the response, the wait for the rate limiter and for items, the plan
//! under the lock, the copy under a pin without it, and a response whose every byte is
//! written whatever the outcome (header, arrays, zeros in the gaps). The header written
//! is also handed back (`SampleSummary::header`, `SampleError::header`), so the server
//! sets the response's user header without decoding the payload.

use super::*;

impl Table {
    /// Serves `request` into `out` (see [`Table::sample_into_uninit`]).
    pub(super) fn sample(
        &self,
        request: &SampleRequest,
        out: &mut [Out],
        workers: usize,
    ) -> Result<SampleSummary, SampleError> {
        match self.serve(request, out, workers) {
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
                let written = if out.len() >= HEADER_BYTES {
                    put_header(&err.header(request.request_id, self.spec.layout_hash), out);
                    ENCODED_HEADER_BYTES
                } else {
                    0
                };
                zero(&mut out[written..]);
                Err(err)
            }
        }
    }

    fn serve(
        &self,
        request: &SampleRequest,
        out: &mut [Out],
        workers: usize,
    ) -> Result<(SampleSummary, BatchLayout), SampleError> {
        let reject = |table: &Table, reason: Reason, detail: String| {
            table.count_reject(reason);
            Err(SampleError::Rejected { reason, detail })
        };
        let layout = match self.request_layout(request) {
            Ok(layout) => layout,
            Err((reason, detail)) => return reject(self, reason, detail),
        };
        if out.len() < layout.total {
            let detail = format!(
                "response of {} bytes, the batch needs {}",
                out.len(),
                layout.total
            );
            return reject(self, Reason::BufferTooSmall, detail);
        }
        let rows = layout.rows;
        let timeout = Duration::from_millis(u64::from(request.timeout_ms));
        let need_items = if self.config.max_times_sampled > 0 {
            rows as u64
        } else {
            1
        };
        // Wait while the limiter holds samples back or too few items are in the table.
        let blocked = |state: &State| {
            if !state.limiter.can_sample(rows as u64) {
                Some("the rate limiter")
            } else if state.selector.len() < need_items {
                Some("items in the table")
            } else {
                None
            }
        };
        let timed_out =
            |waited_ms: u64, why: &'static str| Err(SampleError::Timeout { waited_ms, why });
        let (mut state, waited) = match self.wait_for(self.lock(), Waiter::Sample, timeout, blocked)
        {
            Ok(ready) => ready,
            Err(WaitEnd::Shutdown) => return Err(SampleError::Shutdown),
            Err(WaitEnd::TimedOut { waited_ms, why }) => return timed_out(waited_ms, why),
            // Only an insert is answered "would wait" (`Waiter::Insert`).
            Err(WaitEnd::WouldWait { why }) => return timed_out(0, why),
        };
        let plan = match request.kind {
            sample_kind::TRANSITIONS => self.plan_transitions(&mut state, request, &layout, out),
            _ => self.plan_sequences(&mut state, request, &layout, out),
        };
        let plan = match plan {
            Ok(plan) => plan,
            Err((reason, detail)) => {
                drop(state);
                return reject(self, reason, detail);
            }
        };
        state.limiter.sampled(rows as u64);
        state.counters.items_sampled += rows as u64;
        state.counters.batches += 1;
        let oldest_read = plan.ids.iter().copied().min().unwrap_or(NONE);
        let pin = self.pin(&mut state, oldest_read);
        drop(state);
        self.notify();

        self.copy_rows(&plan, &pin, &layout, out, workers.max(1).min(rows));
        drop(pin);
        let header = layout.header(request.request_id, self.spec.layout_hash);
        put_header(&header, out);
        Ok((
            SampleSummary {
                rows,
                bytes: layout.total,
                waited,
                header,
            },
            layout,
        ))
    }
}
