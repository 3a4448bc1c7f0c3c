//! The table's answers that are not data: why a step or request was refused ([`Reason`],
//! the shared validation's [`Rejection`]s and the table's own refusals), the errors of
//! building the table, inserting and sampling, and what a served batch was.

use super::*;
use mmrl_shared::wire::BatchHeader;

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
    /// Not a fault: the table already holds this step (same stream, episode and an index
    /// at or before the last held), so it came again (a host bridge's resend after a
    /// restart). Dropped and counted (`replay/dropped_repeat`); the stream is unchanged.
    #[error("the table already holds this step (a repeat)")]
    Repeat,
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

impl SampleError {
    /// The header that answers a request this error ended (written at the start of the
    /// response and sent as its user header).
    pub fn header(&self, request_id: u64, layout_hash: u64) -> BatchHeader {
        let (status, detail) = match self {
            SampleError::Rejected { reason, .. } => (batch_status::REJECTED, reason.code()),
            SampleError::Timeout { .. } => (batch_status::TIMEOUT, 0),
            SampleError::Shutdown => (batch_status::SHUTDOWN, 0),
        };
        empty_header(status, detail, request_id, layout_hash)
    }
}

/// What a served batch held.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleSummary {
    /// Rows.
    pub rows: usize,
    /// Bytes of the response used.
    pub bytes: usize,
    /// Whether the request had to wait for the rate limiter or an empty table.
    pub waited: bool,
    /// The header written at the start of the response.
    pub header: BatchHeader,
}
