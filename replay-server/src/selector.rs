//! Item selectors: uniform (dense array, O(1) insert/remove/sample), prioritized (sum
//! tree over ring slots, O(log n)), FIFO and LIFO (ordered set of keys). Keys are global
//! step ids; a ring slot is `key % slots`.

use std::collections::BTreeSet;

use crate::config::SelectorKind;

/// SplitMix64: small, fast, and its whole state is one u64 (checkpointed).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (n > 0).
    pub fn below(&mut self, n: u64) -> u64 {
        ((u128::from(self.next_u64()) * u128::from(n)) >> 64) as u64
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

const NO_POS: u32 = u32::MAX;

/// A sum tree over `leaves` slots (a power of two at least the slot count).
#[derive(Debug, Clone)]
pub struct SumTree {
    leaves: usize,
    nodes: Vec<f64>,
}

impl SumTree {
    /// A tree of `slots` zero leaves.
    pub fn new(slots: usize) -> Self {
        let leaves = slots.max(1).next_power_of_two();
        SumTree {
            leaves,
            nodes: vec![0.0; 2 * leaves],
        }
    }

    /// Sum of every leaf.
    pub fn total(&self) -> f64 {
        self.nodes[1]
    }

    /// The value of a leaf.
    pub fn get(&self, slot: usize) -> f64 {
        self.nodes[self.leaves + slot]
    }

    /// Sets a leaf and recomputes its ancestors (sums of children, so no drift builds up).
    pub fn set(&mut self, slot: usize, value: f64) {
        let mut node = self.leaves + slot;
        self.nodes[node] = value;
        while node > 1 {
            node /= 2;
            self.nodes[node] = self.nodes[2 * node] + self.nodes[2 * node + 1];
        }
    }

    /// The leaf where the prefix sum passes `mass` (0 ≤ mass < total); never a zero leaf.
    pub fn find(&self, mut mass: f64) -> usize {
        let mut node = 1;
        while node < self.leaves {
            let left = self.nodes[2 * node];
            if mass < left || self.nodes[2 * node + 1] <= 0.0 {
                node *= 2;
            } else {
                mass -= left;
                node = 2 * node + 1;
            }
        }
        node - self.leaves
    }
}

/// The items of a table and how the next one is chosen.
#[derive(Debug, Clone)]
pub enum Selector {
    /// Dense array of keys; `positions[slot]` is the key's index in it.
    Uniform {
        /// The held items' keys, in no order.
        keys: Vec<u64>,
        /// Per ring slot, the index of its item's key in `keys` (`u32::MAX` for none).
        positions: Vec<u32>,
    },
    /// Sum tree of `priority^α` by slot; `max_priority` is given to new items.
    Prioritized {
        /// `priority^α` per ring slot (0 where the slot holds no item).
        tree: SumTree,
        /// Items held.
        count: u64,
        /// The largest priority seen, given to items inserted without one.
        max_priority: f64,
    },
    /// Ordered keys, oldest first.
    Fifo(BTreeSet<u64>),
    /// Ordered keys, newest first.
    Lifo(BTreeSet<u64>),
}

impl Selector {
    /// An empty selector over `slots` ring slots.
    pub fn new(kind: SelectorKind, slots: usize) -> Self {
        match kind {
            SelectorKind::Uniform => Selector::Uniform {
                keys: Vec::with_capacity(slots),
                positions: vec![NO_POS; slots],
            },
            SelectorKind::Prioritized => Selector::Prioritized {
                tree: SumTree::new(slots),
                count: 0,
                max_priority: 1.0,
            },
            SelectorKind::Fifo => Selector::Fifo(BTreeSet::new()),
            SelectorKind::Lifo => Selector::Lifo(BTreeSet::new()),
        }
    }

    /// Items held.
    pub fn len(&self) -> u64 {
        match self {
            Selector::Uniform { keys, .. } => keys.len() as u64,
            Selector::Prioritized { count, .. } => *count,
            Selector::Fifo(set) | Selector::Lifo(set) => set.len() as u64,
        }
    }

    /// True when no item is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Adds an item (not already held) at its slot; `priority` is the stored value
    /// (already raised to α) or None for the default (the largest seen).
    pub fn insert(&mut self, key: u64, slot: usize, priority: Option<f64>) {
        match self {
            Selector::Uniform { keys, positions } => {
                positions[slot] = keys.len() as u32;
                keys.push(key);
            }
            Selector::Prioritized {
                tree,
                count,
                max_priority,
            } => {
                let value = priority.unwrap_or(*max_priority);
                *max_priority = max_priority.max(value);
                tree.set(slot, value.max(f64::MIN_POSITIVE));
                *count += 1;
            }
            Selector::Fifo(set) | Selector::Lifo(set) => {
                set.insert(key);
            }
        }
    }

    /// Removes an item held at its slot.
    pub fn remove(&mut self, key: u64, slot: usize, slots: usize) {
        match self {
            Selector::Uniform { keys, positions } => {
                let pos = positions[slot];
                if pos == NO_POS {
                    return;
                }
                positions[slot] = NO_POS;
                let last = keys.len() - 1;
                keys.swap_remove(pos as usize);
                if (pos as usize) < last {
                    let moved = keys[pos as usize];
                    positions[(moved % slots as u64) as usize] = pos;
                }
            }
            Selector::Prioritized { tree, count, .. } => {
                if tree.get(slot) > 0.0 {
                    tree.set(slot, 0.0);
                    *count -= 1;
                }
            }
            Selector::Fifo(set) | Selector::Lifo(set) => {
                set.remove(&key);
            }
        }
    }

    /// Sets the priority of a held item (value already raised to α).
    pub fn set_priority(&mut self, slot: usize, value: f64) {
        if let Selector::Prioritized {
            tree, max_priority, ..
        } = self
            && tree.get(slot) > 0.0
        {
            *max_priority = max_priority.max(value);
            tree.set(slot, value.max(f64::MIN_POSITIVE));
        }
    }

    /// The stored priority of a slot (1 for selectors without priorities).
    pub fn priority(&self, slot: usize) -> f64 {
        match self {
            Selector::Prioritized { tree, .. } => tree.get(slot),
            _ => 1.0,
        }
    }

    /// The selection probability of a held slot (for importance weights).
    pub fn probability(&self, slot: usize) -> f64 {
        match self {
            Selector::Prioritized { tree, .. } => tree.get(slot) / tree.total(),
            _ => 1.0 / self.len().max(1) as f64,
        }
    }

    /// Picks the key for batch position `index` (`attempt` counts earlier refusals of
    /// this position, so FIFO/LIFO move on to the next candidate); None when empty.
    pub fn pick(
        &self,
        rng: &mut SplitMix64,
        index: usize,
        attempt: usize,
        slots: usize,
        base: u64,
    ) -> Option<u64> {
        match self {
            Selector::Uniform { keys, .. } => {
                if keys.is_empty() {
                    None
                } else {
                    Some(keys[rng.below(keys.len() as u64) as usize])
                }
            }
            Selector::Prioritized { tree, count, .. } => {
                if *count == 0 {
                    return None;
                }
                let slot = tree.find(rng.unit() * tree.total()) as u64;
                // Slot back to key: the held key of a slot is the one in [base, base + slots).
                let offset = (slot + slots as u64 - base % slots as u64) % slots as u64;
                Some(base + offset)
            }
            Selector::Fifo(set) => {
                let len = set.len();
                if len == 0 {
                    None
                } else {
                    set.iter().nth((index + attempt) % len).copied()
                }
            }
            Selector::Lifo(set) => {
                let len = set.len();
                if len == 0 {
                    None
                } else {
                    set.iter().rev().nth((index + attempt) % len).copied()
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sum_tree_samples_in_proportion() {
        let mut tree = SumTree::new(5);
        tree.set(0, 1.0);
        tree.set(3, 3.0);
        assert_eq!(tree.total(), 4.0);
        let mut rng = SplitMix64(7);
        let mut hits = [0u32; 5];
        for _ in 0..40_000 {
            hits[tree.find(rng.unit() * tree.total())] += 1;
        }
        assert_eq!(
            hits[1] + hits[2] + hits[4],
            0,
            "zero leaves are never picked: {hits:?}"
        );
        let ratio = f64::from(hits[3]) / f64::from(hits[0]);
        assert!((ratio - 3.0).abs() < 0.2, "ratio {ratio}");
        tree.set(3, 0.0);
        assert_eq!(tree.find(0.999), 0);
    }

    #[test]
    fn uniform_insert_remove_keeps_positions() {
        let slots = 8;
        let mut selector = Selector::new(SelectorKind::Uniform, slots);
        for key in 10..16u64 {
            selector.insert(key, (key % 8) as usize, None);
        }
        selector.remove(11, 3, slots);
        selector.remove(15, 7, slots);
        selector.remove(11, 3, slots);
        assert_eq!(selector.len(), 4);
        let mut rng = SplitMix64(1);
        let mut seen = BTreeSet::new();
        for _ in 0..200 {
            seen.insert(selector.pick(&mut rng, 0, 0, slots, 10).unwrap());
        }
        assert_eq!(seen.into_iter().collect::<Vec<_>>(), vec![10, 12, 13, 14]);
    }

    #[test]
    fn prioritized_maps_slots_back_to_keys_across_the_wrap() {
        let slots = 4;
        let mut selector = Selector::new(SelectorKind::Prioritized, slots);
        // Keys 6..10 occupy slots 2,3,0,1; base (oldest held) is 6.
        for key in 6..10u64 {
            selector.insert(
                key,
                (key % 4) as usize,
                Some(if key == 8 { 100.0 } else { 1e-9 }),
            );
        }
        let mut rng = SplitMix64(3);
        let picks: Vec<u64> = (0..50)
            .map(|_| selector.pick(&mut rng, 0, 0, slots, 6).unwrap())
            .collect();
        assert!(picks.iter().filter(|&&k| k == 8).count() >= 49, "{picks:?}");
    }

    #[test]
    fn fifo_and_lifo_order() {
        let mut fifo = Selector::new(SelectorKind::Fifo, 8);
        let mut lifo = Selector::new(SelectorKind::Lifo, 8);
        for key in [5u64, 3, 9] {
            fifo.insert(key, 0, None);
            lifo.insert(key, 0, None);
        }
        let mut rng = SplitMix64(0);
        assert_eq!(fifo.pick(&mut rng, 0, 0, 8, 0), Some(3));
        assert_eq!(fifo.pick(&mut rng, 1, 0, 8, 0), Some(5));
        assert_eq!(lifo.pick(&mut rng, 0, 0, 8, 0), Some(9));
        assert_eq!(lifo.pick(&mut rng, 0, 1, 8, 0), Some(5));
    }
}
