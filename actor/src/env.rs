//! The environment interface every task implements ([`Env`]), its time steps and errors.
//!
//! An `Env` is deterministic: the same seed and actions give the same episode, bit for bit.
//! Episodes end by truncation (time limit; discount stays 1) or by termination (discount
//! 0); the two are separate flags, as the replay's n-step returns treat them differently.

use mmrl_shared::wire::{EnvSpec, step_flags};

/// One step of an episode, as the agent sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeStep {
    /// Reward earned by the action that led here (0 on the first step).
    pub reward: f64,
    /// Discount for bootstrapping from here: 0 at a terminal, else 1.
    pub discount: f64,
    /// The first step of an episode (after `reset`).
    pub first: bool,
    /// The episode ended in a terminal state.
    pub terminal: bool,
    /// The episode was cut by the time limit.
    pub truncated: bool,
    /// The task's success criterion holds at this step (always false for DMC tasks, which
    /// have none).
    pub success: bool,
    /// The camera frame, 3 x H x W bytes (all zeros when rendering is off).
    pub frame: Vec<u8>,
    /// The proprioceptive vector.
    pub proprio: Vec<f32>,
    /// The privileged state vector.
    pub state: Vec<f32>,
}

impl TimeStep {
    /// Whether this step ends the episode.
    pub fn last(&self) -> bool {
        self.terminal || self.truncated
    }

    /// The wire's [`step_flags`] bits for this step.
    pub fn flags(&self) -> u8 {
        let mut flags = 0;
        if self.first {
            flags |= step_flags::FIRST;
        }
        if self.terminal {
            flags |= step_flags::TERMINAL;
        }
        if self.truncated {
            flags |= step_flags::TRUNCATED;
        }
        if self.success {
            flags |= step_flags::SUCCESS;
        }
        flags
    }
}

/// Why an environment call failed.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The task name is not in the registry.
    #[error("unknown task {name:?}; known tasks: {known}")]
    UnknownTask {
        /// The asked-for name.
        name: String,
        /// The registry's names, comma-separated.
        known: String,
    },
    /// The action has the wrong number of values.
    #[error("action has {got} values, task {task} expects {expected}")]
    ActionSize {
        /// Task name.
        task: String,
        /// Values given.
        got: usize,
        /// Values expected.
        expected: usize,
    },
    /// The action holds NaN or an infinity.
    #[error("action value {index} is not finite: {value}")]
    NonFiniteAction {
        /// Position in the action.
        index: usize,
        /// The value.
        value: f32,
    },
    /// `step` was called before `reset` or after the episode's last step.
    #[error("step called {0}: call reset first")]
    NeedsReset(&'static str),
    /// A physics state to set has the wrong size or non-finite values.
    #[error("bad physics state: {0}")]
    BadState(String),
    /// The simulation produced non-finite values.
    #[error("the simulation diverged (non-finite {0}) in task {1}")]
    Diverged(&'static str, String),
    /// The model files could not be found or loaded.
    #[error("loading the model of {task}: {message}")]
    Model {
        /// Task name.
        task: String,
        /// What went wrong.
        message: String,
    },
    /// Seeds must fit NumPy's 32-bit legacy seeding (dm_control's `RandomState(seed)`).
    #[error("seed {0} is larger than 2^32 - 1")]
    SeedTooLarge(u64),
    /// Rendering failed.
    #[error(transparent)]
    Render(#[from] crate::render::RenderError),
    /// A wrapper was configured wrongly.
    #[error("wrapper configuration: {0}")]
    Config(String),
}

/// A reinforcement-learning environment with pixels, proprioception and privileged state.
pub trait Env {
    /// The shapes and bounds of what this env produces and accepts.
    fn spec(&self) -> &EnvSpec;
    /// Starts an episode from `seed`; the first time step has `first` set.
    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError>;
    /// Applies `action` (within the spec's bounds) and advances one control step.
    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError>;
    /// [`Env::step`] for a step whose frame nobody looks at (the inner steps of an action
    /// repeat): an env that renders skips the render, and the perturbation wrappers their
    /// drawing, unless the step ends the episode; a skipped frame is returned empty.
    /// Everything else (physics, reward, proprio, state, flags) is exactly `step`'s. This
    /// default renders anyway (correct, not faster); the renderers and the wrappers between
    /// them and [`crate::wrappers::ActionRepeat`] override it.
    fn step_unseen(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        self.step(action)
    }
}

/// Checks an action's size and finiteness against a spec.
pub fn check_action(spec: &EnvSpec, action: &[f32]) -> Result<(), EnvError> {
    let expected = spec.action_size as usize;
    if action.len() != expected {
        return Err(EnvError::ActionSize {
            task: spec.task_name(),
            got: action.len(),
            expected,
        });
    }
    if let Some((index, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(EnvError::NonFiniteAction { index, value });
    }
    Ok(())
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        (**self).reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        (**self).step(action)
    }
    fn step_unseen(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        (**self).step_unseen(action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mmrl_shared::wire::EnvSpecParams;

    fn spec() -> EnvSpec {
        EnvSpec::new(&EnvSpecParams {
            task: "t",
            image: (3, 4, 4),
            proprio_size: 1,
            state_size: 1,
            action_low: &[-1.0, -1.0],
            action_high: &[1.0, 1.0],
            frame_stack: 1,
        })
        .unwrap()
    }

    #[test]
    fn actions_are_checked() {
        let s = spec();
        assert!(check_action(&s, &[0.0, 0.5]).is_ok());
        let e = check_action(&s, &[0.0]).unwrap_err();
        assert!(
            e.to_string().contains("1 values") && e.to_string().contains("expects 2"),
            "{e}"
        );
        let e = check_action(&s, &[0.0, f32::NAN]).unwrap_err();
        assert!(e.to_string().contains("value 1 is not finite"), "{e}");
    }

    #[test]
    fn flags_follow_the_fields() {
        let mut t = TimeStep {
            reward: 0.0,
            discount: 1.0,
            first: true,
            terminal: false,
            truncated: false,
            success: false,
            frame: vec![],
            proprio: vec![],
            state: vec![],
        };
        assert_eq!(t.flags(), step_flags::FIRST);
        t.first = false;
        t.truncated = true;
        assert!(t.last());
        assert_eq!(t.flags(), step_flags::TRUNCATED);
    }
}
