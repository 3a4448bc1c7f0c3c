//! The DeepMind Control tasks: per-domain initial-state randomisation, observations split
//! into proprio and privileged state, and rewards — each a transcription of the matching
//! `dm_control/suite/<domain>.py` of the dm-control 1.0.52 wheel (same draws from the same
//! NumPy stream, same arithmetic).

use std::f64::consts::PI;

use crate::rewards::{Sigmoid, tolerance, tolerance_gaussian};

/// Which suite task, with its parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TaskKind {
    /// cheetah-run.
    CheetahRun,
    /// walker-walk / walker-run: target speed 1 / 8.
    Walker {
        /// `_WALK_SPEED` or `_RUN_SPEED`.
        move_speed: f64,
    },
    /// reacher-easy: target radius 0.05.
    Reacher {
        /// `_BIG_TARGET`.
        target_size: f64,
    },
    /// cartpole-swingup (dense reward).
    CartpoleSwingup,
    /// ball_in_cup-catch.
    BallInCupCatch,
    /// quadruped-walk / quadruped-run: speed 0.5 / 5.
    Quadruped {
        /// `_WALK_SPEED` or `_RUN_SPEED`.
        desired_speed: f64,
    },
    /// humanoid-stand / walk / run: speed 0 / 1 / 10.
    Humanoid {
        /// `_STAND`, `_WALK_SPEED` or `_RUN_SPEED`.
        move_speed: f64,
    },
}

/// One registered task.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskDef {
    /// Registry name, `dmc/<domain>-<task>`.
    pub name: &'static str,
    /// The suite XML's file stem.
    pub domain: &'static str,
    /// Episode length in seconds (`_DEFAULT_TIME_LIMIT`).
    pub time_limit: f64,
    /// Control timestep in seconds (`_CONTROL_TIMESTEP`); `None`: one physics step.
    pub control_timestep: Option<f64>,
    /// The camera the agent sees through (0; quadruped 2).
    pub camera: u32,
    /// Task parameters.
    pub kind: TaskKind,
}

/// Every DMC task of TASKS.md.
pub const TASKS: &[TaskDef] = &[
    TaskDef {
        name: "dmc/cheetah-run",
        domain: "cheetah",
        time_limit: 10.0,
        control_timestep: None,
        camera: 0,
        kind: TaskKind::CheetahRun,
    },
    TaskDef {
        name: "dmc/walker-walk",
        domain: "walker",
        time_limit: 25.0,
        control_timestep: Some(0.025),
        camera: 0,
        kind: TaskKind::Walker { move_speed: 1.0 },
    },
    TaskDef {
        name: "dmc/walker-run",
        domain: "walker",
        time_limit: 25.0,
        control_timestep: Some(0.025),
        camera: 0,
        kind: TaskKind::Walker { move_speed: 8.0 },
    },
    TaskDef {
        name: "dmc/reacher-easy",
        domain: "reacher",
        time_limit: 20.0,
        control_timestep: None,
        camera: 0,
        kind: TaskKind::Reacher { target_size: 0.05 },
    },
    TaskDef {
        name: "dmc/cartpole-swingup",
        domain: "cartpole",
        time_limit: 10.0,
        control_timestep: None,
        camera: 0,
        kind: TaskKind::CartpoleSwingup,
    },
    TaskDef {
        name: "dmc/ball_in_cup-catch",
        domain: "ball_in_cup",
        time_limit: 20.0,
        control_timestep: Some(0.02),
        camera: 0,
        kind: TaskKind::BallInCupCatch,
    },
    TaskDef {
        name: "dmc/quadruped-walk",
        domain: "quadruped",
        time_limit: 20.0,
        control_timestep: Some(0.02),
        camera: 2,
        kind: TaskKind::Quadruped { desired_speed: 0.5 },
    },
    TaskDef {
        name: "dmc/quadruped-run",
        domain: "quadruped",
        time_limit: 20.0,
        control_timestep: Some(0.02),
        camera: 2,
        kind: TaskKind::Quadruped { desired_speed: 5.0 },
    },
    TaskDef {
        name: "dmc/humanoid-stand",
        domain: "humanoid",
        time_limit: 25.0,
        control_timestep: Some(0.025),
        camera: 0,
        kind: TaskKind::Humanoid { move_speed: 0.0 },
    },
    TaskDef {
        name: "dmc/humanoid-walk",
        domain: "humanoid",
        time_limit: 25.0,
        control_timestep: Some(0.025),
        camera: 0,
        kind: TaskKind::Humanoid { move_speed: 1.0 },
    },
    TaskDef {
        name: "dmc/humanoid-run",
        domain: "humanoid",
        time_limit: 25.0,
        control_timestep: Some(0.025),
        camera: 0,
        kind: TaskKind::Humanoid { move_speed: 10.0 },
    },
];

/// Looks a task up by registry name.
pub fn find_task(name: &str) -> Option<&'static TaskDef> {
    TASKS.iter().find(|t| t.name == name)
}

/// dm_control's `compute_n_steps`: physics steps per control step.
pub fn n_sub_steps(control_timestep: Option<f64>, physics_timestep: f64) -> Result<usize, String> {
    let Some(control) = control_timestep else {
        return Ok(1);
    };
    if control < physics_timestep {
        return Err(format!(
            "control timestep {control} is smaller than physics timestep {physics_timestep}"
        ));
    }
    let ratio = control / physics_timestep;
    if (ratio - ratio.round()).abs() > 1e-8 {
        return Err(format!(
            "control timestep {control} is not a multiple of physics timestep {physics_timestep}"
        ));
    }
    Ok(ratio.round() as usize)
}

/// The named values of one model that the task formulas read (indices resolved once).
#[derive(Debug, Clone, Default)]
pub struct Ids {
    /// `sensordata` address of `torso_subtreelinvel`.
    pub subtreelinvel: usize,
    /// `sensordata` address of quadruped's `velocimeter`.
    pub velocimeter: usize,
    /// Body ids.
    pub torso: usize,
    /// Humanoid head body.
    pub head: usize,
    /// Humanoid extremities in dm_control's order: left hand, left foot, right hand, right foot.
    pub extremities: [usize; 4],
    /// Ball body (ball_in_cup).
    pub ball_body: usize,
    /// Geom ids (reacher target and finger; ball_in_cup ball).
    pub target_geom: usize,
    /// Reacher finger geom.
    pub finger_geom: usize,
    /// Ball geom (ball_in_cup).
    pub ball_geom: usize,
    /// Target site (ball_in_cup).
    pub target_site: usize,
    /// Quadruped hinge joints' (qpos address, dof address), in joint order.
    pub hinges: Vec<(usize, usize)>,
    /// Quadruped gyro and accelerometer sensordata ranges, in sensor order.
    pub imu: Vec<(usize, usize)>,
    /// Quadruped force and torque sensordata ranges, in sensor order.
    pub force_torque: Vec<(usize, usize)>,
    /// Floor geoms (background for the segmentation pass).
    pub floors: Vec<i32>,
}

/// Read-only views of the simulation that the formulas need, in f64.
pub struct View<'a> {
    /// Generalised positions.
    pub qpos: &'a [f64],
    /// Generalised velocities.
    pub qvel: &'a [f64],
    /// Actuator activations.
    pub act: &'a [f64],
    /// Controls.
    pub ctrl: &'a [f64],
    /// Body positions.
    pub xpos: &'a [[f64; 3]],
    /// Body orientations, row-major.
    pub xmat: &'a [[f64; 9]],
    /// Geom positions.
    pub geom_xpos: &'a [[f64; 3]],
    /// Site positions.
    pub site_xpos: &'a [[f64; 3]],
    /// Sensor readings.
    pub sensordata: &'a [f64],
    /// Model geom sizes.
    pub geom_size: &'a [[f64; 3]],
    /// Model site sizes.
    pub site_size: &'a [[f64; 3]],
    /// Subtree centres of mass.
    pub subtree_com: &'a [[f64; 3]],
}

/// `v . R` with `R` the row-major 3x3 body frame (dm_control's `vec.dot(frame)`).
fn in_frame(v: [f64; 3], r: &[f64; 9]) -> [f64; 3] {
    [
        v[0] * r[0] + v[1] * r[3] + v[2] * r[6],
        v[0] * r[1] + v[1] * r[4] + v[2] * r[7],
        v[0] * r[2] + v[1] * r[5] + v[2] * r[8],
    ]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

impl TaskKind {
    /// Proprio and state sizes.
    pub fn sizes(&self, nq: usize, nv: usize, ids: &Ids, na: usize) -> (usize, usize) {
        match self {
            TaskKind::CheetahRun => (12, 5),
            TaskKind::Walker { .. } => (20, 4),
            TaskKind::Reacher { .. } => (4, 2),
            TaskKind::CartpoleSwingup => (2, 3),
            TaskKind::BallInCupCatch => (4, 4),
            TaskKind::Quadruped { .. } => {
                let imu: usize = ids.imu.iter().map(|r| r.1 - r.0).sum();
                let ft: usize = ids.force_torque.iter().map(|r| r.1 - r.0).sum();
                (2 * ids.hinges.len() + na, 3 + 1 + imu + ft)
            }
            TaskKind::Humanoid { .. } => ((nq - 7) + (nv - 6), 1 + 12 + 3 + 3 + 6),
        }
    }

    /// Fills the proprio and privileged state vectors (see TASKS.md for the split; together
    /// they are exactly dm_control's observation, in the order documented per arm).
    pub fn observe(&self, v: &View<'_>, ids: &Ids, proprio: &mut Vec<f64>, state: &mut Vec<f64>) {
        proprio.clear();
        state.clear();
        match self {
            TaskKind::CheetahRun => {
                // dm: position = qpos[1:] (rootz, rooty, 6 joints), velocity = qvel (9).
                proprio.extend_from_slice(&v.qpos[3..]);
                proprio.extend_from_slice(&v.qvel[3..]);
                state.extend_from_slice(&v.qpos[1..3]);
                state.extend_from_slice(&v.qvel[..3]);
            }
            TaskKind::Walker { .. } => {
                // dm: orientations (xx, xz of bodies 1..), height, velocity (9).
                for m in &v.xmat[1..] {
                    proprio.push(m[0]);
                    proprio.push(m[2]);
                }
                proprio.extend_from_slice(&v.qvel[3..]);
                state.push(v.xpos[ids.torso][2]);
                state.extend_from_slice(&v.qvel[..3]);
            }
            TaskKind::Reacher { .. } => {
                // dm: position (2), to_target (2), velocity (2).
                proprio.extend_from_slice(v.qpos);
                proprio.extend_from_slice(v.qvel);
                let t = v.geom_xpos[ids.target_geom];
                let f = v.geom_xpos[ids.finger_geom];
                state.push(t[0] - f[0]);
                state.push(t[1] - f[1]);
            }
            TaskKind::CartpoleSwingup => {
                // dm: position = (cart, pole zz, pole xz), velocity = (cart, pole).
                proprio.push(v.qpos[0]);
                proprio.push(v.qvel[0]);
                for m in &v.xmat[2..] {
                    state.push(m[8]);
                    state.push(m[2]);
                }
                state.extend_from_slice(&v.qvel[1..]);
            }
            TaskKind::BallInCupCatch => {
                // dm: position = (cup_x, cup_z, ball_x, ball_z), velocity likewise.
                proprio.extend_from_slice(&v.qpos[..2]);
                proprio.extend_from_slice(&v.qvel[..2]);
                state.extend_from_slice(&v.qpos[2..]);
                state.extend_from_slice(&v.qvel[2..]);
            }
            TaskKind::Quadruped { .. } => {
                // dm: egocentric_state = (hinge qpos, hinge qvel, act) → proprio;
                // torso_velocity, torso_upright, imu, force_torque → state.
                proprio.extend(ids.hinges.iter().map(|h| v.qpos[h.0]));
                proprio.extend(ids.hinges.iter().map(|h| v.qvel[h.1]));
                proprio.extend_from_slice(v.act);
                state.extend_from_slice(&v.sensordata[ids.velocimeter..ids.velocimeter + 3]);
                state.push(v.xmat[ids.torso][8]);
                for &(a, b) in &ids.imu {
                    state.extend_from_slice(&v.sensordata[a..b]);
                }
                for &(a, b) in &ids.force_torque {
                    state.extend(v.sensordata[a..b].iter().map(|x| x.asinh()));
                }
            }
            TaskKind::Humanoid { .. } => {
                // dm: joint_angles, head_height, extremities, torso_vertical, com_velocity,
                // velocity. Proprio: joint angles + joint velocities (qvel[6:]).
                proprio.extend_from_slice(&v.qpos[7..]);
                proprio.extend_from_slice(&v.qvel[6..]);
                state.push(v.xpos[ids.head][2]);
                let frame = &v.xmat[ids.torso];
                let torso = v.xpos[ids.torso];
                for &limb in &ids.extremities {
                    state.extend_from_slice(&in_frame(sub(v.xpos[limb], torso), frame));
                }
                state.extend_from_slice(&[frame[6], frame[7], frame[8]]);
                state.extend_from_slice(&v.sensordata[ids.subtreelinvel..ids.subtreelinvel + 3]);
                state.extend_from_slice(&v.qvel[..6]);
            }
        }
    }

    /// The task's reward at the current state.
    pub fn reward(&self, v: &View<'_>, ids: &Ids) -> f64 {
        let inf = f64::INFINITY;
        match *self {
            TaskKind::CheetahRun => {
                let speed = v.sensordata[ids.subtreelinvel];
                tolerance(speed, (10.0, inf), 10.0, Sigmoid::Linear, 0.0)
            }
            TaskKind::Walker { move_speed } => {
                let height = v.xpos[ids.torso][2];
                let standing = tolerance_gaussian(height, (1.2, inf), 1.2 / 2.0);
                let upright = (1.0 + v.xmat[ids.torso][8]) / 2.0;
                let stand_reward = (3.0 * standing + upright) / 4.0;
                if move_speed == 0.0 {
                    return stand_reward;
                }
                let vx = v.sensordata[ids.subtreelinvel];
                let move_reward = tolerance(
                    vx,
                    (move_speed, inf),
                    move_speed / 2.0,
                    Sigmoid::Linear,
                    0.5,
                );
                stand_reward * (5.0 * move_reward + 1.0) / 6.0
            }
            TaskKind::Reacher { .. } => {
                let radii = v.geom_size[ids.target_geom][0] + v.geom_size[ids.finger_geom][0];
                let t = v.geom_xpos[ids.target_geom];
                let f = v.geom_xpos[ids.finger_geom];
                let (dx, dy) = (t[0] - f[0], t[1] - f[1]);
                let dist = (dx * dx + dy * dy).sqrt();
                tolerance_gaussian(dist, (0.0, radii), 0.0)
            }
            TaskKind::CartpoleSwingup => {
                let poles = &v.xmat[2..];
                let upright: f64 =
                    poles.iter().map(|m| (m[8] + 1.0) / 2.0).sum::<f64>() / poles.len() as f64;
                let centered = (1.0 + tolerance_gaussian(v.qpos[0], (0.0, 0.0), 2.0)) / 2.0;
                let small_control = tolerance(v.ctrl[0], (0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0);
                let small_control = (4.0 + small_control) / 5.0;
                let small_velocity = v.qvel[1..]
                    .iter()
                    .map(|&w| tolerance_gaussian(w, (0.0, 0.0), 5.0))
                    .fold(inf, f64::min);
                let small_velocity = (1.0 + small_velocity) / 2.0;
                upright * small_control * small_velocity * centered
            }
            TaskKind::BallInCupCatch => {
                let target = v.site_xpos[ids.target_site];
                let ball = v.xpos[ids.ball_body];
                let size = v.site_size[ids.target_site];
                let ball_size = v.geom_size[ids.ball_geom][0];
                let inside_x = (target[0] - ball[0]).abs() < size[0] - ball_size;
                let inside_z = (target[2] - ball[2]).abs() < size[2] - ball_size;
                if inside_x && inside_z { 1.0 } else { 0.0 }
            }
            TaskKind::Quadruped { desired_speed } => {
                let vx = v.sensordata[ids.velocimeter];
                let move_reward = tolerance(
                    vx,
                    (desired_speed, inf),
                    desired_speed,
                    Sigmoid::Linear,
                    0.5,
                );
                quadruped_upright(v, ids) * move_reward
            }
            TaskKind::Humanoid { move_speed } => {
                let standing = tolerance_gaussian(v.xpos[ids.head][2], (1.4, inf), 1.4 / 4.0);
                let upright =
                    tolerance(v.xmat[ids.torso][8], (0.9, inf), 1.9, Sigmoid::Linear, 0.0);
                let stand_reward = standing * upright;
                let small_control: f64 = v
                    .ctrl
                    .iter()
                    .map(|&c| tolerance(c, (0.0, 0.0), 1.0, Sigmoid::Quadratic, 0.0))
                    .sum::<f64>()
                    / v.ctrl.len() as f64;
                let small_control = (4.0 + small_control) / 5.0;
                let com_vel = &v.sensordata[ids.subtreelinvel..ids.subtreelinvel + 3];
                if move_speed == 0.0 {
                    let dont_move = (tolerance_gaussian(com_vel[0], (0.0, 0.0), 2.0)
                        + tolerance_gaussian(com_vel[1], (0.0, 0.0), 2.0))
                        / 2.0;
                    small_control * stand_reward * dont_move
                } else {
                    let speed = (com_vel[0] * com_vel[0] + com_vel[1] * com_vel[1]).sqrt();
                    let mv = tolerance(speed, (move_speed, inf), move_speed, Sigmoid::Linear, 0.0);
                    let mv = (5.0 * mv + 1.0) / 6.0;
                    small_control * stand_reward * mv
                }
            }
        }
    }
}

/// quadruped's `_upright_reward(physics, deviation_angle=0)`.
fn quadruped_upright(v: &View<'_>, ids: &Ids) -> f64 {
    let deviation = (0.0f64).to_radians().cos();
    tolerance(
        v.xmat[ids.torso][8],
        (deviation, f64::INFINITY),
        1.0 + deviation,
        Sigmoid::Linear,
        0.0,
    )
}

/// `mju_axisAngle2Quat`.
pub fn axis_angle_quat(axis: [f64; 3], angle: f64) -> [f64; 4] {
    if angle == 0.0 {
        return [1.0, 0.0, 0.0, 0.0];
    }
    let s = (angle * 0.5).sin();
    [(angle * 0.5).cos(), axis[0] * s, axis[1] * s, axis[2] * s]
}

/// `np.linalg.norm` of a short vector.
pub fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// `unlimited hinge` range used by the randomiser.
pub const HINGE_RANGE: (f64, f64) = (-PI, PI);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registry_has_every_task_of_tasks_md() {
        for name in [
            "dmc/cheetah-run",
            "dmc/walker-walk",
            "dmc/walker-run",
            "dmc/reacher-easy",
            "dmc/cartpole-swingup",
            "dmc/ball_in_cup-catch",
            "dmc/quadruped-walk",
            "dmc/quadruped-run",
            "dmc/humanoid-stand",
            "dmc/humanoid-walk",
            "dmc/humanoid-run",
        ] {
            assert!(find_task(name).is_some(), "{name}");
        }
        assert!(find_task("dmc/cheetah-walk").is_none());
    }

    #[test]
    fn sub_steps_follow_compute_n_steps() {
        assert_eq!(n_sub_steps(Some(0.025), 0.0025), Ok(10));
        assert_eq!(n_sub_steps(None, 0.01), Ok(1));
        assert!(n_sub_steps(Some(0.001), 0.01).is_err());
        assert!(n_sub_steps(Some(0.015), 0.01).is_err());
    }

    #[test]
    fn frame_product_matches_numpy_dot() {
        // Identity frame leaves the vector; a 90-degree yaw rotates it.
        let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        assert_eq!(in_frame([1.0, 2.0, 3.0], &id), [1.0, 2.0, 3.0]);
        let yaw = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        assert_eq!(in_frame([1.0, 0.0, 0.0], &yaw), [0.0, -1.0, 0.0]);
    }
}
