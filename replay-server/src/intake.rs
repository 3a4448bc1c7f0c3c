//! The replay server's intake queue: steps received from the `steps` subscriber but not
//! yet inserted, one FIFO per actor, taken round-robin across actors.
//!
//! Why: iceoryx2's `Subscriber::receive` always scans its publisher connections in the
//! same order and returns the first that has data. When the rate limiter admits fewer
//! steps than arrive, taking whatever `receive` gives first starves every actor but the
//! first (a 10-minute soak measured 196 episodes for `actor-0` against 18 for `actor-1`).
//! The server instead keeps receiving into this queue — a connection whose borrow limit
//! is reached is skipped by `receive`, so every actor with data gets steps in — and
//! inserts from the actors in turn. Per actor the order stays the order of arrival, which
//! the table's episode tracking needs. The queue holds borrowed samples (no copy); it is
//! bounded by the subscriber's borrow limit per connection and by `capacity`.

use std::collections::{BTreeMap, VecDeque};

/// Steps waiting for insertion, per actor, handed out round-robin.
#[derive(Debug)]
pub struct Intake<S> {
    queues: BTreeMap<u32, VecDeque<S>>,
    /// The actor whose turn is next (the first actor at or after it with a step goes).
    turn: u32,
    len: usize,
    capacity: usize,
}

impl<S> Intake<S> {
    /// An empty intake that holds at most `capacity` steps (at least one).
    pub fn new(capacity: usize) -> Self {
        Self {
            queues: BTreeMap::new(),
            turn: 0,
            len: 0,
            capacity: capacity.max(1),
        }
    }

    /// Steps held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether no step is held.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Whether another step may be received into the intake.
    pub fn has_room(&self) -> bool {
        self.len < self.capacity
    }

    /// Whether a step of `actor` waits here.
    pub fn holds(&self, actor: u32) -> bool {
        self.queues
            .get(&actor)
            .is_some_and(|queue| !queue.is_empty())
    }

    /// Appends a step of `actor` (after the ones of that actor already held).
    pub fn push(&mut self, actor: u32, step: S) {
        self.queues.entry(actor).or_default().push_back(step);
        self.len += 1;
    }

    /// Takes the oldest step of the actor whose turn it is; the turn passes to the next
    /// actor. `None` when empty.
    pub fn pop(&mut self) -> Option<(u32, S)> {
        let actor = self
            .queues
            .range(self.turn..)
            .chain(self.queues.range(..self.turn))
            .find(|(_, queue)| !queue.is_empty())
            .map(|(actor, _)| *actor)?;
        let queue = self.queues.get_mut(&actor)?;
        let step = queue.pop_front()?;
        if queue.is_empty() {
            self.queues.remove(&actor);
        }
        self.len -= 1;
        self.turn = actor.wrapping_add(1);
        Some((actor, step))
    }

    /// Puts back a step just taken by [`Intake::pop`] that could not be inserted yet: it
    /// goes first again, and the turn stays with its actor.
    pub fn unpop(&mut self, actor: u32, step: S) {
        self.queues.entry(actor).or_default().push_front(step);
        self.len += 1;
        self.turn = actor;
    }
}

/// Which step publisher speaks for each actor index: the newest one seen. A restarted
/// actor gets a new publisher under the same index while steps of its killed predecessor
/// may still be queued on the old one; `receive` hands out the two connections in any
/// interleaving, so once the new publisher's first step (an episode's FIRST) has come,
/// every later step of the old one would split episodes apart; and once the liveness
/// check has closed a dead actor's episodes, its queued steps belong to no episode. Those
/// are stale: dropped and counted (`replay/dropped_stale`), never inserted.
#[derive(Debug)]
pub struct Incarnations<P> {
    current: BTreeMap<u32, P>,
    retired: std::collections::HashSet<P>,
}

impl<P: Copy + Eq + std::hash::Hash> Default for Incarnations<P> {
    fn default() -> Self {
        Self {
            current: BTreeMap::new(),
            retired: std::collections::HashSet::new(),
        }
    }
}

impl<P: Copy + Eq + std::hash::Hash> Incarnations<P> {
    /// Whether a step of `actor` from `publisher` may be inserted: yes from the actor's
    /// current publisher or a new one (which replaces it), no from a replaced one.
    pub fn admit(&mut self, actor: u32, publisher: P) -> bool {
        if self.retired.contains(&publisher) {
            return false;
        }
        if let Some(previous) = self.current.insert(actor, publisher)
            && previous != publisher
        {
            self.retired.insert(previous);
        }
        true
    }

    /// The actor is gone (its node died and its open episodes were closed): whatever its
    /// publisher still has queued is stale.
    pub fn retire(&mut self, actor: u32) {
        if let Some(publisher) = self.current.remove(&actor) {
            self.retired.insert(publisher);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actors_take_turns_and_each_keeps_its_order() {
        let mut intake = Intake::new(64);
        for i in 0..4 {
            intake.push(0, (0, i));
        }
        intake.push(1, (1, 0));
        intake.push(1, (1, 1));
        intake.push(3, (3, 0));
        let order: Vec<(u32, u32)> = std::iter::from_fn(|| intake.pop().map(|(_, s)| s)).collect();
        assert_eq!(
            order,
            vec![(0, 0), (1, 0), (3, 0), (0, 1), (1, 1), (0, 2), (0, 3)]
        );
        assert!(intake.is_empty());
    }

    #[test]
    fn a_step_put_back_goes_first_and_keeps_the_turn() {
        let mut intake = Intake::new(8);
        intake.push(0, "a0");
        intake.push(0, "a1");
        intake.push(1, "b0");
        let (actor, step) = intake.pop().unwrap();
        assert_eq!((actor, step), (0, "a0"));
        intake.unpop(actor, step);
        assert_eq!(intake.len(), 3);
        assert_eq!(intake.pop(), Some((0, "a0")));
        assert_eq!(intake.pop(), Some((1, "b0")));
        assert_eq!(intake.pop(), Some((0, "a1")));
        assert_eq!(intake.pop(), None);
    }

    #[test]
    fn a_limited_intake_serves_every_actor_equally() {
        // Actor 0 always has more queued than actor 1 (as when `receive` favours it), yet
        // over admitted steps both get the same share.
        let mut intake = Intake::new(8);
        let mut served = [0u32; 2];
        for _ in 0..1000 {
            while intake.has_room() {
                let counts = [0u32, 1].map(|a| intake.queues.get(&a).map_or(0, VecDeque::len));
                let actor = if counts[0] < 6 { 0 } else { 1 };
                intake.push(actor, ());
            }
            let (actor, ()) = intake.pop().unwrap();
            served[actor as usize] += 1;
        }
        assert!(served[0].abs_diff(served[1]) <= 1, "{served:?}");
    }

    #[test]
    fn capacity_bounds_room() {
        let mut intake = Intake::new(2);
        assert!(intake.has_room());
        intake.push(5, 1);
        intake.push(5, 2);
        assert!(!intake.has_room());
        intake.pop();
        assert!(intake.has_room());
        assert_eq!(Intake::<u8>::new(0).capacity, 1);
    }

    #[test]
    fn a_replaced_publisher_s_late_steps_are_stale() {
        let mut who = Incarnations::default();
        assert!(who.admit(0, 'a') && who.admit(0, 'a') && who.admit(1, 'x'));
        // actor 0 restarted: its new publisher b replaces a.
        assert!(who.admit(0, 'b'));
        assert!(
            !who.admit(0, 'a'),
            "a's queued steps after b's first are stale"
        );
        assert!(who.admit(0, 'b') && who.admit(1, 'x'));
        // and again.
        assert!(who.admit(0, 'c') && !who.admit(0, 'b') && !who.admit(0, 'a'));
        // actor 1 died (its episodes closed): its queued steps are stale, its restart's not.
        who.retire(1);
        assert!(!who.admit(1, 'x') && who.admit(1, 'y'));
    }
}
