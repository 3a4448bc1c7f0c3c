//! Steps that survive the link: a host's step messages are numbered, held until the hub
//! acknowledges them, and sent again when the hub did not get them; the hub passes each
//! one on once, in order.
//!
//! Zenoh's `Reliable` delivery holds only while one transport link lives: the messages in
//! flight when a link is re-established (a partition, a TLS session the peer resets) are
//! gone, and a host's first messages can go out before the hub's subscription reaches it.
//! `zenoh-ext`'s advanced publisher repairs some of this from a cache, but that API is
//! unstable and its cache overwrites what it holds instead of holding the sender back. So
//! the bridge numbers its messages itself, go-back-N:
//!
//! - The host ([`Outbox`]) gives each message the next sequence number of its incarnation
//!   (`tag`, new at every start of the host's bridge) and holds it until the hub's
//!   [`Ack`] says it arrived. It holds at most `capacity_bytes` in `capacity_messages`; once full it takes no
//!   more steps, so they wait in the host's bounded iceoryx2 queues and the actors block:
//!   memory stays bounded. What it holds is sent again when the hub reports a gap, when
//!   the link comes back, or after [`RESEND_AFTER`] without progress (backing off).
//! - The hub ([`Inbox`], one per host) passes on only the message it expects next, drops
//!   a duplicate, and refuses a message past a gap (asking for the rest again). A new
//!   incarnation of a host, or any host seen first (a restarted hub), starts at the oldest
//!   message the host still holds, which every message carries ([`Envelope::oldest`]).
//!
//! The numbers travel in the Zenoh attachment of each message ([`Envelope`]), so that a
//! message sent again is the same bytes, never re-encoded.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

/// How long the host waits for an acknowledgement of progress before it sends again what
/// it holds (a message lost with a link the host did not see go has no later one to show
/// the gap) ...
pub const RESEND_AFTER: Duration = Duration::from_secs(3);
/// ... doubled by each such resend until the hub acknowledges progress, up to this, so
/// that a slow or stalled hub's queue gets few copies (it drops them, at the cost of the
/// bytes).
pub const RESEND_AFTER_MAX: Duration = Duration::from_secs(40);
/// Least time between two resends asked for by the hub's gap reports (every message in
/// flight behind a gap reports it).
pub const GAP_RESEND_INTERVAL: Duration = Duration::from_millis(200);

/// The sequence numbers of one message: the Zenoh attachment of a host's step message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Envelope {
    /// The host bridge's incarnation.
    pub tag: u64,
    /// This message's number.
    pub seq: u64,
    /// The oldest message the host still holds when it sends this one.
    pub oldest: u64,
    /// When the host first sent it, µs since the UNIX epoch on the host's clock (the hub's
    /// step latency; across machines it holds only as well as their clocks agree).
    pub sent_unix_us: u64,
}

/// Bytes of an encoded [`Envelope`].
pub const ENVELOPE_BYTES: usize = 32;

/// Now, µs since the UNIX epoch (0 on a clock before it).
pub fn unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

impl Envelope {
    /// Little-endian `tag`, `seq`, `oldest`, `sent_unix_us`.
    pub fn to_bytes(self) -> [u8; ENVELOPE_BYTES] {
        let mut out = [0u8; ENVELOPE_BYTES];
        out[..8].copy_from_slice(&self.tag.to_le_bytes());
        out[8..16].copy_from_slice(&self.seq.to_le_bytes());
        out[16..24].copy_from_slice(&self.oldest.to_le_bytes());
        out[24..].copy_from_slice(&self.sent_unix_us.to_le_bytes());
        out
    }

    /// Decodes [`Envelope::to_bytes`]; `None` for any other length or for `oldest > seq`.
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != ENVELOPE_BYTES {
            return None;
        }
        let word = |at: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[at..at + 8]);
            u64::from_le_bytes(b)
        };
        let envelope = Envelope {
            tag: word(0),
            seq: word(8),
            oldest: word(16),
            sent_unix_us: word(24),
        };
        (envelope.oldest <= envelope.seq).then_some(envelope)
    }
}

/// The hub's answer to a host: every message before `next` of incarnation `tag` arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ack {
    /// The host incarnation it answers.
    pub tag: u64,
    /// The next message the hub expects.
    pub next: u64,
    /// A message past `next` arrived and was refused: send again from `next`.
    pub gap: bool,
}

/// What the hub does with a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// The one expected next: pass it on.
    Deliver,
    /// Already passed on: drop it.
    Duplicate,
    /// One before it is missing: drop it and ask for the rest again.
    Gap,
}

/// The hub's side of one host's stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Inbox {
    /// The incarnation and next number expected, once a message was seen.
    expected: Option<(u64, u64)>,
    /// A message past the next expected was refused and the next has not come since.
    gap: bool,
}

impl Inbox {
    /// Judges one arriving message and advances past it when it is delivered.
    pub fn accept(&mut self, envelope: Envelope) -> Verdict {
        let next = match self.expected {
            Some((tag, next)) if tag == envelope.tag => next,
            // A host incarnation not seen yet: start at the oldest message it holds.
            _ => envelope.oldest,
        };
        let (verdict, next) = match envelope.seq.cmp(&next) {
            std::cmp::Ordering::Equal => (Verdict::Deliver, next + 1),
            std::cmp::Ordering::Less => (Verdict::Duplicate, next),
            std::cmp::Ordering::Greater => (Verdict::Gap, next),
        };
        match verdict {
            Verdict::Deliver => self.gap = false,
            Verdict::Gap => self.gap = true,
            Verdict::Duplicate => {}
        }
        self.expected = Some((envelope.tag, next));
        verdict
    }

    /// The acknowledgement to send now (`None` before the first message); it asks for a
    /// resend for as long as the gap is open.
    pub fn ack(&self) -> Option<Ack> {
        self.expected.map(|(tag, next)| Ack {
            tag,
            next,
            gap: self.gap,
        })
    }
}

/// One message the host holds.
#[derive(Debug, Clone)]
struct Held<M> {
    seq: u64,
    bytes: usize,
    sent_unix_us: u64,
    message: M,
}

/// The host's side: the messages sent and not yet acknowledged.
#[derive(Debug)]
pub struct Outbox<M> {
    tag: u64,
    next_seq: u64,
    held: VecDeque<Held<M>>,
    held_bytes: usize,
    capacity_bytes: usize,
    capacity_messages: usize,
    /// When the hub last acknowledged something new, or the held messages last went out.
    last_progress: Instant,
    last_gap_resend: Option<Instant>,
    /// Resends on a timeout since the last progress (each doubles the waits).
    timeout_resends: u32,
}

impl<M: Clone> Outbox<M> {
    /// An empty outbox of incarnation `tag` holding up to `capacity_bytes` in at most
    /// `capacity_messages` messages.
    pub fn new(tag: u64, capacity_bytes: usize, capacity_messages: usize, now: Instant) -> Self {
        Outbox {
            tag,
            next_seq: 0,
            held: VecDeque::new(),
            held_bytes: 0,
            capacity_bytes,
            capacity_messages,
            last_progress: now,
            last_gap_resend: None,
            timeout_resends: 0,
        }
    }

    /// Whether another message may be taken (the first always may, however large).
    pub fn has_room(&self) -> bool {
        self.held.is_empty()
            || (self.held_bytes < self.capacity_bytes && self.held.len() < self.capacity_messages)
    }

    /// Messages held.
    pub fn held(&self) -> usize {
        self.held.len()
    }

    /// The sequence number the next message pushed will get.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Whether the hub has acknowledged every message numbered below `seq`.
    pub fn acknowledged_below(&self, seq: u64) -> bool {
        self.held.front().is_none_or(|h| h.seq >= seq)
    }

    fn envelope(&self, seq: u64, sent_unix_us: u64) -> Envelope {
        Envelope {
            tag: self.tag,
            seq,
            oldest: self.held.front().map_or(seq, |h| h.seq),
            sent_unix_us,
        }
    }

    /// Holds `message` (`bytes` long, first sent at `sent_unix_us`) and returns the
    /// envelope to send it with.
    pub fn push(&mut self, message: M, bytes: usize, now: Instant, sent_unix_us: u64) -> Envelope {
        if self.held.is_empty() {
            self.last_progress = now;
        }
        let seq = self.next_seq;
        self.next_seq += 1;
        self.held.push_back(Held {
            seq,
            bytes,
            sent_unix_us,
            message,
        });
        self.held_bytes += bytes;
        self.envelope(seq, sent_unix_us)
    }

    /// Applies the hub's acknowledgement; true when the hub asks for a resend now (a gap,
    /// at most once per [`GAP_RESEND_INTERVAL`]). An answer to another incarnation is
    /// ignored.
    pub fn ack(&mut self, ack: Ack, now: Instant) -> bool {
        if ack.tag != self.tag {
            return false;
        }
        let before = self.held.len();
        while self.held.front().is_some_and(|h| h.seq < ack.next) {
            if let Some(done) = self.held.pop_front() {
                self.held_bytes -= done.bytes;
            }
        }
        if self.held.len() != before {
            self.last_progress = now;
            self.timeout_resends = 0;
        }
        let asks = ack.gap
            && !self.held.is_empty()
            && self
                .last_gap_resend
                .is_none_or(|at| now.duration_since(at) >= GAP_RESEND_INTERVAL);
        if asks {
            self.last_gap_resend = Some(now);
        }
        asks
    }

    /// Whether what is held is due to go again: no progress for [`RESEND_AFTER`], doubled
    /// for every such resend since the last progress (at most [`RESEND_AFTER_MAX`]).
    pub fn resend_due(&self, now: Instant) -> bool {
        let wait = RESEND_AFTER
            .saturating_mul(1 << self.timeout_resends.min(8))
            .min(RESEND_AFTER_MAX);
        !self.held.is_empty() && now.duration_since(self.last_progress) >= wait
    }

    /// Every held message, oldest first, with the envelope to send it again with.
    pub fn resend(&mut self, now: Instant) -> Vec<(Envelope, M)> {
        if self.resend_due(now) {
            self.timeout_resends += 1;
        }
        self.last_progress = now;
        self.held
            .iter()
            .map(|h| (self.envelope(h.seq, h.sent_unix_us), h.message.clone()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(tag: u64, seq: u64, oldest: u64) -> Envelope {
        Envelope {
            tag,
            seq,
            oldest,
            sent_unix_us: 0,
        }
    }

    #[test]
    fn envelopes_round_trip_and_malformed_ones_are_refused() {
        let e = Envelope {
            sent_unix_us: 1_766_000_000_000_000,
            ..env(7, 12, 10)
        };
        assert_eq!(Envelope::from_bytes(&e.to_bytes()), Some(e));
        assert_eq!(Envelope::from_bytes(&e.to_bytes()[..31]), None);
        assert_eq!(Envelope::from_bytes(&env(7, 3, 4).to_bytes()), None);
    }

    #[test]
    fn the_hub_delivers_each_message_once_in_order_and_reports_a_gap() {
        let mut inbox = Inbox::default();
        assert_eq!(inbox.ack(), None);
        assert_eq!(inbox.accept(env(1, 0, 0)), Verdict::Deliver);
        // Message 1 is lost on the link: 2 is refused and the ack asks for 1 again.
        assert_eq!(inbox.accept(env(1, 2, 0)), Verdict::Gap);
        assert_eq!(
            inbox.ack(),
            Some(Ack {
                tag: 1,
                next: 1,
                gap: true
            })
        );
        assert_eq!(inbox.accept(env(1, 1, 1)), Verdict::Deliver);
        assert_eq!(inbox.accept(env(1, 2, 1)), Verdict::Deliver);
        // A resend of what already arrived.
        assert_eq!(inbox.accept(env(1, 1, 1)), Verdict::Duplicate);
        assert_eq!(
            inbox.ack(),
            Some(Ack {
                tag: 1,
                next: 3,
                gap: false
            })
        );
    }

    #[test]
    fn a_new_host_incarnation_or_a_restarted_hub_starts_at_the_oldest_held() {
        let mut inbox = Inbox::default();
        // A hub that starts while the host holds 5..: message 6 arrives first.
        assert_eq!(inbox.accept(env(1, 6, 5)), Verdict::Gap);
        assert_eq!(inbox.accept(env(1, 5, 5)), Verdict::Deliver);
        assert_eq!(inbox.accept(env(1, 6, 5)), Verdict::Deliver);
        // The host's bridge restarts: its numbers start again.
        assert_eq!(inbox.accept(env(2, 0, 0)), Verdict::Deliver);
        assert_eq!(inbox.ack().map(|a| (a.tag, a.next)), Some((2, 1)));
    }

    #[test]
    fn the_host_holds_until_acknowledged_and_resends_from_the_oldest() {
        let t0 = Instant::now();
        let mut outbox: Outbox<&str> = Outbox::new(9, 100, 10, t0);
        assert!(outbox.has_room());
        assert_eq!(outbox.push("a", 60, t0, 0), env(9, 0, 0));
        assert_eq!(outbox.push("b", 60, t0, 0), env(9, 1, 0));
        // Full: no more steps taken until the hub answers.
        assert!(!outbox.has_room());
        // An answer to another incarnation changes nothing.
        assert!(!outbox.ack(
            Ack {
                tag: 8,
                next: 2,
                gap: false
            },
            t0
        ));
        assert_eq!(outbox.held(), 2);
        assert!(!outbox.resend_due(t0 + RESEND_AFTER / 2));
        assert!(outbox.resend_due(t0 + RESEND_AFTER));
        let again = outbox.resend(t0 + RESEND_AFTER);
        assert_eq!(again, vec![(env(9, 0, 0), "a"), (env(9, 1, 0), "b")]);
        assert!(!outbox.resend_due(t0 + RESEND_AFTER));
        let t1 = t0 + RESEND_AFTER;
        assert!(!outbox.ack(
            Ack {
                tag: 9,
                next: 1,
                gap: false
            },
            t1
        ));
        assert_eq!(outbox.held(), 1);
        assert!(outbox.has_room());
        // The next message names 1 as the oldest held.
        assert_eq!(outbox.push("c", 10, t1, 0), env(9, 2, 1));
        outbox.ack(
            Ack {
                tag: 9,
                next: 3,
                gap: false,
            },
            t1,
        );
        assert_eq!(outbox.held(), 0);
        assert!(!outbox.resend_due(t1 + RESEND_AFTER * 3));
    }

    #[test]
    fn a_slow_or_silent_hub_gets_copies_ever_more_rarely() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let stalled = Ack {
            tag: 3,
            next: 0,
            gap: false,
        };
        let mut outbox: Outbox<u8> = Outbox::new(3, 1 << 20, 8, t0);
        outbox.push(0, 1, t0, 0);
        outbox.push(1, 1, t0, 0);
        // The hub answers every 250 ms without progress (its queue holds the messages): a
        // copy after RESEND_AFTER, the next after twice that, and so on.
        let mut resends = Vec::new();
        for ms in (250..=40_000).step_by(250) {
            outbox.ack(stalled, at(ms));
            if outbox.resend_due(at(ms)) {
                resends.push(ms);
                outbox.resend(at(ms));
            }
        }
        assert_eq!(resends, vec![3_000, 9_000, 21_000]);
        // Progress resets the waits; a silent hub gets the same.
        outbox.ack(
            Ack {
                tag: 3,
                next: 1,
                gap: false,
            },
            at(40_000),
        );
        let mut silent = Vec::new();
        for ms in (40_250..=70_000).step_by(250) {
            if outbox.resend_due(at(ms)) {
                silent.push(ms - 40_000);
                outbox.resend(at(ms));
            }
        }
        assert_eq!(silent, vec![3_000, 9_000, 21_000]);
    }

    #[test]
    fn acknowledged_below_holds_once_every_earlier_message_is_acknowledged() {
        let now = Instant::now();
        let mut outbox: Outbox<u32> = Outbox::new(7, 1 << 20, 16, now);
        assert!(
            outbox.acknowledged_below(0),
            "an empty outbox holds nothing"
        );
        for m in 0..3 {
            outbox.push(m, 10, now, 0);
        }
        let boundary = outbox.next_seq();
        assert_eq!(boundary, 3);
        outbox.push(3, 10, now, 0);
        assert!(!outbox.acknowledged_below(boundary));
        outbox.ack(
            Ack {
                tag: 7,
                next: 2,
                gap: false,
            },
            now,
        );
        assert!(
            !outbox.acknowledged_below(boundary),
            "message 2 is still held"
        );
        outbox.ack(
            Ack {
                tag: 7,
                next: 3,
                gap: false,
            },
            now,
        );
        assert!(
            outbox.acknowledged_below(boundary),
            "only message 3, after it, is held"
        );
        assert!(!outbox.acknowledged_below(4));
    }

    #[test]
    fn the_host_holds_at_most_its_message_count_however_small_they_are() {
        let t0 = Instant::now();
        let mut outbox: Outbox<u8> = Outbox::new(1, 1 << 20, 2, t0);
        outbox.push(0, 1, t0, 0);
        assert!(outbox.has_room());
        outbox.push(1, 1, t0, 0);
        assert!(!outbox.has_room());
    }

    #[test]
    fn a_message_sent_again_keeps_its_first_send_time() {
        let t0 = Instant::now();
        let mut outbox: Outbox<u8> = Outbox::new(1, 1 << 20, 4, t0);
        assert_eq!(outbox.push(0, 1, t0, 5).sent_unix_us, 5);
        assert_eq!(outbox.resend(t0)[0].0.sent_unix_us, 5);
    }

    #[test]
    fn gap_reports_ask_for_a_resend_at_most_once_per_interval() {
        let t0 = Instant::now();
        let mut outbox: Outbox<u8> = Outbox::new(1, 1 << 20, 10, t0);
        for m in 0..4 {
            outbox.push(m, 1, t0, 0);
        }
        let gap = Ack {
            tag: 1,
            next: 1,
            gap: true,
        };
        assert!(outbox.ack(gap, t0));
        assert!(!outbox.ack(gap, t0 + GAP_RESEND_INTERVAL / 2));
        assert!(outbox.ack(gap, t0 + GAP_RESEND_INTERVAL));
        assert_eq!(outbox.held(), 3);
    }

    #[test]
    fn a_lossy_link_still_delivers_every_message_once_in_order() {
        // Host and hub over a link that drops every fifth message and every other ack; an
        // ack reaches the host at its next turn. (A lost last message has no later one to
        // show the gap: it goes again after RESEND_AFTER, backing off: 40 s of turns.)
        let t0 = Instant::now();
        let mut outbox: Outbox<u64> = Outbox::new(3, 1 << 20, 8, t0);
        let mut inbox = Inbox::default();
        let mut delivered = Vec::new();
        let mut in_flight_acks: Vec<Ack> = Vec::new();
        let (mut next_message, mut link_count, mut now) = (0u64, 0u64, t0);
        let mut link = |e: Envelope, m: u64, inbox: &mut Inbox, acks: &mut Vec<Ack>| {
            link_count += 1;
            if link_count % 5 == 0 {
                return None;
            }
            let verdict = inbox.accept(e);
            if link_count % 2 == 0 {
                acks.extend(inbox.ack());
            }
            (verdict == Verdict::Deliver).then_some(m)
        };
        for turn in 0..2000 {
            now += Duration::from_millis(20);
            // The hub's periodic acknowledgement.
            if turn % 13 == 0 {
                in_flight_acks.extend(inbox.ack());
            }
            let mut resend = outbox.resend_due(now);
            for ack in std::mem::take(&mut in_flight_acks) {
                resend |= outbox.ack(ack, now);
            }
            let mut sends = Vec::new();
            if resend {
                sends = outbox.resend(now);
            }
            while outbox.has_room() && next_message < 100 {
                sends.push((outbox.push(next_message, 1, now, 0), next_message));
                next_message += 1;
            }
            for (e, m) in sends {
                delivered.extend(link(e, m, &mut inbox, &mut in_flight_acks));
            }
        }
        assert_eq!(delivered, (0..100).collect::<Vec<_>>());
        assert_eq!(outbox.held(), 0);
    }
}
