//! The scripted expert of the Jaco tasks. It reads the privileged state (the object's
//! pose) and the arm's kinematics, and drives the pinch site in Cartesian space: a
//! proportional law on the TCP position and on the hand's orientation (pointing down,
//! turned so that the fingers close on two opposite faces of the box) gives a twist, and
//! the arm Jacobian (`mj_jacSite`, damped least squares) turns it into the six joint
//! velocities of the action. The fingers open on the way in and close for the grasp.
//!
//! It proves that each task is solvable with these dynamics and rewards, gives the return a
//! solved episode earns, and serves the tests. Moving tasks (move-box, and
//! push-box-with-obstacle, whose disk is an occluder that blocks nothing) are solved by
//! carrying the box: grasp, lift it 2.5 cm, carry it over the target, set it down and hold
//! it there (pick-and-stack likewise holds the box on the cylinder).

use super::JacoEnv;
use super::kinematics::down_rotation;
use super::kinematics::orientation_error;
use super::tasks::{JacoTask, LIFT_TARGET, MOVE_TARGET, STACK_TARGET, distance};

/// Cartesian position gain (1/s).
const POSITION_GAIN: f64 = 6.0;
/// Orientation gain (1/s).
const ORIENTATION_GAIN: f64 = 4.0;
/// Fastest commanded TCP speed (m/s).
const MAX_SPEED: f64 = 0.25;
/// Damping of the least-squares inverse.
const DAMPING: f64 = 0.02;
/// Height of the approach point over the object's centre.
const APPROACH_HEIGHT: f64 = 0.1;
/// TCP height over the box centre while grasping.
const GRASP_OFFSET: f64 = 0.0;
/// Where a grasped box's centre settles relative to the pinch site, along the site's x
/// axis (the thumb side) and y axis, measured from successful grasps: the hand is placed
/// so that the box centre starts there and the three fingers close on it evenly.
const GRASP_CENTRE: [f64; 2] = [0.012, -0.006];
/// The fingers count as closed on the box when every finger turns slower than this (rad/s)
/// ...
const FINGER_STILL: f64 = 0.05;
/// ... after at least this many control steps of closing ...
const MIN_FINGER_STEPS: u32 = 5;
/// ... or after this many at most.
const MAX_FINGER_STEPS: u32 = 40;
/// Height over the table at which the box is carried.
const CARRY_CLEARANCE: f64 = 0.025;

/// Where the expert is in its script.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Above the object, fingers open, hand turned to the box's faces.
    Approach,
    /// Down to the grasp height.
    Descend,
    /// Fingers closing, the TCP held.
    Close,
    /// Box held, up to the carry height.
    Raise,
    /// Box held, over the target.
    Carry,
    /// Box held, down onto the target, and kept there to the end of the episode (letting
    /// go and moving the hand away would close the reach gate and forfeit the later terms).
    Place,
}

/// The scripted expert of one task.
#[derive(Debug, Clone)]
pub struct ScriptedExpert {
    task: JacoTask,
    phase: Phase,
    phase_steps: u32,
    yaw: f64,
    hold: [f64; 3],
}

/// The yaw in (-pi/4, pi/4] that lines the fingers' closing axis up with a face of a box
/// turned by `box_yaw` about the vertical.
pub fn grasp_yaw(box_yaw: f64) -> f64 {
    let q = std::f64::consts::FRAC_PI_2;
    let mut y = box_yaw.rem_euclid(q);
    if y > q / 2.0 {
        y -= q;
    }
    y
}

fn yaw_of_quat(q: [f64; 4]) -> f64 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

/// The TCP position that puts the box centre `obj` at [`GRASP_CENTRE`] of a hand turned
/// by `yaw`.
fn grasp_point(obj: [f64; 3], yaw: f64) -> [f64; 3] {
    let r = down_rotation(yaw);
    let (x_axis, y_axis) = ([r[0], r[3]], [r[1], r[4]]);
    let [cx, cy] = GRASP_CENTRE;
    [
        obj[0] - cx * x_axis[0] - cy * y_axis[0],
        obj[1] - cx * x_axis[1] - cy * y_axis[1],
        obj[2],
    ]
}

/// Whether the fingers have stopped closing on the box.
fn fingers_done(env: &JacoEnv, steps: u32) -> bool {
    let still = env
        .ids()
        .finger_dof
        .iter()
        .all(|&d| env.data().qvel()[d].abs() < FINGER_STILL);
    (steps >= MIN_FINGER_STEPS && still) || steps >= MAX_FINGER_STEPS
}

impl ScriptedExpert {
    /// A fresh expert for `task` (call [`Self::reset`] at each episode start).
    pub fn new(task: JacoTask) -> Self {
        ScriptedExpert {
            task,
            phase: Phase::Approach,
            phase_steps: 0,
            yaw: 0.0,
            hold: [0.0; 3],
        }
    }

    /// Starts a new episode.
    pub fn reset(&mut self) {
        self.phase = Phase::Approach;
        self.phase_steps = 0;
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    fn go(&mut self, phase: Phase, tcp: [f64; 3]) {
        self.phase = phase;
        self.phase_steps = 0;
        self.hold = tcp;
    }

    /// The action for the env's current state (9 values in [-1, 1]).
    pub fn act(&mut self, env: &JacoEnv) -> [f32; 9] {
        let tcp = env.tcp();
        let obj = env.prop_centre();
        self.phase_steps += 1;
        let box_yaw = grasp_yaw(yaw_of_quat(env.prop_quat()));
        let above = |p: [f64; 3], h: f64| [p[0], p[1], p[2] + h];
        let held = distance(&tcp, &obj) < 0.03;
        // (TCP goal, fingers: +1 close / -1 open)
        let (goal, fingers) = match (self.task, self.phase) {
            (JacoTask::ReachDuplo, _) => {
                self.yaw = 0.0;
                (obj, -1.0)
            }
            (_, Phase::Approach) => {
                self.yaw = box_yaw;
                let goal = above(grasp_point(obj, box_yaw), APPROACH_HEIGHT);
                if distance(&tcp, &goal) < 0.015 && self.phase_steps > 3 {
                    self.go(Phase::Descend, tcp);
                }
                (goal, -1.0)
            }
            (_, Phase::Descend) => {
                self.yaw = box_yaw;
                let goal = above(grasp_point(obj, box_yaw), GRASP_OFFSET);
                if distance(&tcp, &goal) < 0.006 || self.phase_steps > 40 {
                    self.go(Phase::Close, tcp);
                }
                (goal, -1.0)
            }
            (_, Phase::Close) => {
                let goal = self.hold;
                if fingers_done(env, self.phase_steps) {
                    self.go(Phase::Raise, tcp);
                }
                (goal, 1.0)
            }
            (_, Phase::Raise) => {
                if !held {
                    self.go(Phase::Approach, tcp);
                    return self.act(env);
                }
                let offset = [tcp[0] - obj[0], tcp[1] - obj[1], tcp[2] - obj[2]];
                let carry_z = match self.task {
                    JacoTask::LiftBox => LIFT_TARGET[2],
                    JacoTask::PickAndStack => STACK_TARGET[2] + 0.05,
                    _ => MOVE_TARGET[2] + CARRY_CLEARANCE,
                };
                let goal = [self.hold[0], self.hold[1], carry_z + offset[2]];
                if (tcp[2] - goal[2]).abs() < 0.01 {
                    self.go(Phase::Carry, tcp);
                }
                (goal, 1.0)
            }
            (_, Phase::Carry) => {
                if !held {
                    self.go(Phase::Approach, tcp);
                    return self.act(env);
                }
                let offset = [tcp[0] - obj[0], tcp[1] - obj[1], tcp[2] - obj[2]];
                let target = match self.task {
                    JacoTask::LiftBox => LIFT_TARGET,
                    JacoTask::PickAndStack => above(STACK_TARGET, 0.05),
                    _ => above(MOVE_TARGET, CARRY_CLEARANCE),
                };
                let goal = [
                    target[0] + offset[0],
                    target[1] + offset[1],
                    target[2] + offset[2],
                ];
                if distance(&obj, &target) < 0.005 && self.task != JacoTask::LiftBox {
                    self.go(Phase::Place, tcp);
                }
                (goal, 1.0)
            }
            (_, Phase::Place) => {
                let offset = [tcp[0] - obj[0], tcp[1] - obj[1], tcp[2] - obj[2]];
                let target = if self.task == JacoTask::PickAndStack {
                    STACK_TARGET
                } else {
                    MOVE_TARGET
                };
                let goal = [
                    target[0] + offset[0],
                    target[1] + offset[1],
                    target[2] + offset[2] + 0.002,
                ];
                (goal, 1.0)
            }
        };
        self.command(env, goal, fingers)
    }

    /// The action that moves the TCP toward `goal` (hand down, at the expert's yaw).
    fn command(&self, env: &JacoEnv, goal: [f64; 3], fingers: f64) -> [f32; 9] {
        let tcp = env.tcp();
        let mut v: [f64; 3] = std::array::from_fn(|i| POSITION_GAIN * (goal[i] - tcp[i]));
        let speed = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if speed > MAX_SPEED {
            v.iter_mut().for_each(|x| *x *= MAX_SPEED / speed);
        }
        let m = env.data().site_xmat()[env.ids().pinch_site];
        let e = orientation_error(&m, &down_rotation(self.yaw));
        let twist = [
            v[0],
            v[1],
            v[2],
            ORIENTATION_GAIN * e[0],
            ORIENTATION_GAIN * e[1],
            ORIENTATION_GAIN * e[2],
        ];
        let qdot = env.joint_velocities_for_twist(&twist, DAMPING);
        let scale = env.action_scale();
        let mut a: [f64; 6] = std::array::from_fn(|i| qdot[i] / scale[i]);
        let peak = a.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        if peak > 1.0 {
            a.iter_mut().for_each(|x| *x /= peak);
        }
        let mut action = [0.0f32; 9];
        for (o, x) in action.iter_mut().zip(a) {
            *o = x as f32;
        }
        for o in &mut action[6..] {
            *o = fingers as f32;
        }
        action
    }
}

/// One expert episode's outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertEpisode {
    /// Sum of the rewards.
    pub episode_return: f64,
    /// The success flag held at some step.
    pub success: bool,
    /// The first step at which it held.
    pub first_success_step: Option<u64>,
}

/// Plays one episode of the expert on `env` from `seed`.
pub fn run_episode(env: &mut JacoEnv, seed: u64) -> Result<ExpertEpisode, crate::env::EnvError> {
    use crate::env::Env;
    let mut expert = ScriptedExpert::new(env.task().task);
    env.reset(seed)?;
    let mut out = ExpertEpisode {
        episode_return: 0.0,
        success: false,
        first_success_step: None,
    };
    for step in 1..=env.episode_steps() {
        let action = expert.act(env);
        let t = env.step(&action)?;
        out.episode_return += t.reward;
        if t.success && !out.success {
            out.success = true;
            out.first_success_step = Some(step);
        }
        if t.last() {
            break;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grasp_yaw_lines_up_with_a_face() {
        let q = std::f64::consts::FRAC_PI_2;
        for yaw in [-3.0, -1.2, -0.5, 0.0, 0.3, 0.9, 2.0, 3.1] {
            let g = grasp_yaw(yaw);
            assert!(g > -q / 2.0 - 1e-12 && g <= q / 2.0 + 1e-12, "{yaw} -> {g}");
            let k = (yaw - g) / q;
            assert!((k - k.round()).abs() < 1e-9, "{yaw} -> {g}");
        }
        assert!((yaw_of_quat(super::super::yaw_quat(0.7)) - 0.7).abs() < 1e-12);
    }
}
