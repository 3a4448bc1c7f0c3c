//! A small one-step task that needs both modalities, for the learning test and the
//! benchmarks: a target is drawn only in the image (a white square on black), the hand
//! position is given only in proprio, and the action is a displacement of the hand; the
//! reward is `exp(−‖p + a − g‖² / (2 w²))`. The best action `g − p` needs both the image
//! (g) and proprio (p). Every episode is one step long (discount 0).
//!
//! Also [`SequenceSource`], sub-sequences of recorded [`MovingTargetTask`] episodes, and
//! [`random_batch`], a batch of random arrays of any shape for unit tests.

use mmrl_shared::nets::{Modality, ObsDims, ObsTensors};
use mmrl_shared::wire::{EnvSpec, EnvSpecParams, SpecError, step_flags};
use tch::{Device, Kind, Tensor};

use crate::data::batch::TransitionBatch;
use crate::data::sequences::{Episodes, MovingTargetTask};
use crate::data::source::{Batch, BatchSource, ReplayError};

/// The reach-the-drawn-target task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DrawnTargetTask {
    /// Image side in pixels (RGB, one frame).
    pub image_size: i64,
    /// Side of the drawn target square.
    pub target_size: i64,
    /// Reward width w.
    pub tolerance: f64,
}

impl Default for DrawnTargetTask {
    fn default() -> Self {
        DrawnTargetTask {
            image_size: 24,
            target_size: 3,
            tolerance: 0.25,
        }
    }
}

/// Contexts of the task: observations, target and hand positions.
#[derive(Debug)]
pub struct Contexts {
    /// Image (target) and proprio (hand).
    pub obs: ObsTensors,
    /// f32 `[N, 2]` target positions in [-0.5, 0.5]².
    pub goal: Tensor,
    /// f32 `[N, 2]` hand positions in [-0.5, 0.5]².
    pub hand: Tensor,
}

/// A random-action data set: contexts, actions, rewards.
#[derive(Debug)]
pub struct Dataset {
    /// The contexts.
    pub contexts: Contexts,
    /// f32 `[N, 2]` uniform actions in [-1, 1]².
    pub action: Tensor,
    /// f32 `[N]`.
    pub reward: Tensor,
}

impl DrawnTargetTask {
    /// Observation sizes (one RGB frame, 2-d proprio, no state, 2-d action).
    pub fn dims(&self) -> ObsDims {
        ObsDims {
            image: Some((3, self.image_size, self.image_size)),
            proprio: 2,
            state: 0,
            action: 2,
        }
    }

    /// The task's wire spec: one RGB frame (no stacking), proprio 2, no state, actions in
    /// [-1, 1]².
    pub fn spec(&self) -> Result<EnvSpec, SpecError> {
        let side = self.image_size as u32;
        EnvSpec::new(&EnvSpecParams {
            task: "test/drawn-target",
            image: (3, side, side),
            proprio_size: 2,
            state_size: 0,
            action_low: &[-1.0, -1.0],
            action_high: &[1.0, 1.0],
            frame_stack: 1,
        })
    }

    /// `n` fresh contexts drawn with libtorch's generator seeded by `seed`.
    pub fn contexts(&self, n: i64, seed: i64) -> Contexts {
        tch::manual_seed(seed);
        let options = (Kind::Float, Device::Cpu);
        let goal = Tensor::rand([n, 2], options) - 0.5;
        let hand = Tensor::rand([n, 2], options) - 0.5;
        let side = self.image_size;
        let span = (side - self.target_size) as f64;
        let goal_values: Vec<f32> = Vec::try_from(&goal.flatten(0, -1)).unwrap_or_default();
        let mut pixels = vec![0u8; (n * 3 * side * side) as usize];
        for (item, xy) in goal_values.chunks_exact(2).enumerate() {
            let col = ((f64::from(xy[0]) + 0.5) * span).round() as i64;
            let row = ((f64::from(xy[1]) + 0.5) * span).round() as i64;
            for channel in 0..3 {
                for r in row..row + self.target_size {
                    for c in col..col + self.target_size {
                        let index = ((item as i64 * 3 + channel) * side + r) * side + c;
                        pixels[index as usize] = 255;
                    }
                }
            }
        }
        let image = Tensor::from_slice(&pixels).view([n, 3, side, side]);
        Contexts {
            obs: ObsTensors {
                image: Some(image),
                proprio: Some(hand.shallow_clone()),
                state: None,
            },
            goal,
            hand,
        }
    }

    /// Rewards of `action` (`[N, 2]`) in `contexts`.
    pub fn reward(&self, contexts: &Contexts, action: &Tensor) -> Tensor {
        let miss = (&contexts.hand + action.to_device(Device::Cpu) - &contexts.goal)
            .square()
            .sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
        (miss / (-2.0 * self.tolerance * self.tolerance)).exp()
    }

    /// `n` contexts with uniform random actions.
    pub fn random_dataset(&self, n: i64, seed: i64) -> Dataset {
        let contexts = self.contexts(n, seed);
        let action = Tensor::rand([n, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let reward = self.reward(&contexts, &action);
        Dataset {
            contexts,
            action,
            reward,
        }
    }

    /// A batch of `batch` items of a data set, drawn uniformly (one-step: discount 0,
    /// next obs = obs).
    pub fn sample(&self, data: &Dataset, batch: i64) -> TransitionBatch {
        let n = data.action.size()[0];
        let index = Tensor::randint(n, [batch], (Kind::Int64, Device::Cpu));
        let pick = |t: &Tensor| t.index_select(0, &index);
        let obs = ObsTensors {
            image: data.contexts.obs.image.as_ref().map(pick),
            proprio: data.contexts.obs.proprio.as_ref().map(pick),
            state: None,
        };
        TransitionBatch {
            next_obs: obs.with_image(obs.image.as_ref().map(Tensor::shallow_clone)),
            obs,
            action: pick(&data.action),
            reward: pick(&data.reward),
            discount: Tensor::zeros([batch], (Kind::Float, Device::Cpu)),
        }
    }
}

/// One step record of the wire convention (`o_t`, `a_{t-1}`, `r_t`, `d_t`), for
/// publishing a data set to a replay server as an actor would.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// Step index within the episode.
    pub step_index: u32,
    /// One frame, C × H × W bytes.
    pub frame: Vec<u8>,
    /// Proprio (the hand position).
    pub proprio: Vec<f32>,
    /// The action that led here (zeros on the first step).
    pub action: Vec<f32>,
    /// Reward received on arriving.
    pub reward: f32,
    /// Discount received on arriving (0 at the terminal).
    pub discount: f32,
    /// `wire::step_flags` bits.
    pub flags: u8,
}

impl Dataset {
    /// Episode `item` as its two step records: the context (FIRST) and the terminal step
    /// reached by the data set's action, carrying its reward (the terminal observation
    /// repeats the context; it is never bootstrapped from).
    pub fn episode_steps(&self, item: i64) -> Result<[StepRecord; 2], tch::TchError> {
        let image = self
            .contexts
            .obs
            .image
            .as_ref()
            .ok_or_else(|| tch::TchError::Kind("no image".into()))?;
        let frame_tensor = image.get(item).contiguous();
        let mut frame = vec![0u8; frame_tensor.numel()];
        frame_tensor.f_copy_data_u8(&mut frame, frame_tensor.numel())?;
        let proprio: Vec<f32> = Vec::try_from(&self.contexts.hand.get(item))?;
        let action: Vec<f32> = Vec::try_from(&self.action.get(item))?;
        let reward = self.reward.get(item).double_value(&[]) as f32;
        let first = StepRecord {
            step_index: 0,
            frame: frame.clone(),
            proprio: proprio.clone(),
            action: vec![0.0; action.len()],
            reward: 0.0,
            discount: 1.0,
            flags: step_flags::FIRST,
        };
        let last = StepRecord {
            step_index: 1,
            frame,
            proprio,
            action,
            reward,
            discount: 0.0,
            flags: step_flags::TERMINAL,
        };
        Ok([first, last])
    }
}

/// A [`BatchSource`] drawing batches from a random-action data set of the drawn-target
/// task (in-process; the learner binary's `--synthetic` mode and the benchmarks).
#[derive(Debug)]
pub struct SyntheticSource {
    /// The task.
    pub task: DrawnTargetTask,
    data: Dataset,
    batch: i64,
    draws: i64,
    seed: i64,
}

impl SyntheticSource {
    /// A data set of `size` random-action contexts, batches of `batch`.
    pub fn new(task: DrawnTargetTask, size: i64, batch: i64, seed: i64) -> Self {
        let data = task.random_dataset(size, seed);
        SyntheticSource {
            task,
            data,
            batch,
            draws: 0,
            seed,
        }
    }
}

impl BatchSource for SyntheticSource {
    fn next_batch(&mut self) -> Result<Batch, ReplayError> {
        tch::manual_seed(self.seed.wrapping_mul(1_000_003).wrapping_add(self.draws));
        self.draws += 1;
        Ok(Batch::Transitions(self.task.sample(&self.data, self.batch)))
    }

    fn env_steps(&mut self) -> u64 {
        self.data.action.size()[0] as u64
    }
}

/// A [`BatchSource`] of sub-sequences drawn from recorded moving-target episodes
/// (in-process: the learner's `--synthetic` mode for CoRAL, the benchmark).
#[derive(Debug)]
pub struct SequenceSource {
    episodes: Episodes,
    batch: i64,
    len: i64,
    draws: i64,
    seed: i64,
}

impl SequenceSource {
    /// `episodes` random-action episodes of `steps` steps; batches of `batch` × `len`.
    pub fn new(
        task: MovingTargetTask,
        episodes: usize,
        steps: usize,
        batch: i64,
        len: i64,
        seed: u64,
    ) -> Self {
        SequenceSource {
            episodes: task.record(episodes, steps, seed),
            batch,
            len,
            draws: 0,
            seed: seed as i64,
        }
    }
}

impl BatchSource for SequenceSource {
    fn next_batch(&mut self) -> Result<Batch, ReplayError> {
        tch::manual_seed(self.seed.wrapping_mul(1_000_003).wrapping_add(self.draws));
        self.draws += 1;
        Ok(Batch::Sequences(self.episodes.sample(self.batch, self.len)))
    }

    fn env_steps(&mut self) -> u64 {
        self.episodes.reward.numel() as u64
    }
}

/// A batch of random arrays: u8 images, normal vectors, uniform actions in [-1, 1],
/// rewards in [0, 1], discounts γ^3 (0 for every fourth item).
pub fn random_batch(dims: &ObsDims, batch: i64, modalities: &[Modality]) -> TransitionBatch {
    let options = (Kind::Float, Device::Cpu);
    let obs = || ObsTensors {
        image: match dims.image {
            Some((c, h, w)) if modalities.contains(&Modality::Image) => Some(Tensor::randint(
                256,
                [batch, c, h, w],
                (Kind::Uint8, Device::Cpu),
            )),
            _ => None,
        },
        proprio: modalities
            .contains(&Modality::Proprio)
            .then(|| Tensor::randn([batch, dims.proprio], options)),
        state: modalities
            .contains(&Modality::State)
            .then(|| Tensor::randn([batch, dims.state], options)),
    };
    let discount = Tensor::full([batch], 0.99f64.powi(3), options)
        * Tensor::arange(batch, (Kind::Int64, Device::Cpu))
            .remainder(4)
            .ne(3)
            .to_kind(Kind::Float);
    TransitionBatch {
        obs: obs(),
        action: Tensor::rand([batch, dims.action], options) * 2.0 - 1.0,
        reward: Tensor::rand([batch], options),
        discount,
        next_obs: obs(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_task_needs_both_modalities() {
        let task = DrawnTargetTask::default();
        let contexts = task.contexts(2000, 5);
        let best = task
            .reward(&contexts, &(&contexts.goal - &contexts.hand))
            .mean(Kind::Float)
            .double_value(&[]);
        assert!(best > 0.999);
        // Knowing only proprio, the best guess aims at the mean target (0, 0).
        let proprio_only = task
            .reward(&contexts, &(-&contexts.hand))
            .mean(Kind::Float)
            .double_value(&[]);
        // Knowing only the image, aim from the mean hand (0, 0).
        let image_only = task
            .reward(&contexts, &contexts.goal)
            .mean(Kind::Float)
            .double_value(&[]);
        let random = task
            .random_dataset(2000, 6)
            .reward
            .mean(Kind::Float)
            .double_value(&[]);
        assert!(
            proprio_only < 0.45 && image_only < 0.45,
            "{proprio_only} {image_only}"
        );
        assert!(random < 0.15, "{random}");
        let spec = task.spec().unwrap();
        assert_eq!(ObsDims::from_spec(&spec), task.dims());
        let data = task.random_dataset(3, 1);
        let [first, last] = data.episode_steps(2).unwrap();
        assert_eq!(first.frame.len(), spec.frame_bytes());
        assert_eq!(first.frame, last.frame);
        assert_eq!(
            (first.flags, last.flags, last.discount),
            (step_flags::FIRST, step_flags::TERMINAL, 0.0)
        );
        assert_eq!(last.reward, data.reward.get(2).double_value(&[]) as f32);
        assert_eq!(
            last.action,
            Vec::<f32>::try_from(&data.action.get(2)).unwrap()
        );
        // The target is drawn where the goal says.
        let image = contexts.obs.image.as_ref().unwrap();
        assert_eq!(image.get(0).sum(Kind::Int64).int64_value(&[]), 3 * 9 * 255);
    }
}
