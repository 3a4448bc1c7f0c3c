//! Wrappers around any [`Env`]: action repeat, actions scaled to [-1, 1], and the frame
//! stack the actor keeps for acting (the replay receives single frames and rebuilds stacks
//! itself).

pub use mmrl_shared::config::env::{WrapperConfig, coral_action_repeat};
use mmrl_shared::wire::{EnvSpec, EnvSpecParams, MAX_ACTION};

use crate::env::{Env, EnvError, TimeStep, check_action};

fn respec(
    spec: &EnvSpec,
    low: &[f32],
    high: &[f32],
    frame_stack: u32,
) -> Result<EnvSpec, EnvError> {
    EnvSpec::new(&EnvSpecParams {
        task: &spec.task_name(),
        image: (spec.image_channels, spec.image_height, spec.image_width),
        proprio_size: spec.proprio_size,
        state_size: spec.state_size,
        action_low: low,
        action_high: high,
        frame_stack,
    })
    .map_err(|e| EnvError::Config(e.to_string()))
}

/// Repeats each action `repeat` times; rewards are summed, and the repeat stops at the
/// episode's last step. The returned step is the last one taken (its frame and vectors).
#[derive(Debug)]
pub struct ActionRepeat<E> {
    inner: E,
    repeat: u32,
}

impl<E: Env> ActionRepeat<E> {
    /// Wraps `inner`; `repeat` must be at least 1.
    pub fn new(inner: E, repeat: u32) -> Result<Self, EnvError> {
        if repeat == 0 {
            return Err(EnvError::Config("action_repeat must be at least 1".into()));
        }
        Ok(ActionRepeat { inner, repeat })
    }

    /// The wrapped env.
    pub fn inner(&self) -> &E {
        &self.inner
    }
}

impl<E: Env> Env for ActionRepeat<E> {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        self.inner.reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        // Only the last inner step's frame is seen: the others skip rendering (an inner step
        // that ends the episode is rendered all the same).
        let mut total = 0.0;
        let mut discount = 1.0;
        let mut inner_step = |index: u32| {
            if index + 1 < self.repeat {
                self.inner.step_unseen(action)
            } else {
                self.inner.step(action)
            }
        };
        let mut step = inner_step(0)?;
        total += step.reward;
        discount *= step.discount;
        for index in 1..self.repeat {
            if step.last() {
                break;
            }
            step = inner_step(index)?;
            total += step.reward;
            discount *= step.discount;
        }
        step.reward = total;
        step.discount = discount;
        Ok(step)
    }
}

/// Presents the action space as [-1, 1]^n and maps actions affinely onto the inner bounds.
#[derive(Debug)]
pub struct NormalizeActions<E> {
    inner: E,
    spec: EnvSpec,
    low: Vec<f32>,
    high: Vec<f32>,
    scratch: Vec<f32>,
}

impl<E: Env> NormalizeActions<E> {
    /// Wraps `inner`.
    pub fn new(inner: E) -> Result<Self, EnvError> {
        let inner_spec = inner.spec();
        let n = inner_spec.action_size as usize;
        let low = inner_spec.low().to_vec();
        let high = inner_spec.high().to_vec();
        let spec = respec(
            inner_spec,
            &vec![-1.0; n],
            &vec![1.0; n],
            inner_spec.frame_stack,
        )?;
        Ok(NormalizeActions {
            inner,
            spec,
            low,
            high,
            scratch: vec![0.0; n.min(MAX_ACTION)],
        })
    }
}

impl<E: Env> Env for NormalizeActions<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        self.inner.reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        self.step_scaled(action, false)
    }
    fn step_unseen(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        self.step_scaled(action, true)
    }
}

impl<E: Env> NormalizeActions<E> {
    /// Maps `action` onto the inner bounds and steps the inner env (`unseen`: without its
    /// frame, [`Env::step_unseen`]).
    fn step_scaled(&mut self, action: &[f32], unseen: bool) -> Result<TimeStep, EnvError> {
        check_action(&self.spec, action)?;
        for (i, &a) in action.iter().enumerate() {
            let a = a.clamp(-1.0, 1.0);
            let (lo, hi) = (self.low[i], self.high[i]);
            self.scratch[i] = (lo + (a + 1.0) * 0.5 * (hi - lo)).clamp(lo, hi);
        }
        let scaled = std::mem::take(&mut self.scratch);
        let result = if unseen {
            self.inner.step_unseen(&scaled)
        } else {
            self.inner.step(&scaled)
        };
        self.scratch = scaled;
        result
    }
}

/// Keeps the last `depth` frames for acting: `stacked()` is depth x 3 x H x W, oldest
/// first; a reset fills the stack with the first frame (as DrQ-v2 does). Time steps pass
/// through unchanged (single frames), the spec's `frame_stack` says the depth.
#[derive(Debug)]
pub struct FrameStack<E> {
    inner: E,
    spec: EnvSpec,
    depth: usize,
    frames: std::collections::VecDeque<Vec<u8>>,
}

impl<E: Env> FrameStack<E> {
    /// Wraps `inner`; `depth` must be at least 1.
    pub fn new(inner: E, depth: u32) -> Result<Self, EnvError> {
        if depth == 0 {
            return Err(EnvError::Config("frame_stack must be at least 1".into()));
        }
        let s = inner.spec();
        let spec = respec(s, s.low(), s.high(), depth)?;
        Ok(FrameStack {
            inner,
            spec,
            depth: depth as usize,
            frames: Default::default(),
        })
    }

    /// The stacked frames, oldest first (depth x 3 x H x W bytes); empty before a reset.
    pub fn stacked(&self) -> Vec<u8> {
        self.frames.iter().flatten().copied().collect()
    }

    fn push(&mut self, frame: &[u8]) {
        if self.frames.len() == self.depth {
            self.frames.pop_front();
        }
        self.frames.push_back(frame.to_vec());
    }
}

impl<E: Env> Env for FrameStack<E> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        let t = self.inner.reset(seed)?;
        self.frames.clear();
        for _ in 0..self.depth {
            self.frames.push_back(t.frame.clone());
        }
        Ok(t)
    }
    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        let t = self.inner.step(action)?;
        self.push(&t.frame);
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mmrl_shared::wire::EnvSpecParams;

    /// A counting env beside the real ones: reward = step index, episode of `len` steps,
    /// frame = [step index; 3 * 2 * 2], records the actions it got.
    struct Counter {
        spec: EnvSpec,
        t: u32,
        len: u32,
        actions: Vec<Vec<f32>>,
    }

    impl Counter {
        fn new(len: u32) -> Self {
            let spec = EnvSpec::new(&EnvSpecParams {
                task: "test/counter",
                image: (3, 2, 2),
                proprio_size: 1,
                state_size: 1,
                action_low: &[0.0, -2.0],
                action_high: &[1.0, 6.0],
                frame_stack: 1,
            })
            .unwrap();
            Counter {
                spec,
                t: 0,
                len,
                actions: vec![],
            }
        }
        fn ts(&self) -> TimeStep {
            TimeStep {
                reward: self.t as f64,
                discount: 1.0,
                first: self.t == 0,
                terminal: false,
                truncated: self.t == self.len,
                success: false,
                frame: vec![self.t as u8; 12],
                proprio: vec![0.0],
                state: vec![0.0],
            }
        }
    }

    impl Env for Counter {
        fn spec(&self) -> &EnvSpec {
            &self.spec
        }
        fn reset(&mut self, _seed: u64) -> Result<TimeStep, EnvError> {
            self.t = 0;
            Ok(self.ts())
        }
        fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
            check_action(&self.spec, action)?;
            self.actions.push(action.to_vec());
            self.t += 1;
            Ok(self.ts())
        }
    }

    #[test]
    fn action_repeat_sums_rewards_and_stops_at_the_end() {
        let mut env = ActionRepeat::new(Counter::new(5), 2).unwrap();
        env.reset(0).unwrap();
        let t = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!(t.reward, 1.0 + 2.0);
        assert_eq!(t.frame[0], 2);
        let t = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!(t.reward, 3.0 + 4.0);
        let t = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!(t.reward, 5.0, "stops after the last step");
        assert!(t.truncated);
        assert_eq!(env.inner().actions.len(), 5);
        assert!(ActionRepeat::new(Counter::new(5), 0).is_err());
    }

    #[test]
    fn normalized_actions_map_onto_the_bounds() {
        let mut env = NormalizeActions::new(Counter::new(10)).unwrap();
        assert_eq!(env.spec().low(), &[-1.0, -1.0]);
        assert_eq!(env.spec().high(), &[1.0, 1.0]);
        env.reset(0).unwrap();
        env.step(&[-1.0, 1.0]).unwrap();
        env.step(&[0.0, 0.0]).unwrap();
        env.step(&[5.0, -7.0]).unwrap();
        assert_eq!(
            env.inner.actions,
            vec![vec![0.0, 6.0], vec![0.5, 2.0], vec![1.0, -2.0]]
        );
        assert!(env.step(&[f32::NAN, 0.0]).is_err());
        assert!(env.step(&[0.0]).is_err());
    }

    #[test]
    fn frame_stack_keeps_the_last_frames_oldest_first() {
        let mut env = FrameStack::new(Counter::new(10), 3).unwrap();
        assert_eq!(env.spec().frame_stack, 3);
        env.reset(0).unwrap();
        assert_eq!(env.stacked(), vec![0; 36]);
        env.step(&[0.0, 0.0]).unwrap();
        let t = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!(t.frame.len(), 12, "time steps keep single frames");
        let s = env.stacked();
        assert_eq!((s[0], s[12], s[24]), (0, 1, 2));
        env.step(&[0.0, 0.0]).unwrap();
        let s = env.stacked();
        assert_eq!((s[0], s[12], s[24]), (1, 2, 3));
        assert!(FrameStack::new(Counter::new(1), 0).is_err());
    }
}
