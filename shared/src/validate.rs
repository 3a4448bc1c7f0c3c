//! Validation of everything read from shared memory. Other processes write it, so nothing
//! in it is trusted: every header field and payload value is checked before use, and a
//! failure is a typed [`Rejection`] that callers count per reason ([`RejectionCounts`]).
//!
//! - [`check_step`]: one step (header + payload) against the run's [`EnvSpec`].
//! - [`episode_order`], the one episode-order rule, and [`EpisodeTracker`] that applies it
//!   per (actor, env slot): an episode starts with a FIRST step, step indices increase by
//!   one, nothing arrives after its end, and a step the stream already holds (a resend) is
//!   a repeat, dropped without harm.
//! - [`check_sample_request`]: a learner's request against the server's limits.
//! - [`check_weights_header`]: a weight broadcast against the expected layout.

use std::collections::HashMap;

use crate::wire::{
    EnvSpec, REJECTION_SLOTS, SCHEMA_VERSION, SampleRequest, StepHeader, StepLayout, WeightsHeader,
    modality_bits, sample_kind, step_flags,
};

/// Why a message from shared memory was refused. `code()` indexes
/// [`crate::wire::ReplayStats::rejected_by_reason`].
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// The message speaks another wire schema version.
    #[error("schema version {got}, this build speaks {SCHEMA_VERSION}")]
    SchemaVersion {
        /// The message's schema version.
        got: u32,
    },
    /// The message was made for another layout (env spec, or a weights' network) than
    /// the one expected.
    #[error("layout hash {got:#018x}, the run's is {want:#018x}")]
    LayoutHash {
        /// The message's layout hash.
        got: u64,
        /// The expected layout hash.
        want: u64,
    },
    /// The step's payload has another length than the run's step layout.
    #[error("payload of {got} bytes, the layout wants {want}")]
    PayloadLength {
        /// The payload's length in bytes.
        got: usize,
        /// The layout's length in bytes.
        want: usize,
    },
    /// The step sets flag bits that mean nothing; holds those bits.
    #[error("unknown flag bits {0:#04x}")]
    UnknownFlags(u8),
    /// The step's flags contradict each other or its index (terminal and truncated, first
    /// and last, or first at a step index other than 0); holds the flags.
    #[error("flags {0:#04x} are contradictory (terminal and truncated, or first and last)")]
    ConflictingFlags(u8),
    /// The step's reward is NaN or an infinity.
    #[error("reward is not finite")]
    NonFiniteReward,
    /// The step's discount is outside [0, 1], or not 0 at a terminal; holds it.
    #[error("discount {0} is not in [0, 1] (or not 0 at a terminal)")]
    BadDiscount(f32),
    /// A proprio value of the step is NaN or an infinity.
    #[error("proprio value {index} is not finite")]
    NonFiniteProprio {
        /// The value's position in the proprio vector.
        index: usize,
    },
    /// A state value of the step is NaN or an infinity.
    #[error("state value {index} is not finite")]
    NonFiniteState {
        /// The value's position in the state vector.
        index: usize,
    },
    /// An action value of the step is not finite or lies outside the task's bounds.
    #[error("action value {index} = {value} is not finite or outside the bounds")]
    ActionOutOfBounds {
        /// The value's position in the action.
        index: usize,
        /// The value.
        value: f32,
    },
    /// The step does not follow its stream's last one (see [`EpisodeTracker`]).
    #[error("step {step_index} of episode {episode} arrived out of order")]
    EpisodeOrder {
        /// The step's episode.
        episode: u64,
        /// The step's index in its episode.
        step_index: u32,
    },
    /// The request's kind is not a `sample_kind` value; holds it.
    #[error("request kind {0} is unknown")]
    UnknownKind(u32),
    /// A field of the request lies outside the server's limits.
    #[error("request field {field} = {value} is outside [{min}, {max}]")]
    RequestField {
        /// The field's name.
        field: &'static str,
        /// The field's value (-1 for a gamma that is not finite).
        value: f64,
        /// The smallest value allowed.
        min: f64,
        /// The largest value allowed.
        max: f64,
    },
    /// The weights' header or payload holds another number of parameters than the
    /// network has.
    #[error("weights carry {got} parameters, the network has {want}")]
    ParameterCount {
        /// The smaller of the header's parameter count and the payload's length.
        got: u64,
        /// The network's parameter count.
        want: u64,
    },
}

/// Number of distinct [`Rejection`] codes.
pub const REJECTION_KINDS: usize = 14;

impl Rejection {
    /// Stable small integer of the reason (for counters on the wire).
    pub fn code(&self) -> usize {
        match self {
            Rejection::SchemaVersion { .. } => 0,
            Rejection::LayoutHash { .. } => 1,
            Rejection::PayloadLength { .. } => 2,
            Rejection::UnknownFlags(_) => 3,
            Rejection::ConflictingFlags(_) => 4,
            Rejection::NonFiniteReward => 5,
            Rejection::BadDiscount(_) => 6,
            Rejection::NonFiniteProprio { .. } => 7,
            Rejection::NonFiniteState { .. } => 8,
            Rejection::ActionOutOfBounds { .. } => 9,
            Rejection::EpisodeOrder { .. } => 10,
            Rejection::UnknownKind(_) => 11,
            Rejection::RequestField { .. } => 12,
            Rejection::ParameterCount { .. } => 13,
        }
    }

    /// Metric name of a code (`dropped_nan_reward`, ...), for logs and `metrics.csv`.
    pub fn name_of(code: usize) -> &'static str {
        const NAMES: [&str; REJECTION_KINDS] = [
            "dropped_schema_version",
            "dropped_layout_hash",
            "dropped_payload_length",
            "dropped_unknown_flags",
            "dropped_conflicting_flags",
            "dropped_nan_reward",
            "dropped_bad_discount",
            "dropped_nan_proprio",
            "dropped_nan_state",
            "dropped_action_bounds",
            "dropped_episode_order",
            "dropped_unknown_kind",
            "dropped_request_field",
            "dropped_parameter_count",
        ];
        NAMES.get(code).copied().unwrap_or("dropped_unknown")
    }
}

/// Rejections counted per reason: the one counter of the validation and the replay table
/// (the slots its `ReplayStats::rejected_by_reason` carries).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RejectionCounts {
    /// Count per slot: a [`Rejection::code`], then (from [`REJECTION_KINDS`] on) the
    /// replay table's own refusals.
    pub by_reason: [u64; REJECTION_SLOTS],
}

const _: () = assert!(
    REJECTION_KINDS < REJECTION_SLOTS,
    "room for the table's refusals"
);

impl RejectionCounts {
    /// Counts one rejection.
    pub fn count(&mut self, rejection: &Rejection) {
        self.by_reason[rejection.code()] += 1;
    }

    /// Counts one rejection by slot (the replay table's own refusals have slots of their
    /// own after the [`Rejection`] codes); a slot past the end counts in the last one.
    pub fn count_slot(&mut self, slot: usize) {
        self.by_reason[slot.min(REJECTION_SLOTS - 1)] += 1;
    }

    /// All rejections.
    pub fn total(&self) -> u64 {
        self.by_reason.iter().sum()
    }

    /// `(metric name, count)` of every reason with a non-zero count.
    pub fn nonzero(&self) -> Vec<(&'static str, u64)> {
        (0..REJECTION_KINDS)
            .filter(|&code| self.by_reason[code] > 0)
            .map(|code| (Rejection::name_of(code), self.by_reason[code]))
            .collect()
    }
}

/// Tolerance on action bounds (actions are clipped in f32 by the actor).
const ACTION_SLACK: f32 = 1e-5;

/// Checks one step against the run's spec: version, layout hash, length, flags, finite
/// reward/discount/proprio/state, actions within bounds.
pub fn check_step(spec: &EnvSpec, header: &StepHeader, payload: &[u8]) -> Result<(), Rejection> {
    if header.schema_version != SCHEMA_VERSION {
        return Err(Rejection::SchemaVersion {
            got: header.schema_version,
        });
    }
    if header.layout_hash != spec.layout_hash {
        return Err(Rejection::LayoutHash {
            got: header.layout_hash,
            want: spec.layout_hash,
        });
    }
    let layout = StepLayout::new(spec);
    if payload.len() != layout.total {
        return Err(Rejection::PayloadLength {
            got: payload.len(),
            want: layout.total,
        });
    }
    check_flags(header)?;
    if !header.reward.is_finite() {
        return Err(Rejection::NonFiniteReward);
    }
    let discount = header.discount;
    let terminal_ok = !header.has(step_flags::TERMINAL) || discount == 0.0;
    if !(0.0..=1.0).contains(&discount) || !terminal_ok {
        return Err(Rejection::BadDiscount(discount));
    }
    let floats = |range: std::ops::Range<usize>| {
        payload[range]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
    };
    if let Some(index) =
        floats(layout.proprio_offset..layout.state_offset).position(|v| !v.is_finite())
    {
        return Err(Rejection::NonFiniteProprio { index });
    }
    if let Some(index) =
        floats(layout.state_offset..layout.action_offset).position(|v| !v.is_finite())
    {
        return Err(Rejection::NonFiniteState { index });
    }
    let action = floats(layout.action_offset..layout.total);
    for (index, ((value, &low), &high)) in action.zip(spec.low()).zip(spec.high()).enumerate() {
        if !(value >= low - ACTION_SLACK && value <= high + ACTION_SLACK) {
            return Err(Rejection::ActionOutOfBounds { index, value });
        }
    }
    Ok(())
}

fn check_flags(header: &StepHeader) -> Result<(), Rejection> {
    let flags = header.flags;
    if flags & !step_flags::ALL != 0 {
        return Err(Rejection::UnknownFlags(flags & !step_flags::ALL));
    }
    let last = flags & (step_flags::TERMINAL | step_flags::TRUNCATED);
    let both_ends = last == step_flags::TERMINAL | step_flags::TRUNCATED;
    let first_and_last = flags & step_flags::FIRST != 0 && last != 0;
    let first_not_zero = flags & step_flags::FIRST != 0 && header.step_index != 0;
    if both_ends || first_and_last || first_not_zero {
        return Err(Rejection::ConflictingFlags(flags));
    }
    Ok(())
}

/// An episode's place in its stream, as far as the order rule needs it: its number and
/// the index of its last step so far (or, for a closed episode, its last step held).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OpenStream {
    /// The episode's number.
    pub episode: u64,
    /// Step index of its last step so far.
    pub last_index: u32,
}

/// Where one (actor, env slot) stream stands: its open episode, and the last episode it
/// closed (ended, or cut as truncated). The closed one is kept for good, so that a step
/// sent again (a host bridge's resend to a restarted hub) is known as one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamPosition {
    /// The open episode, if any.
    pub open: Option<OpenStream>,
    /// The last closed episode, if any.
    pub closed: Option<OpenStream>,
}

impl StreamPosition {
    /// The open episode ends (a last step, a truncation, a refused step): it becomes the
    /// stream's closed one.
    pub fn close(&mut self) {
        if let Some(open) = self.open.take() {
            self.closed = Some(open);
        }
    }
}

/// What [`episode_order`] says of a valid step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamEvent {
    /// The step continues (or ends) the open episode.
    Continues,
    /// The step starts a new episode; `truncated_previous` when the stream still had an
    /// open episode (an actor restarted): the caller must close it as truncated.
    Starts {
        /// The stream still had an open episode.
        truncated_previous: bool,
    },
    /// The stream already holds this step (same episode, an index at or before the last
    /// one held): a message sent again after its acknowledgement was lost, by a host
    /// bridge to a restarted hub. The caller drops it and leaves the stream as it is.
    Repeat,
}

/// The one episode-order rule, applied by the replay table and by [`EpisodeTracker`]:
/// - a step of the stream's open or last closed episode, at an index already held, is a
///   [`StreamEvent::Repeat`]: dropped, and nothing else changes (so a resend neither
///   stores an episode twice nor cuts the open one); so is a step of an earlier episode
///   of the same actor process (the same base, [`episode_process`]) than the stream's
///   newest, whose steps were all stored or refused once already;
/// - otherwise a FIRST step starts a new episode, closing the stream's open one as
///   truncated;
/// - any other step must continue the stream's open episode at the next step index. A
///   refused step also ends the open episode (as truncated: its continuity is broken), so
///   nothing more joins it.
///
/// Episode numbers are unique per stream across actor restarts (each actor process
/// numbers its episodes from its own base, [`episode_base`]), so a restarted actor's
/// first episode is never taken for a repeat of its predecessor's.
pub fn episode_order(
    stream: StreamPosition,
    header: &StepHeader,
) -> Result<StreamEvent, Rejection> {
    let holds = |held: Option<OpenStream>| {
        held.is_some_and(|held| {
            held.episode == header.episode && header.step_index <= held.last_index
        })
    };
    let newest = stream
        .open
        .map(|open| open.episode)
        .max(stream.closed.map(|closed| closed.episode));
    let earlier_of_the_same_process = newest.is_some_and(|newest| {
        episode_process(newest) == episode_process(header.episode) && header.episode < newest
    });
    if holds(stream.open) || holds(stream.closed) || earlier_of_the_same_process {
        return Ok(StreamEvent::Repeat);
    }
    if header.has(step_flags::FIRST) {
        return Ok(StreamEvent::Starts {
            truncated_previous: stream.open.is_some(),
        });
    }
    match stream.open {
        Some(open)
            if open.episode == header.episode
                && header.step_index == open.last_index.wrapping_add(1) =>
        {
            Ok(StreamEvent::Continues)
        }
        _ => Err(Rejection::EpisodeOrder {
            episode: header.episode,
            step_index: header.step_index,
        }),
    }
}

/// Bits of an episode number below an actor process's base: the episodes one process
/// numbers (about a million) before its numbers could meet those of a process started a
/// millisecond later.
pub const EPISODE_BASE_SHIFT: u32 = 20;

/// The number an actor process gives its first episode: the Unix time in milliseconds
/// at its start, shifted by [`EPISODE_BASE_SHIFT`]. A restarted actor (a crash, a resumed
/// run, an actor host launched again) thus numbers its episodes apart from every earlier
/// process of its place in the run, which [`episode_order`]'s repeat rule needs. (A clock
/// stepped back by exactly the time between two starts could make them meet; the
/// damage is bounded by the two episodes a stream remembers exactly.)
pub fn episode_base(start_unix_ms: u64) -> u64 {
    start_unix_ms.wrapping_shl(EPISODE_BASE_SHIFT)
}

/// Which actor process numbered an episode: its number without the process's own count
/// (the start time of [`episode_base`]). Episodes of one process are ordered; those of
/// two processes are only told apart (a clock stepped back must not make a restarted
/// actor's episodes look old).
pub fn episode_process(episode: u64) -> u64 {
    episode >> EPISODE_BASE_SHIFT
}

/// Follows the order of steps per (actor, env slot) by [`episode_order`], keeping the
/// position of each stream.
#[derive(Debug, Clone, Default)]
pub struct EpisodeTracker {
    streams: HashMap<(u32, u32), StreamPosition>,
}

impl EpisodeTracker {
    /// A tracker with no streams.
    pub fn new() -> Self {
        Self::default()
    }

    /// Accepts the step if it follows its stream's last one, and records it; a refused
    /// step ends the stream's open episode; a repeat changes nothing.
    pub fn accept(&mut self, header: &StepHeader) -> Result<StreamEvent, Rejection> {
        let key = (header.actor, header.env_slot);
        let stream = self.streams.entry(key).or_default();
        let verdict = episode_order(*stream, header);
        let ended = header.has(step_flags::TERMINAL) || header.has(step_flags::TRUNCATED);
        match verdict {
            Ok(StreamEvent::Repeat) => {}
            Err(_) => stream.close(),
            Ok(StreamEvent::Starts { .. } | StreamEvent::Continues) => {
                if matches!(verdict, Ok(StreamEvent::Starts { .. })) {
                    stream.close();
                }
                stream.open = Some(OpenStream {
                    episode: header.episode,
                    last_index: header.step_index,
                });
                if ended {
                    stream.close();
                }
            }
        }
        verdict
    }

    /// Closes every open episode of an actor (it died): returns the slots whose episode
    /// was still open, which the caller closes as truncated. The streams' closed episodes
    /// are kept: the actor's steps may still arrive again.
    pub fn close_actor(&mut self, actor: u32) -> Vec<u32> {
        let mut open: Vec<u32> = self
            .streams
            .iter_mut()
            .filter(|((a, _), stream)| *a == actor && stream.open.is_some())
            .map(|((_, slot), stream)| {
                stream.close();
                *slot
            })
            .collect();
        open.sort_unstable();
        open
    }
}

/// Limits a server puts on sample requests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RequestLimits {
    /// Largest batch.
    pub max_batch: u32,
    /// Largest n-step.
    pub max_n_step: u32,
    /// Longest sub-sequence.
    pub max_sequence_len: u32,
}

/// Checks a sample request against the server's spec and limits.
pub fn check_sample_request(
    spec: &EnvSpec,
    request: &SampleRequest,
    limits: &RequestLimits,
) -> Result<(), Rejection> {
    if request.schema_version != SCHEMA_VERSION {
        return Err(Rejection::SchemaVersion {
            got: request.schema_version,
        });
    }
    if request.layout_hash != spec.layout_hash {
        return Err(Rejection::LayoutHash {
            got: request.layout_hash,
            want: spec.layout_hash,
        });
    }
    let field = |field: &'static str, value: f64, min: f64, max: f64| {
        if value >= min && value <= max {
            Ok(())
        } else {
            Err(Rejection::RequestField {
                field,
                value,
                min,
                max,
            })
        }
    };
    field(
        "batch",
        f64::from(request.batch),
        1.0,
        f64::from(limits.max_batch),
    )?;
    field(
        "modalities",
        f64::from(request.modalities),
        0.0,
        f64::from(modality_bits::EVERYTHING),
    )?;
    match request.kind {
        sample_kind::TRANSITIONS => {
            field(
                "n_step",
                f64::from(request.n_step),
                1.0,
                f64::from(limits.max_n_step),
            )?;
            let gamma = f64::from(request.gamma);
            field(
                "gamma",
                if gamma.is_finite() { gamma } else { -1.0 },
                0.0,
                1.0,
            )
        }
        sample_kind::SEQUENCES => field(
            "sequence_len",
            f64::from(request.sequence_len),
            1.0,
            f64::from(limits.max_sequence_len),
        ),
        other => Err(Rejection::UnknownKind(other)),
    }
}

/// Checks a weights header against the network layout and the run's env layout.
pub fn check_weights_header(
    header: &WeightsHeader,
    payload_len: usize,
    network_layout_hash: u64,
    parameter_count: u64,
    env_layout_hash: u64,
) -> Result<(), Rejection> {
    if header.schema_version != SCHEMA_VERSION {
        return Err(Rejection::SchemaVersion {
            got: header.schema_version,
        });
    }
    if header.env_layout_hash != env_layout_hash {
        return Err(Rejection::LayoutHash {
            got: header.env_layout_hash,
            want: env_layout_hash,
        });
    }
    if header.layout_hash != network_layout_hash {
        return Err(Rejection::LayoutHash {
            got: header.layout_hash,
            want: network_layout_hash,
        });
    }
    if header.parameter_count != parameter_count || payload_len as u64 != parameter_count {
        return Err(Rejection::ParameterCount {
            got: header.parameter_count.min(payload_len as u64),
            want: parameter_count,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{EnvSpecParams, write_f32s};

    fn spec() -> EnvSpec {
        EnvSpec::new(&EnvSpecParams {
            task: "test/validate",
            image: (3, 4, 4),
            proprio_size: 3,
            state_size: 2,
            action_low: &[-1.0, -2.0],
            action_high: &[1.0, 2.0],
            frame_stack: 3,
        })
        .unwrap()
    }

    fn good(spec: &EnvSpec) -> (StepHeader, Vec<u8>) {
        let layout = spec.step_layout();
        let mut payload = vec![0u8; layout.total];
        layout
            .write(
                &mut payload,
                &[7; 48],
                &[0.1, 0.2, 0.3],
                &[1.0, 2.0],
                &[0.5, -1.5],
            )
            .unwrap();
        let header = StepHeader {
            layout_hash: spec.layout_hash,
            step_index: 1,
            reward: 1.0,
            discount: 1.0,
            ..StepHeader::versioned()
        };
        (header, payload)
    }

    #[test]
    fn a_good_step_passes() {
        let spec = spec();
        let (header, payload) = good(&spec);
        assert_eq!(check_step(&spec, &header, &payload), Ok(()));
    }

    #[test]
    fn each_malformed_field_is_rejected_with_its_reason() {
        let spec = spec();
        let layout = spec.step_layout();
        let (header, payload) = good(&spec);
        let check = |h: StepHeader, p: &[u8]| check_step(&spec, &h, p).unwrap_err();

        assert_eq!(
            check(
                StepHeader {
                    schema_version: 9,
                    ..header
                },
                &payload
            )
            .code(),
            0
        );
        assert_eq!(
            check(
                StepHeader {
                    layout_hash: 1,
                    ..header
                },
                &payload
            )
            .code(),
            1
        );
        assert_eq!(
            check(header, &payload[1..]),
            Rejection::PayloadLength {
                got: layout.total - 1,
                want: layout.total
            }
        );
        assert_eq!(
            check(
                StepHeader {
                    flags: 0x40,
                    ..header
                },
                &payload
            )
            .code(),
            3
        );
        let both = step_flags::TERMINAL | step_flags::TRUNCATED;
        assert_eq!(
            check(
                StepHeader {
                    flags: both,
                    discount: 0.0,
                    ..header
                },
                &payload
            )
            .code(),
            4
        );
        assert_eq!(
            check(
                StepHeader {
                    flags: step_flags::FIRST,
                    ..header
                },
                &payload
            )
            .code(),
            4
        );
        assert_eq!(
            check(
                StepHeader {
                    reward: f32::NAN,
                    ..header
                },
                &payload
            )
            .code(),
            5
        );
        assert_eq!(
            check(
                StepHeader {
                    reward: f32::INFINITY,
                    ..header
                },
                &payload
            )
            .code(),
            5
        );
        assert_eq!(
            check(
                StepHeader {
                    discount: 1.5,
                    ..header
                },
                &payload
            )
            .code(),
            6
        );
        let terminal = StepHeader {
            flags: step_flags::TERMINAL,
            ..header
        };
        assert_eq!(check(terminal, &payload), Rejection::BadDiscount(1.0));

        let mut bad = payload.clone();
        write_f32s(&mut bad[layout.proprio_offset + 4..], &[f32::NAN]);
        assert_eq!(
            check(header, &bad),
            Rejection::NonFiniteProprio { index: 1 }
        );
        let mut bad = payload.clone();
        write_f32s(&mut bad[layout.state_offset..], &[f32::NEG_INFINITY]);
        assert_eq!(check(header, &bad), Rejection::NonFiniteState { index: 0 });
        let mut bad = payload.clone();
        write_f32s(&mut bad[layout.action_offset + 4..], &[2.5]);
        assert_eq!(
            check(header, &bad),
            Rejection::ActionOutOfBounds {
                index: 1,
                value: 2.5
            }
        );
        let mut bad = payload.clone();
        write_f32s(&mut bad[layout.action_offset..], &[f32::NAN]);
        assert_eq!(check(header, &bad).code(), 9);
    }

    #[test]
    fn counts_name_their_reasons() {
        let mut counts = RejectionCounts::default();
        counts.count(&Rejection::NonFiniteReward);
        counts.count(&Rejection::NonFiniteReward);
        counts.count(&Rejection::ActionOutOfBounds {
            index: 0,
            value: 3.0,
        });
        assert_eq!(counts.total(), 3);
        assert_eq!(
            counts.nonzero(),
            vec![("dropped_nan_reward", 2), ("dropped_action_bounds", 1)]
        );
    }

    fn step(actor: u32, episode: u64, step_index: u32, flags: u8) -> StepHeader {
        StepHeader {
            actor,
            episode,
            step_index,
            flags,
            ..StepHeader::versioned()
        }
    }

    #[test]
    fn tracker_enforces_episode_order() {
        let mut tracker = EpisodeTracker::new();
        let first = StreamEvent::Starts {
            truncated_previous: false,
        };
        assert_eq!(tracker.accept(&step(0, 0, 0, step_flags::FIRST)), Ok(first));
        assert_eq!(
            tracker.accept(&step(0, 0, 1, 0)),
            Ok(StreamEvent::Continues)
        );
        assert_eq!(
            tracker.accept(&step(0, 0, 2, step_flags::TERMINAL)),
            Ok(StreamEvent::Continues)
        );
        // Nothing after the end of an episode; a step without a FIRST is refused.
        assert!(tracker.accept(&step(0, 0, 3, 0)).is_err());
        assert!(tracker.accept(&step(1, 0, 5, 0)).is_err());
        // The closed episode's steps sent again are repeats, its FIRST too: nothing starts.
        for index in 0..3 {
            let flags = if index == 0 { step_flags::FIRST } else { 0 };
            assert_eq!(
                tracker.accept(&step(0, 0, index, flags)),
                Ok(StreamEvent::Repeat)
            );
        }
        // A restarted actor numbers its episodes from its own base: a FIRST starts one.
        let restarted = episode_base(1_000);
        assert_eq!(
            tracker.accept(&step(0, restarted, 0, step_flags::FIRST)),
            Ok(first)
        );
        // A gap is refused and ends the open episode, so the next index is refused too;
        // the steps it held are still repeats.
        assert!(tracker.accept(&step(0, restarted, 2, 0)).is_err());
        assert!(tracker.accept(&step(0, restarted, 1, 0)).is_err());
        assert_eq!(
            tracker.accept(&step(0, restarted, 0, step_flags::FIRST)),
            Ok(StreamEvent::Repeat)
        );
        assert_eq!(tracker.accept(&step(0, 1, 0, step_flags::FIRST)), Ok(first));
        // Within the open episode, a step sent again is a repeat and the episode goes on.
        assert_eq!(
            tracker.accept(&step(0, 1, 1, 0)),
            Ok(StreamEvent::Continues)
        );
        assert_eq!(
            tracker.accept(&step(0, 1, 0, step_flags::FIRST)),
            Ok(StreamEvent::Repeat)
        );
        assert_eq!(tracker.accept(&step(0, 1, 1, 0)), Ok(StreamEvent::Repeat));
        assert_eq!(
            tracker.accept(&step(0, 1, 2, 0)),
            Ok(StreamEvent::Continues)
        );
        // A new episode while one is open: the open one is reported truncated.
        assert_eq!(
            tracker.accept(&step(0, 2, 0, step_flags::FIRST)),
            Ok(StreamEvent::Starts {
                truncated_previous: true
            })
        );
        let mut slot1 = step(0, 0, 0, step_flags::FIRST);
        slot1.env_slot = 1;
        tracker.accept(&slot1).unwrap();
        assert_eq!(tracker.close_actor(0), vec![0, 1]);
        assert_eq!(tracker.accept(&step(0, 7, 0, step_flags::FIRST)), Ok(first));
        // A dead actor's closed episodes are remembered: its steps sent again are repeats.
        assert_eq!(tracker.accept(&slot1), Ok(StreamEvent::Repeat));
        // Two episodes back, of the same process: a repeat too, and the open one goes on.
        let mut tracker = EpisodeTracker::new();
        let base = episode_base(2_000);
        for episode in base..base + 3 {
            tracker
                .accept(&step(2, episode, 0, step_flags::FIRST))
                .unwrap();
            tracker
                .accept(&step(2, episode, 1, step_flags::TERMINAL))
                .unwrap();
        }
        tracker
            .accept(&step(2, base + 3, 0, step_flags::FIRST))
            .unwrap();
        for (index, flags) in [(0, step_flags::FIRST), (1, step_flags::TERMINAL)] {
            assert_eq!(
                tracker.accept(&step(2, base, index, flags)),
                Ok(StreamEvent::Repeat)
            );
        }
        assert_eq!(
            tracker.accept(&step(2, base + 3, 1, 0)),
            Ok(StreamEvent::Continues)
        );
        // A process started at an earlier clock reading (a clock stepped back) is not
        // taken for an old one: its FIRST starts an episode.
        assert_eq!(
            tracker.accept(&step(2, episode_base(1_500), 0, step_flags::FIRST)),
            Ok(StreamEvent::Starts {
                truncated_previous: true
            })
        );
    }

    #[test]
    fn each_actor_process_numbers_its_episodes_apart() {
        // One process's million episodes stay below the next process's first, started a
        // millisecond later.
        let first = episode_base(1_766_000_000_000);
        let next = episode_base(1_766_000_000_001);
        assert!(first + (1 << EPISODE_BASE_SHIFT) - 1 < next);
        assert!(
            episode_base(4_102_444_800_000) > first,
            "no wrap before 2100"
        );
    }

    #[test]
    fn sample_requests_are_checked() {
        let spec = spec();
        let limits = RequestLimits {
            max_batch: 512,
            max_n_step: 10,
            max_sequence_len: 64,
        };
        let request = SampleRequest {
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::TRANSITIONS,
            batch: 256,
            n_step: 3,
            gamma: 0.99,
            layout_hash: spec.layout_hash,
            ..Default::default()
        };
        assert_eq!(check_sample_request(&spec, &request, &limits), Ok(()));
        let bad = |r: SampleRequest| check_sample_request(&spec, &r, &limits).unwrap_err();
        assert_eq!(
            bad(SampleRequest { kind: 7, ..request }),
            Rejection::UnknownKind(7)
        );
        assert_eq!(
            bad(SampleRequest {
                batch: 0,
                ..request
            })
            .code(),
            12
        );
        assert_eq!(
            bad(SampleRequest {
                batch: 513,
                ..request
            })
            .code(),
            12
        );
        assert_eq!(
            bad(SampleRequest {
                n_step: 0,
                ..request
            })
            .code(),
            12
        );
        assert_eq!(
            bad(SampleRequest {
                gamma: f32::NAN,
                ..request
            })
            .code(),
            12
        );
        assert_eq!(
            bad(SampleRequest {
                layout_hash: 3,
                ..request
            })
            .code(),
            1
        );
        let sequences = SampleRequest {
            kind: sample_kind::SEQUENCES,
            sequence_len: 32,
            ..request
        };
        assert_eq!(check_sample_request(&spec, &sequences, &limits), Ok(()));
        assert_eq!(
            bad(SampleRequest {
                sequence_len: 65,
                ..sequences
            })
            .code(),
            12
        );
    }

    #[test]
    fn weights_headers_are_checked() {
        let header = WeightsHeader {
            schema_version: SCHEMA_VERSION,
            version: 1,
            parameter_count: 10,
            layout_hash: 5,
            env_layout_hash: 6,
            ..Default::default()
        };
        assert_eq!(check_weights_header(&header, 10, 5, 10, 6), Ok(()));
        assert_eq!(
            check_weights_header(&header, 9, 5, 10, 6)
                .unwrap_err()
                .code(),
            13
        );
        assert_eq!(
            check_weights_header(&header, 10, 4, 10, 6)
                .unwrap_err()
                .code(),
            1
        );
        assert_eq!(
            check_weights_header(&header, 10, 5, 10, 7)
                .unwrap_err()
                .code(),
            1
        );
    }

    /// Property tests (proptest) over random bytes and random mutations of valid steps:
    /// `check_step` never panics or reads out of bounds, agrees with a plain reference
    /// reading of the rules (same verdict, same reason), accepts every valid step, and every
    /// rejection's details are true of the input.
    mod fuzz {
        use super::*;
        use proptest::prelude::*;

        /// Any f32 bit pattern (NaN, infinities, subnormals) or a plain value.
        fn any_f32() -> impl Strategy<Value = f32> {
            prop_oneof![
                any::<u32>().prop_map(f32::from_bits),
                -3.0f32..3.0,
                Just(0.0f32),
                Just(1.0f32),
                Just(f32::NAN),
                Just(f32::INFINITY),
            ]
        }

        /// Small specs of every shape: odd frame sizes (padding), no proprio or state.
        fn arb_spec() -> impl Strategy<Value = EnvSpec> {
            (
                1u32..4,
                1u32..7,
                1u32..7,
                0u32..6,
                0u32..4,
                prop::collection::vec((-3.0f32..0.0, 0.1f32..3.0), 1..5),
            )
                .prop_map(|(c, h, w, proprio_size, state_size, bounds)| {
                    let low: Vec<f32> = bounds.iter().map(|b| b.0).collect();
                    let high: Vec<f32> = bounds.iter().map(|b| b.1).collect();
                    EnvSpec::new(&EnvSpecParams {
                        task: "fuzz/step",
                        image: (c, h, w),
                        proprio_size,
                        state_size,
                        action_low: &low,
                        action_high: &high,
                        frame_stack: 3,
                    })
                    .unwrap()
                })
        }

        fn arb_header(layout_hash: u64) -> impl Strategy<Value = StepHeader> {
            (
                prop_oneof![3 => Just(SCHEMA_VERSION), 1 => any::<u32>()],
                prop_oneof![3 => Just(layout_hash), 1 => any::<u64>()],
                prop_oneof![3 => 0u8..16, 1 => any::<u8>()],
                prop_oneof![Just(0u32), Just(1u32), any::<u32>()],
                any_f32(),
                prop_oneof![0.0f32..=1.0, any_f32()],
                (any::<u32>(), any::<u32>(), any::<u64>(), any::<u64>()),
            )
                .prop_map(
                    |(version, hash, flags, step_index, reward, discount, ids)| StepHeader {
                        schema_version: version,
                        layout_hash: hash,
                        flags,
                        step_index,
                        reward,
                        discount,
                        actor: ids.0,
                        env_slot: ids.1,
                        episode: ids.2,
                        policy_version: ids.3,
                        reserved: [0; 7],
                    },
                )
        }

        fn read(layout: &StepLayout, payload: &[u8]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
            let mut proprio = vec![0.0; layout.proprio_len];
            let mut state = vec![0.0; layout.state_len];
            let mut action = vec![0.0; layout.action_len];
            layout.proprio(payload, &mut proprio);
            layout.state(payload, &mut state);
            layout.action(payload, &mut action);
            (proprio, state, action)
        }

        /// The rules of `check_step` read plainly, in their documented order: the code of
        /// the first one broken.
        fn reference(spec: &EnvSpec, h: &StepHeader, payload: &[u8]) -> Result<(), usize> {
            let layout = spec.step_layout();
            let (first, terminal, truncated) = (
                h.flags & step_flags::FIRST != 0,
                h.flags & step_flags::TERMINAL != 0,
                h.flags & step_flags::TRUNCATED != 0,
            );
            let rules = [
                h.schema_version == SCHEMA_VERSION,
                h.layout_hash == spec.layout_hash,
                payload.len() == layout.total,
                h.flags & !step_flags::ALL == 0,
                !(terminal && truncated)
                    && !(first && (terminal || truncated || h.step_index != 0)),
                h.reward.is_finite(),
                h.discount >= 0.0 && h.discount <= 1.0 && (!terminal || h.discount == 0.0),
            ];
            if let Some(code) = rules.iter().position(|ok| !ok) {
                return Err(code);
            }
            let (proprio, state, action) = read(&layout, payload);
            if proprio.iter().any(|v| !v.is_finite()) {
                return Err(7);
            }
            if state.iter().any(|v| !v.is_finite()) {
                return Err(8);
            }
            let in_bounds = action
                .iter()
                .zip(spec.low().iter().zip(spec.high()))
                .all(|(&v, (&low, &high))| v >= low - 1e-5 && v <= high + 1e-5);
            if !in_bounds {
                return Err(9);
            }
            Ok(())
        }

        /// Whether what a rejection says is true of the input.
        fn reason_is_true(spec: &EnvSpec, h: &StepHeader, payload: &[u8], r: &Rejection) -> bool {
            let layout = spec.step_layout();
            let finite_before = |values: &[f32], index: usize| {
                index < values.len()
                    && !values[index].is_finite()
                    && values[..index].iter().all(|v| v.is_finite())
            };
            match *r {
                Rejection::SchemaVersion { got } => got == h.schema_version,
                Rejection::LayoutHash { got, want } => {
                    got == h.layout_hash && want == spec.layout_hash
                }
                Rejection::PayloadLength { got, want } => {
                    got == payload.len() && want == layout.total
                }
                Rejection::UnknownFlags(bits) => bits != 0 && bits == h.flags & !step_flags::ALL,
                Rejection::ConflictingFlags(flags) => flags == h.flags,
                Rejection::NonFiniteReward => !h.reward.is_finite(),
                Rejection::BadDiscount(d) => d.to_bits() == h.discount.to_bits(),
                Rejection::NonFiniteProprio { index } => {
                    finite_before(&read(&layout, payload).0, index)
                }
                Rejection::NonFiniteState { index } => {
                    finite_before(&read(&layout, payload).1, index)
                }
                Rejection::ActionOutOfBounds { index, value } => read(&layout, payload)
                    .2
                    .get(index)
                    .is_some_and(|v| v.to_bits() == value.to_bits()),
                _ => false,
            }
        }

        fn assert_verdict(
            spec: &EnvSpec,
            h: &StepHeader,
            payload: &[u8],
        ) -> Result<(), TestCaseError> {
            let verdict = check_step(spec, h, payload);
            prop_assert_eq!(verdict.map_err(|r| r.code()), reference(spec, h, payload));
            if let Err(rejection) = verdict {
                prop_assert!(
                    reason_is_true(spec, h, payload, &rejection),
                    "{rejection:?} for {h:?}"
                );
                prop_assert!(!rejection.to_string().is_empty());
            }
            Ok(())
        }

        /// A valid step of `spec`: finite values, actions inside the bounds, coherent flags.
        fn arb_valid_step(spec: EnvSpec) -> impl Strategy<Value = (EnvSpec, StepHeader, Vec<u8>)> {
            let layout = spec.step_layout();
            (
                prop::collection::vec(any::<u8>(), layout.frame_len),
                prop::collection::vec(-1e6f32..1e6, layout.proprio_len + layout.state_len),
                prop::collection::vec(0.0f32..=1.0, layout.action_len),
                0usize..4,
                any::<bool>(),
                -1e3f32..1e3,
                0.0f32..=1.0,
                1u32..1000,
            )
                .prop_map(
                    move |(frame, values, fractions, end, success, reward, discount, index)| {
                        let (proprio, state) = values.split_at(layout.proprio_len);
                        let action: Vec<f32> = fractions
                            .iter()
                            .zip(spec.low().iter().zip(spec.high()))
                            .map(|(f, (low, high))| (low + f * (high - low)).clamp(*low, *high))
                            .collect();
                        let mut payload = vec![0u8; layout.total];
                        layout
                            .write(&mut payload, &frame, proprio, state, &action)
                            .unwrap();
                        let flags = [
                            step_flags::FIRST,
                            0,
                            step_flags::TERMINAL,
                            step_flags::TRUNCATED,
                        ][end]
                            | if success { step_flags::SUCCESS } else { 0 };
                        let header = StepHeader {
                            layout_hash: spec.layout_hash,
                            flags,
                            step_index: if end == 0 { 0 } else { index },
                            reward: if end == 0 { 0.0 } else { reward },
                            discount: if end == 2 { 0.0 } else { discount },
                            ..StepHeader::versioned()
                        };
                        (spec, header, payload)
                    },
                )
        }

        /// One edit of a step: header fields, bytes, length.
        #[derive(Debug, Clone)]
        enum Mutation {
            FlipByte { at: usize, xor: u8 },
            SetF32 { at: usize, bits: u32 },
            Truncate(usize),
            Extend(usize),
            Version(u32),
            Hash(u64),
            Flags(u8),
            StepIndex(u32),
            Reward(f32),
            Discount(f32),
        }

        fn arb_mutation() -> impl Strategy<Value = Mutation> {
            prop_oneof![
                (any::<usize>(), 1u8..=255).prop_map(|(at, xor)| Mutation::FlipByte { at, xor }),
                (any::<usize>(), any::<u32>()).prop_map(|(at, bits)| Mutation::SetF32 { at, bits }),
                (1usize..64).prop_map(Mutation::Truncate),
                (1usize..64).prop_map(Mutation::Extend),
                any::<u32>().prop_map(Mutation::Version),
                any::<u64>().prop_map(Mutation::Hash),
                any::<u8>().prop_map(Mutation::Flags),
                any::<u32>().prop_map(Mutation::StepIndex),
                any_f32().prop_map(Mutation::Reward),
                any_f32().prop_map(Mutation::Discount),
            ]
        }

        fn apply(
            mutation: &Mutation,
            layout: &StepLayout,
            h: &mut StepHeader,
            payload: &mut Vec<u8>,
        ) {
            match *mutation {
                Mutation::FlipByte { at, xor } => {
                    let len = payload.len();
                    if len > 0 {
                        payload[at % len] ^= xor;
                    }
                }
                Mutation::SetF32 { at, bits } => {
                    let floats = (layout.total - layout.proprio_offset) / 4;
                    let offset = layout.proprio_offset + 4 * (at % floats.max(1));
                    if floats > 0 && offset + 4 <= payload.len() {
                        payload[offset..offset + 4].copy_from_slice(&bits.to_le_bytes());
                    }
                }
                Mutation::Truncate(n) => payload.truncate(payload.len().saturating_sub(n)),
                Mutation::Extend(n) => payload.resize(payload.len() + n, 0xa5),
                Mutation::Version(v) => h.schema_version = v,
                Mutation::Hash(v) => h.layout_hash = v,
                Mutation::Flags(v) => h.flags = v,
                Mutation::StepIndex(v) => h.step_index = v,
                Mutation::Reward(v) => h.reward = v,
                Mutation::Discount(v) => h.discount = v,
            }
        }

        proptest! {
            #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

            #[test]
            fn random_headers_and_bytes_get_the_reference_verdict(
                (spec, header, payload) in arb_spec().prop_flat_map(|spec| {
                    let total = spec.step_layout().total;
                    (
                        Just(spec),
                        arb_header(spec.layout_hash),
                        prop_oneof![
                            prop::collection::vec(any::<u8>(), total),
                            prop::collection::vec(any::<u8>(), 0..2 * total + 8),
                        ],
                    )
                })
            ) {
                assert_verdict(&spec, &header, &payload)?;
            }

            #[test]
            fn valid_steps_pass_and_every_mutation_gets_the_reference_verdict(
                (spec, header, payload) in arb_spec().prop_flat_map(arb_valid_step),
                mutations in prop::collection::vec(arb_mutation(), 1..4),
            ) {
                prop_assert_eq!(check_step(&spec, &header, &payload), Ok(()));
                let layout = spec.step_layout();
                let (mut header, mut payload) = (header, payload);
                for mutation in &mutations {
                    apply(mutation, &layout, &mut header, &mut payload);
                    assert_verdict(&spec, &header, &payload)?;
                }
                // A wrong length is always caught, whatever else was edited.
                if matches!(mutations[0], Mutation::Truncate(_) | Mutation::Extend(_))
                    && mutations.len() == 1
                {
                    prop_assert_eq!(check_step(&spec, &header, &payload).map_err(|r| r.code()), Err(2));
                }
            }

            #[test]
            fn the_tracker_only_admits_ordered_episodes(
                steps in prop::collection::vec(
                    (0u32..2, 0u64..4, 0u32..5, prop_oneof![
                        Just(step_flags::FIRST), Just(0), Just(step_flags::TERMINAL), Just(step_flags::TRUNCATED)
                    ]),
                    1..64,
                )
            ) {
                let mut tracker = EpisodeTracker::new();
                // The last accepted step of each actor's open episode (None: no open one),
                // and the last step held of its last closed one.
                let mut last: HashMap<u32, StepHeader> = HashMap::new();
                let mut closed: HashMap<u32, StepHeader> = HashMap::new();
                for (actor, episode, step_index, flags) in steps {
                    let header = StepHeader { actor, episode, step_index, flags, ..StepHeader::versioned() };
                    let verdict = tracker.accept(&header);
                    let previous = last.get(&actor).copied();
                    let held = |h: Option<&StepHeader>| h.is_some_and(|h| h.episode == episode && step_index <= h.step_index);
                    let newest = previous.map(|p| p.episode).max(closed.get(&actor).map(|c| c.episode));
                    // One process numbered every episode here (all below its base's unit).
                    let earlier = newest.is_some_and(|newest| episode < newest);
                    let repeat = held(previous.as_ref()) || held(closed.get(&actor)) || earlier;
                    prop_assert_eq!(verdict == Ok(StreamEvent::Repeat), repeat, "a repeat is exactly a step held");
                    let ends = header.has(step_flags::TERMINAL) || header.has(step_flags::TRUNCATED);
                    match verdict {
                        Ok(StreamEvent::Repeat) => continue,
                        Ok(event) if header.has(step_flags::FIRST) => {
                            prop_assert_eq!(event, StreamEvent::Starts { truncated_previous: previous.is_some() });
                            if let Some(p) = last.remove(&actor) {
                                closed.insert(actor, p);
                            }
                        }
                        Ok(event) => {
                            let p = previous.ok_or_else(|| TestCaseError::fail("continued a stream without an open episode"))?;
                            prop_assert_eq!((p.episode, p.step_index + 1), (episode, step_index));
                            prop_assert_eq!(event, StreamEvent::Continues);
                        }
                        Err(_) => {
                            prop_assert!(!header.has(step_flags::FIRST), "a FIRST is never refused");
                            prop_assert!(previous.is_none_or(|p| (p.episode, p.step_index + 1) != (episode, step_index)));
                            if let Some(p) = last.remove(&actor) {
                                closed.insert(actor, p);
                            }
                            continue;
                        }
                    }
                    if ends {
                        last.remove(&actor);
                        closed.insert(actor, header);
                    } else {
                        last.insert(actor, header);
                    }
                }
            }

            #[test]
            fn random_sample_requests_are_accepted_only_within_limits(
                version in prop_oneof![Just(SCHEMA_VERSION), any::<u32>()],
                kind in 0u32..4,
                batch in prop_oneof![0u32..600, any::<u32>()],
                n_step in prop_oneof![0u32..12, any::<u32>()],
                sequence_len in prop_oneof![0u32..70, any::<u32>()],
                gamma in any_f32(),
                hash_ok in any::<bool>(),
            ) {
                let spec = spec();
                let limits = RequestLimits { max_batch: 512, max_n_step: 10, max_sequence_len: 64 };
                let request = SampleRequest {
                    schema_version: version,
                    kind,
                    batch,
                    n_step,
                    sequence_len,
                    gamma,
                    layout_hash: if hash_ok { spec.layout_hash } else { spec.layout_hash ^ 1 },
                    ..Default::default()
                };
                let verdict = check_sample_request(&spec, &request, &limits);
                let valid = version == SCHEMA_VERSION
                    && hash_ok
                    && (1..=512).contains(&batch)
                    && match kind {
                        sample_kind::TRANSITIONS => (1..=10).contains(&n_step) && (0.0..=1.0).contains(&gamma),
                        sample_kind::SEQUENCES => (1..=64).contains(&sequence_len),
                        _ => false,
                    };
                prop_assert_eq!(verdict.is_ok(), valid, "{:?} -> {:?}", request, verdict);
            }
        }
    }
}
