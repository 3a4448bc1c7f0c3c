//! Sub-sequence batches for CoRAL's RSSM: [`SequenceBatch`] (B sub-sequences of L steps
//! of one episode each, in the replay's step convention: step t holds `o_t`, the action
//! `a_{t−1}` that led to it, the reward and discount received on arriving, FIRST and
//! TERMINAL flags), parsed from a replay `Sequences` response by [`parse_sequences`], which
//! checks every descriptor (name, dtype, shape, offset, bounds) before touching the bytes.
//! [`encode_sequences`] writes the same layout (tests, benchmarks).
//!
//! Also [`MovingTargetTask`], a small sequential task for the representation tests and the
//! benchmark: a square moves at constant speed and bounces off the walls of a 64×64 image;
//! the agent's hand (proprio) moves by its actions; the reward is a Gaussian of the
//! hand–target distance. The privileged state (target position and velocity) is only in
//! the images, and its velocity only in two or more of them.

use mmrl_shared::batch::BatchView;
use mmrl_shared::nets::{Modality, ObsDims};
use mmrl_shared::wire::{BatchHeader, array_names as names, dtype};
use tch::{Device, Kind, Tensor};

use crate::data::batch::{BatchError, EncodedArray, encode_arrays, take};

/// B sub-sequences of length L.
#[derive(Debug)]
pub struct SequenceBatch {
    /// u8 `[B, L, C, H, W]` single frames (no stacking).
    pub frames: Option<Tensor>,
    /// f32 `[B, L, P]`.
    pub proprio: Option<Tensor>,
    /// f32 `[B, L, X]` privileged state (read by probes, never by the agent).
    pub state: Option<Tensor>,
    /// f32 `[B, L, A]`: the action that led to each step (zeros on an episode's first).
    pub action: Tensor,
    /// f32 `[B, L]`: the reward received on arriving at each step.
    pub reward: Tensor,
    /// f32 `[B, L]`: the env discount received on arriving (0 at a terminal).
    pub discount: Tensor,
    /// f32 `[B, L]`: 1.0 at an episode's first step.
    pub first: Tensor,
    /// f32 `[B, L]`: 1.0 at a terminal step.
    pub terminal: Tensor,
}

impl SequenceBatch {
    /// Sub-sequences in the batch.
    pub fn batch_size(&self) -> i64 {
        self.action.size()[0]
    }

    /// Steps per sub-sequence.
    pub fn len(&self) -> i64 {
        self.action.size()[1]
    }

    /// True for an empty batch.
    pub fn is_empty(&self) -> bool {
        self.batch_size() == 0 || self.len() == 0
    }

    /// The batch on `device` (asynchronous from pinned memory to CUDA, see
    /// [`crate::data::batch::to_device_async`]).
    pub fn to_device(&self, device: Device) -> SequenceBatch {
        self.map(|t| crate::data::batch::to_device_async(t, device))
    }

    /// The batch in page-locked host memory ([`crate::data::batch::pin`]).
    pub fn pinned(&self) -> SequenceBatch {
        self.map(crate::data::batch::pin)
    }

    fn map(&self, f: impl Fn(&Tensor) -> Tensor) -> SequenceBatch {
        SequenceBatch {
            frames: self.frames.as_ref().map(&f),
            proprio: self.proprio.as_ref().map(&f),
            state: self.state.as_ref().map(&f),
            action: f(&self.action),
            reward: f(&self.reward),
            discount: f(&self.discount),
            first: f(&self.first),
            terminal: f(&self.terminal),
        }
    }

    /// Sub-sequences `start..start + count` (shares storage).
    pub fn rows(&self, start: i64, count: i64) -> SequenceBatch {
        let opt = |t: &Option<Tensor>| t.as_ref().map(|t| t.narrow(0, start, count));
        SequenceBatch {
            frames: opt(&self.frames),
            proprio: opt(&self.proprio),
            state: opt(&self.state),
            action: self.action.narrow(0, start, count),
            reward: self.reward.narrow(0, start, count),
            discount: self.discount.narrow(0, start, count),
            first: self.first.narrow(0, start, count),
            terminal: self.terminal.narrow(0, start, count),
        }
    }
}

/// What a learner expects of a sequences batch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SequenceSpec {
    /// Sub-sequences per batch.
    pub batch: usize,
    /// Steps per sub-sequence.
    pub len: usize,
    /// Sizes; `image` is one frame `(C, H, W)`.
    pub dims: ObsDims,
    /// Modalities that must be present (`state` too, for probes).
    pub modalities: Vec<Modality>,
    /// The run's `EnvSpec::layout_hash`.
    pub layout_hash: u64,
}

/// Parses a sequences batch response into CPU tensors, checking the header and every
/// array descriptor against `spec` (the same checks as [`crate::data::batch::parse_transitions`]).
pub fn parse_sequences(
    header: &BatchHeader,
    bytes: &[u8],
    spec: &SequenceSpec,
) -> Result<SequenceBatch, BatchError> {
    let view = BatchView::checked(header, bytes, spec.layout_hash)?;
    let take = |name, kind, expected| take(&view, name, kind, expected);
    let (b, l) = (spec.batch as i64, spec.len as i64);
    let uses = |m| spec.modalities.contains(&m);
    let frames = match (uses(Modality::Image), spec.dims.image) {
        (true, Some((c, h, w))) => Some(take(names::FRAMES, dtype::U8, vec![b, l, c, h, w])?),
        (true, None) => return Err(BatchError::Missing(names::FRAMES)),
        (false, _) => None,
    };
    let vector = |m, name, size| {
        uses(m)
            .then(|| take(name, dtype::F32, vec![b, l, size]))
            .transpose()
    };
    let proprio = vector(Modality::Proprio, names::PROPRIO, spec.dims.proprio)?;
    let state = vector(Modality::State, names::STATE, spec.dims.state)?;
    // Flags are bytes; any non-zero byte counts as set.
    let flag = |name| take(name, dtype::U8, vec![b, l]).map(|t| t.ne(0).to_kind(Kind::Float));
    let first = flag(names::FIRST)?;
    let terminal = flag(names::TERMINAL)?;
    Ok(SequenceBatch {
        frames,
        proprio,
        state,
        action: take(names::ACTION, dtype::F32, vec![b, l, spec.dims.action])?,
        reward: take(names::REWARD, dtype::F32, vec![b, l])?,
        discount: take(names::DISCOUNT, dtype::F32, vec![b, l])?,
        first,
        terminal,
    })
}

/// A sequences batch as a response (header and bytes), for tests and in-process feeding.
pub fn encode_sequences(batch: &SequenceBatch, layout_hash: u64) -> (BatchHeader, Vec<u8>) {
    fn array(name: &'static str, tensor: &Tensor, as_u8: bool) -> EncodedArray {
        let tensor = tensor.to_device(Device::Cpu).contiguous();
        let (tensor, dtype, element) = if as_u8 {
            (tensor.to_kind(Kind::Uint8), dtype::U8, 1)
        } else {
            (tensor.to_kind(Kind::Float), dtype::F32, 4)
        };
        let mut bytes = vec![0u8; tensor.numel() * element];
        tensor.copy_data_u8(&mut bytes, tensor.numel());
        EncodedArray {
            name,
            dtype,
            shape: tensor.size().iter().map(|&d| d as u32).collect(),
            bytes,
        }
    }
    let mut arrays = Vec::new();
    if let Some(frames) = &batch.frames {
        arrays.push(array(names::FRAMES, frames, true));
    }
    if let Some(proprio) = &batch.proprio {
        arrays.push(array(names::PROPRIO, proprio, false));
    }
    if let Some(state) = &batch.state {
        arrays.push(array(names::STATE, state, false));
    }
    arrays.push(array(names::ACTION, &batch.action, false));
    arrays.push(array(names::REWARD, &batch.reward, false));
    arrays.push(array(names::DISCOUNT, &batch.discount, false));
    arrays.push(array(names::FIRST, &batch.first, true));
    arrays.push(array(names::TERMINAL, &batch.terminal, true));
    encode_arrays(&arrays, layout_hash)
}

/// A batch of random sequences of any sizes (unit tests, benchmarks): random frames,
/// normal proprio and state, uniform actions, first flags at step 0 of every other row.
pub fn random_sequences(dims: &ObsDims, batch: i64, len: i64) -> SequenceBatch {
    let options = (Kind::Float, Device::Cpu);
    let first = Tensor::zeros([batch, len], options);
    for row in (0..batch).step_by(2) {
        let _ = first.get(row).get(0).fill_(1.0);
    }
    SequenceBatch {
        frames: dims.image.map(|(c, h, w)| {
            Tensor::randint(256, [batch, len, c, h, w], (Kind::Uint8, Device::Cpu))
        }),
        proprio: (dims.proprio > 0).then(|| Tensor::randn([batch, len, dims.proprio], options)),
        state: (dims.state > 0).then(|| Tensor::randn([batch, len, dims.state], options)),
        action: (Tensor::rand([batch, len, dims.action], options) * 2.0 - 1.0)
            * (-&first + 1.0).unsqueeze(-1),
        reward: Tensor::rand([batch, len], options),
        discount: Tensor::ones([batch, len], options),
        first,
        terminal: Tensor::zeros([batch, len], options),
    }
}

/// The moving-target task (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovingTargetTask {
    /// Image side (RGB).
    pub image_size: i64,
    /// Side of the target square.
    pub target_size: i64,
    /// Target speed per step, in units of the image side.
    pub speed: f64,
    /// Hand displacement per unit action.
    pub hand_gain: f64,
    /// Reward width.
    pub tolerance: f64,
}

impl Default for MovingTargetTask {
    fn default() -> Self {
        MovingTargetTask {
            image_size: 64,
            target_size: 8,
            speed: 0.06,
            hand_gain: 0.1,
            tolerance: 0.25,
        }
    }
}

/// Recorded episodes of the task.
#[derive(Debug)]
pub struct Episodes {
    /// u8 `[E, T, 3, S, S]`.
    pub frames: Tensor,
    /// f32 `[E, T, 2]` hand positions.
    pub proprio: Tensor,
    /// f32 `[E, T, 4]` target position and velocity.
    pub state: Tensor,
    /// f32 `[E, T, 2]` the actions leading to each step.
    pub action: Tensor,
    /// f32 `[E, T]`.
    pub reward: Tensor,
}

impl MovingTargetTask {
    /// Sizes: one RGB frame, 2-d proprio, 4-d state, 2-d action.
    pub fn dims(&self) -> ObsDims {
        ObsDims {
            image: Some((3, self.image_size, self.image_size)),
            proprio: 2,
            state: 4,
            action: 2,
        }
    }

    /// `episodes` episodes of `steps` steps with uniform random actions, from a
    /// splitmix64 stream seeded by `seed`.
    pub fn record(&self, episodes: usize, steps: usize, seed: u64) -> Episodes {
        let mut rng = seed;
        let mut uniform = move || {
            rng = rng.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = rng;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let side = self.image_size as usize;
        let square = self.target_size as usize;
        let n = episodes * steps;
        let mut frames = vec![0u8; n * 3 * side * side];
        let (mut proprio, mut state, mut action, mut reward) = (
            vec![0f32; n * 2],
            vec![0f32; n * 4],
            vec![0f32; n * 2],
            vec![0f32; n],
        );
        for episode in 0..episodes {
            let angle = uniform() * std::f64::consts::TAU;
            let mut velocity = [self.speed * angle.cos(), self.speed * angle.sin()];
            let mut target = [uniform(), uniform()];
            let mut hand = [uniform() - 0.5, uniform() - 0.5];
            let colour = [
                200 + (uniform() * 55.0) as u8,
                120 + (uniform() * 135.0) as u8,
                255,
            ];
            for step in 0..steps {
                let at = episode * steps + step;
                if step > 0 {
                    let a = [uniform() * 2.0 - 1.0, uniform() * 2.0 - 1.0];
                    for axis in 0..2 {
                        hand[axis] = (hand[axis] + self.hand_gain * a[axis]).clamp(-0.5, 0.5);
                        target[axis] += velocity[axis];
                        if !(0.0..=1.0).contains(&target[axis]) {
                            velocity[axis] = -velocity[axis];
                            target[axis] = target[axis].clamp(0.0, 1.0);
                        }
                        action[at * 2 + axis] = a[axis] as f32;
                    }
                }
                let miss =
                    (hand[0] - (target[0] - 0.5)).powi(2) + (hand[1] - (target[1] - 0.5)).powi(2);
                reward[at] = (-miss / (2.0 * self.tolerance * self.tolerance)).exp() as f32;
                proprio[at * 2..at * 2 + 2].copy_from_slice(&[hand[0] as f32, hand[1] as f32]);
                state[at * 4..at * 4 + 4].copy_from_slice(&[
                    target[0] as f32,
                    target[1] as f32,
                    (velocity[0] / self.speed) as f32,
                    (velocity[1] / self.speed) as f32,
                ]);
                let span = (side - square) as f64;
                let (col, row) = (
                    (target[0] * span).round() as usize,
                    (target[1] * span).round() as usize,
                );
                for (channel, value) in colour.iter().enumerate() {
                    for r in row..row + square {
                        let base = ((at * 3 + channel) * side + r) * side;
                        frames[base + col..base + col + square].fill(*value);
                    }
                }
            }
        }
        let (e, t, s) = (episodes as i64, steps as i64, side as i64);
        Episodes {
            frames: Tensor::from_slice(&frames).view([e, t, 3, s, s]),
            proprio: Tensor::from_slice(&proprio).view([e, t, 2]),
            state: Tensor::from_slice(&state).view([e, t, 4]),
            action: Tensor::from_slice(&action).view([e, t, 2]),
            reward: Tensor::from_slice(&reward).view([e, t]),
        }
    }
}

impl Episodes {
    /// `batch` sub-sequences of `len` steps at random episodes and offsets (libtorch's
    /// generator), with first flags where an offset is 0.
    pub fn sample(&self, batch: i64, len: i64) -> SequenceBatch {
        let (episodes, steps) = (self.action.size()[0], self.action.size()[1]);
        let episode = Tensor::randint(episodes, [batch], (Kind::Int64, Device::Cpu));
        let offset = Tensor::randint(steps - len + 1, [batch], (Kind::Int64, Device::Cpu));
        let index = Vec::<i64>::try_from(&episode).unwrap_or_default();
        let start = Vec::<i64>::try_from(&offset).unwrap_or_default();
        let pick = |t: &Tensor| {
            let rows: Vec<Tensor> = index
                .iter()
                .zip(&start)
                .map(|(&e, &s)| t.get(e).narrow(0, s, len))
                .collect();
            Tensor::stack(&rows, 0)
        };
        let first = Tensor::zeros([batch, len], (Kind::Float, Device::Cpu));
        for (row, &s) in start.iter().enumerate() {
            if s == 0 {
                let _ = first.get(row as i64).get(0).fill_(1.0);
            }
        }
        SequenceBatch {
            frames: Some(pick(&self.frames)),
            proprio: Some(pick(&self.proprio)),
            state: Some(pick(&self.state)),
            action: pick(&self.action),
            reward: pick(&self.reward),
            discount: Tensor::ones([batch, len], (Kind::Float, Device::Cpu)),
            first,
            terminal: Tensor::zeros([batch, len], (Kind::Float, Device::Cpu)),
        }
    }

    /// Whole episodes `start..start + count` as one batch (sequence = the episode).
    pub fn episodes(&self, start: i64, count: i64) -> SequenceBatch {
        let (_, steps) = (self.action.size()[0], self.action.size()[1]);
        let first = Tensor::zeros([count, steps], (Kind::Float, Device::Cpu));
        let _ = first.narrow(1, 0, 1).fill_(1.0);
        SequenceBatch {
            frames: Some(self.frames.narrow(0, start, count)),
            proprio: Some(self.proprio.narrow(0, start, count)),
            state: Some(self.state.narrow(0, start, count)),
            action: self.action.narrow(0, start, count),
            reward: self.reward.narrow(0, start, count),
            discount: Tensor::ones([count, steps], (Kind::Float, Device::Cpu)),
            first,
            terminal: Tensor::zeros([count, steps], (Kind::Float, Device::Cpu)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(dims: ObsDims) -> SequenceSpec {
        SequenceSpec {
            batch: 3,
            len: 4,
            dims,
            modalities: vec![Modality::Image, Modality::Proprio, Modality::State],
            layout_hash: 0x51,
        }
    }

    #[test]
    fn round_trips_and_refuses_bad_descriptors() {
        let task = MovingTargetTask {
            image_size: 16,
            target_size: 3,
            ..Default::default()
        };
        let dims = task.dims();
        let episodes = task.record(2, 6, 3);
        tch::manual_seed(1);
        let batch = episodes.sample(3, 4);
        let (header, bytes) = encode_sequences(&batch, 0x51);
        let parsed = parse_sequences(&header, &bytes, &spec(dims)).unwrap();
        assert!(
            parsed
                .frames
                .as_ref()
                .unwrap()
                .equal(batch.frames.as_ref().unwrap())
        );
        assert!(
            parsed
                .state
                .as_ref()
                .unwrap()
                .equal(batch.state.as_ref().unwrap())
        );
        assert!(parsed.action.equal(&batch.action) && parsed.first.equal(&batch.first));
        assert_eq!((parsed.batch_size(), parsed.len()), (3, 4));
        let mut wrong = spec(dims);
        wrong.len = 5;
        assert!(matches!(
            parse_sequences(&header, &bytes, &wrong),
            Err(BatchError::WrongShape { .. })
        ));
        let mut h = header;
        h.arrays[0].shape[0] = 4000;
        assert!(matches!(
            parse_sequences(&h, &bytes, &spec(dims)),
            Err(BatchError::OutOfBounds { .. })
        ));
        let mut h = header;
        h.layout_hash = 1;
        assert!(matches!(
            parse_sequences(&h, &bytes, &spec(dims)),
            Err(BatchError::LayoutHash { .. })
        ));
        let mut h = header;
        h.array_count = 3; // keeps frames, proprio and state
        assert_eq!(
            parse_sequences(&h, &bytes, &spec(dims)).unwrap_err(),
            BatchError::Missing("first")
        );
        let mut bad = batch.to_device(Device::Cpu);
        bad.reward = Tensor::full([3, 4], f64::NAN, (Kind::Float, Device::Cpu));
        let (h, b) = encode_sequences(&bad, 0x51);
        assert!(matches!(
            parse_sequences(&h, &b, &spec(dims)),
            Err(BatchError::NonFinite { .. })
        ));
    }

    #[test]
    fn the_task_moves_its_target_in_the_images_only() {
        let task = MovingTargetTask::default();
        let episodes = task.record(3, 20, 7);
        let state = &episodes.state;
        // Constant speed, bounded positions, unit velocity directions.
        let speed =
            state
                .narrow(2, 2, 2)
                .square()
                .sum_dim_intlist([2i64].as_slice(), false, Kind::Float);
        assert!((speed - 1.0).abs().max().double_value(&[]) < 1e-5);
        assert!(
            state.narrow(2, 0, 2).min().double_value(&[]) >= 0.0
                && state.narrow(2, 0, 2).max().double_value(&[]) <= 1.0
        );
        // The frame has exactly one square, where the state says.
        let frame = episodes.frames.get(1).get(5);
        let lit = frame.get(2).gt(0).sum(Kind::Int64).int64_value(&[]);
        assert_eq!(lit, 64);
        let x = state.get(1).get(5).double_value(&[0]);
        let col = (x * 56.0).round() as i64;
        assert_eq!(
            frame
                .get(2)
                .narrow(1, col, 8)
                .gt(0)
                .sum(Kind::Int64)
                .int64_value(&[]),
            64
        );
        // First steps carry no action; rewards are in (0, 1].
        assert_eq!(
            episodes
                .action
                .select(1, 0)
                .abs()
                .sum(Kind::Float)
                .double_value(&[]),
            0.0
        );
        assert!(
            episodes.reward.min().double_value(&[]) > 0.0
                && episodes.reward.max().double_value(&[]) <= 1.0
        );
        let whole = episodes.episodes(0, 2);
        assert_eq!(
            whole.first.select(1, 0).sum(Kind::Float).double_value(&[]),
            2.0
        );
        assert_eq!(whole.first.sum(Kind::Float).double_value(&[]), 2.0);
    }
}
