//! A brute-force reference model of the replay table and a random stream generator of
#![allow(clippy::unwrap_used, clippy::expect_used)]
//! interleaved episodes from several actors (terminals, truncations, restarts, dead
//! actors, gaps), shared by the property and checkpoint tests.

#![allow(dead_code)]

use std::collections::{BTreeSet, HashMap};

use mmrl_replay::selector::SplitMix64;
use mmrl_replay::{InsertError, Reason, Table};
use mmrl_shared::batch::BatchView;
use mmrl_shared::validate::Rejection;
use mmrl_shared::wire::{EnvSpec, EnvSpecParams, SCHEMA_VERSION, StepHeader, step_flags};

/// A small spec: 1×3×3 frames (payload padding after the frame), 3 proprio, 2 state, 2 actions.
pub fn spec(frame_stack: u32) -> EnvSpec {
    EnvSpec::new(&EnvSpecParams {
        task: "test/reference",
        image: (1, 3, 3),
        proprio_size: 3,
        state_size: 2,
        action_low: &[-1.0, -1.0],
        action_high: &[1.0, 1.0],
        frame_stack,
    })
    .unwrap()
}

/// One stored step as the reference sees it.
#[derive(Debug, Clone)]
pub struct RefStep {
    pub flags: u8,
    pub reward: f32,
    pub discount: f32,
    pub frame: Vec<u8>,
    pub proprio: Vec<f32>,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    /// Index of its episode in `episodes`.
    pub episode: usize,
    /// Position in the episode.
    pub pos: usize,
}

#[derive(Debug, Clone)]
pub struct RefEpisode {
    pub ids: Vec<u64>,
    pub closed: bool,
}

/// Everything inserted, kept forever; presence is recomputed from the capacity.
#[derive(Debug, Clone, Default)]
pub struct Reference {
    pub steps: Vec<RefStep>,
    pub episodes: Vec<RefEpisode>,
    pub open: HashMap<(u32, u32), usize>,
    pub capacity: u64,
    pub n_step: usize,
    pub frame_stack: usize,
}

impl Reference {
    pub fn new(capacity: u64, n_step: usize, frame_stack: usize) -> Self {
        Reference {
            capacity,
            n_step,
            frame_stack,
            ..Default::default()
        }
    }

    pub fn next_id(&self) -> u64 {
        self.steps.len() as u64
    }

    pub fn present(&self, id: u64) -> bool {
        id < self.next_id() && id + self.capacity >= self.next_id()
    }

    fn truncate(&mut self, episode: usize) {
        let ep = &mut self.episodes[episode];
        ep.closed = true;
        if let Some(&last) = ep.ids.last() {
            self.steps[last as usize].flags |= step_flags::TRUNCATED;
        }
    }

    pub fn close_actor(&mut self, actor: u32) {
        let keys: Vec<_> = self.open.keys().filter(|k| k.0 == actor).copied().collect();
        for key in keys {
            let episode = self.open.remove(&key).unwrap();
            self.truncate(episode);
        }
    }

    /// A gap was refused: the open episode was closed as truncated.
    pub fn gap(&mut self, key: (u32, u32)) {
        if let Some(episode) = self.open.remove(&key) {
            self.truncate(episode);
        }
    }

    pub fn push(&mut self, key: (u32, u32), mut step: RefStep) -> u64 {
        let id = self.next_id();
        if step.flags & step_flags::FIRST != 0 {
            if let Some(episode) = self.open.remove(&key) {
                self.truncate(episode);
            }
            self.episodes.push(RefEpisode {
                ids: Vec::new(),
                closed: false,
            });
            self.open.insert(key, self.episodes.len() - 1);
        }
        let episode = self.open[&key];
        step.episode = episode;
        step.pos = self.episodes[episode].ids.len();
        self.episodes[episode].ids.push(id);
        if step.flags & (step_flags::TERMINAL | step_flags::TRUNCATED) != 0 {
            self.episodes[episode].closed = true;
            self.open.remove(&key);
        }
        self.steps.push(step);
        id
    }

    /// Whether step `id` is an item now.
    pub fn is_item(&self, id: u64) -> bool {
        if !self.present(id) {
            return false;
        }
        let step = &self.steps[id as usize];
        let ep = &self.episodes[step.episode];
        let len = ep.ids.len();
        let ready = if ep.closed {
            step.pos + 1 < len
        } else {
            step.pos + self.n_step < len
        };
        let first = step.pos.saturating_sub(self.frame_stack - 1);
        ready && ep.ids[first..=step.pos].iter().all(|&i| self.present(i))
    }

    pub fn items(&self) -> Vec<u64> {
        (0..self.next_id()).filter(|&id| self.is_item(id)).collect()
    }

    /// Frame stack ending at `id`, oldest first, repeating the episode's first frame.
    pub fn stack(&self, id: u64) -> Vec<u8> {
        let step = &self.steps[id as usize];
        let ep = &self.episodes[step.episode];
        let mut out = Vec::new();
        for back in (0..self.frame_stack).rev() {
            let pos = step.pos.saturating_sub(back);
            out.extend_from_slice(&self.steps[ep.ids[pos] as usize].frame);
        }
        out
    }

    /// (reward, discount, action id, next id) of the transition at `id`.
    pub fn transition(&self, id: u64, n: usize, gamma: f32) -> (f32, f32, u64, u64) {
        let step = &self.steps[id as usize];
        let ep = &self.episodes[step.episode];
        let m = n.min(ep.ids.len() - 1 - step.pos);
        let mut reward = 0.0f32;
        for k in 1..=m {
            let mut weight = 1.0f32;
            for j in 1..k {
                weight *= gamma * self.steps[ep.ids[step.pos + j] as usize].discount;
            }
            reward += weight * self.steps[ep.ids[step.pos + k] as usize].reward;
        }
        let mut discount = 1.0f32;
        for j in 1..=m {
            discount *= gamma * self.steps[ep.ids[step.pos + j] as usize].discount;
        }
        (reward, discount, ep.ids[step.pos + 1], ep.ids[step.pos + m])
    }

    /// Ids of the sequence of `len` starting at `id`, if the episode has them.
    pub fn sequence(&self, id: u64, len: usize) -> Option<Vec<u64>> {
        let step = &self.steps[id as usize];
        let ep = &self.episodes[step.episode];
        (step.pos + len <= ep.ids.len()).then(|| ep.ids[step.pos..step.pos + len].to_vec())
    }
}

/// Per (actor, slot) generator state.
#[derive(Debug, Clone, Copy, Default)]
struct Stream {
    open: bool,
    episode: u64,
    next_index: u32,
}

/// Drives a table and a reference with the same random stream.
#[derive(Clone)]
pub struct Driver {
    /// Only steps (no dead actors or gaps): the state after k inserts is then defined.
    pub steps_only: bool,
    pub rng: SplitMix64,
    pub actors: u32,
    pub slots: u32,
    streams: HashMap<(u32, u32), Stream>,
    pub reference: Reference,
    pub spec: EnvSpec,
}

impl Driver {
    pub fn new(seed: u64, actors: u32, slots: u32, reference: Reference, spec: EnvSpec) -> Self {
        Driver {
            steps_only: false,
            rng: SplitMix64(seed),
            actors,
            slots,
            streams: HashMap::new(),
            reference,
            spec,
        }
    }

    fn f(&mut self) -> f32 {
        (self.rng.below(2001) as f32 - 1000.0) / 1000.0
    }

    /// Builds one random step for a stream; returns (header, payload, reference step).
    fn make_step(&mut self, key: (u32, u32)) -> (StepHeader, Vec<u8>, RefStep) {
        let mut stream = self.streams.get(&key).copied().unwrap_or_default();
        let mut flags = 0u8;
        let restart = stream.open && self.rng.below(100) < 3;
        if !stream.open || restart {
            flags |= step_flags::FIRST;
            stream.episode += 1;
            stream.next_index = 0;
            stream.open = true;
        } else {
            match self.rng.below(100) {
                0..=7 => flags |= step_flags::TERMINAL,
                8..=15 => flags |= step_flags::TRUNCATED,
                _ => {}
            }
        }
        let first = flags & step_flags::FIRST != 0;
        let terminal = flags & step_flags::TERMINAL != 0;
        let reward = if first {
            0.0
        } else {
            (self.rng.below(9) as f32 - 4.0) * 0.25
        };
        let discount = if terminal {
            0.0
        } else if first {
            1.0
        } else {
            [1.0, 1.0, 0.9, 0.5][self.rng.below(4) as usize]
        };
        let layout = self.spec.step_layout();
        let frame: Vec<u8> = (0..layout.frame_len)
            .map(|_| self.rng.next_u64() as u8)
            .collect();
        let proprio: Vec<f32> = (0..layout.proprio_len).map(|_| self.f()).collect();
        let state: Vec<f32> = (0..layout.state_len).map(|_| self.f()).collect();
        let action: Vec<f32> = if first {
            vec![0.0; layout.action_len]
        } else {
            (0..layout.action_len).map(|_| self.f()).collect()
        };
        let mut payload = vec![0u8; layout.total];
        layout
            .write(&mut payload, &frame, &proprio, &state, &action)
            .unwrap();
        let header = StepHeader {
            schema_version: SCHEMA_VERSION,
            actor: key.0,
            env_slot: key.1,
            step_index: stream.next_index,
            episode: stream.episode,
            policy_version: 0,
            layout_hash: self.spec.layout_hash,
            reward,
            discount,
            flags,
            reserved: [0; 7],
        };
        stream.next_index += 1;
        if flags & (step_flags::TERMINAL | step_flags::TRUNCATED) != 0 {
            stream.open = false;
        }
        self.streams.insert(key, stream);
        let step = RefStep {
            flags,
            reward,
            discount,
            frame,
            proprio,
            state,
            action,
            episode: 0,
            pos: 0,
        };
        (header, payload, step)
    }

    fn random_key(&mut self) -> (u32, u32) {
        (
            self.rng.below(u64::from(self.actors)) as u32,
            self.rng.below(u64::from(self.slots)) as u32,
        )
    }

    /// One random event: mostly a step, sometimes a dead actor or a gap. Returns the id
    /// of a stored step.
    pub fn event(&mut self, table: &Table) -> Option<u64> {
        let roll = if self.steps_only {
            100
        } else {
            self.rng.below(100)
        };
        if roll < 2 {
            let actor = self.rng.below(u64::from(self.actors)) as u32;
            table.close_actor(actor);
            self.reference.close_actor(actor);
            for (key, stream) in self.streams.iter_mut() {
                if key.0 == actor {
                    stream.open = false;
                }
            }
            return None;
        }
        let key = self.random_key();
        if roll < 4 && self.streams.get(&key).is_some_and(|s| s.open) {
            // A lost step: the next index is skipped; the table refuses it and truncates.
            let (mut header, payload, _) = self.make_step(key);
            header.step_index += 1;
            header.flags = 0;
            header.discount = header.discount.max(0.5);
            let err = table.insert(&header, &payload).unwrap_err();
            assert!(
                matches!(
                    err,
                    InsertError::Rejected {
                        reason: Reason::Invalid(Rejection::EpisodeOrder { .. }),
                        ..
                    }
                ),
                "{err}"
            );
            self.reference.gap(key);
            if let Some(stream) = self.streams.get_mut(&key) {
                stream.open = false;
            }
            return None;
        }
        let (header, payload, step) = self.make_step(key);
        let id = table.insert(&header, &payload).unwrap();
        let expected = self.reference.push(key, step);
        assert_eq!(id, expected, "ids follow insert order");
        Some(id)
    }
}

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() <= 1e-5 * (1.0 + a.abs().max(b.abs()))
}

/// Checks every row of a transitions batch against the reference.
pub fn check_transitions(reference: &Reference, view: &BatchView<'_>, n: usize, gamma: f32) {
    let keys = view.u64s("key").unwrap();
    let rewards = view.f32s("reward").unwrap();
    let discounts = view.f32s("discount").unwrap();
    let obs = view.u8s("obs").unwrap();
    let next_obs = view.u8s("next_obs").unwrap();
    let proprio = view.f32s("proprio").unwrap();
    let state = view.f32s("state").unwrap();
    let action = view.f32s("action").unwrap();
    let next_proprio = view.f32s("next_proprio").unwrap();
    let next_state = view.f32s("next_state").unwrap();
    let items: BTreeSet<u64> = reference.items().into_iter().collect();
    let stack_bytes = obs.len() / keys.len();
    let (p, x, a) = (
        proprio.len() / keys.len(),
        state.len() / keys.len(),
        action.len() / keys.len(),
    );
    for (row, &key) in keys.iter().enumerate() {
        assert!(
            items.contains(&key),
            "row {row}: key {key} is not an item; items {items:?}"
        );
        let (reward, discount, action_id, next_id) = reference.transition(key, n, gamma);
        assert!(
            close(rewards[row], reward),
            "key {key} n {n}: reward {} != {reward}",
            rewards[row]
        );
        assert!(
            close(discounts[row], discount),
            "key {key}: discount {} != {discount}",
            discounts[row]
        );
        assert_eq!(
            &obs[row * stack_bytes..(row + 1) * stack_bytes],
            &reference.stack(key)[..],
            "obs of {key}"
        );
        assert_eq!(
            &next_obs[row * stack_bytes..(row + 1) * stack_bytes],
            &reference.stack(next_id)[..],
            "next_obs of {key} (next {next_id})"
        );
        let s = &reference.steps[key as usize];
        let ns = &reference.steps[next_id as usize];
        assert_eq!(&proprio[row * p..(row + 1) * p], &s.proprio[..]);
        assert_eq!(&state[row * x..(row + 1) * x], &s.state[..]);
        assert_eq!(
            &action[row * a..(row + 1) * a],
            &reference.steps[action_id as usize].action[..]
        );
        assert_eq!(&next_proprio[row * p..(row + 1) * p], &ns.proprio[..]);
        assert_eq!(&next_state[row * x..(row + 1) * x], &ns.state[..]);
    }
}

/// Checks every row of a sequences batch against the reference.
pub fn check_sequences(reference: &Reference, view: &BatchView<'_>, len: usize) {
    let keys = view.u64s("key").unwrap();
    let frames = view.u8s("frames").unwrap();
    let proprio = view.f32s("proprio").unwrap();
    let action = view.f32s("action").unwrap();
    let state = view.f32s("state").unwrap();
    let rewards = view.f32s("reward").unwrap();
    let discounts = view.f32s("discount").unwrap();
    let first = view.u8s("first").unwrap();
    let terminal = view.u8s("terminal").unwrap();
    let rows = keys.len();
    let f = frames.len() / rows / len;
    let (p, x, a) = (
        proprio.len() / rows / len,
        state.len() / rows / len,
        action.len() / rows / len,
    );
    for (row, &key) in keys.iter().enumerate() {
        assert!(reference.is_item(key), "sequence key {key} is not an item");
        let ids = reference
            .sequence(key, len)
            .unwrap_or_else(|| panic!("no {len} steps from {key}"));
        for (t, &id) in ids.iter().enumerate() {
            let at = row * len + t;
            let s = &reference.steps[id as usize];
            assert_eq!(
                &frames[at * f..(at + 1) * f],
                &s.frame[..],
                "frame {t} of sequence {key}"
            );
            assert_eq!(&proprio[at * p..(at + 1) * p], &s.proprio[..]);
            assert_eq!(&state[at * x..(at + 1) * x], &s.state[..]);
            assert_eq!(&action[at * a..(at + 1) * a], &s.action[..]);
            assert_eq!(rewards[at], s.reward);
            assert_eq!(discounts[at], s.discount);
            assert_eq!(first[at], u8::from(s.flags & step_flags::FIRST != 0));
            assert_eq!(terminal[at], u8::from(s.flags & step_flags::TERMINAL != 0));
        }
    }
}
