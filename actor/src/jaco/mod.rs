//! The Jaco manipulation tasks of MERL (`jaco/<task>`, TASKS.md "Jaco manipulation suite"):
//! the Kinova Jaco arm and three-finger hand on a table, a 9-value velocity action, the
//! 42-value proprio vector, a privileged object/target state, the `front_close` camera,
//! randomised resets with the object settled on the table, staged rewards and a success
//! flag per step.
//!
//! - [`scene`]: the model (wheel files + the repo's arena MJCF).
//! - [`tasks`]: targets, staged rewards, success.
//! - [`kinematics`]: the pinch site's pose and Jacobian, and the reset's inverse kinematics.
//! - [`expert`]: the scripted expert that proves each task solvable.
//!
//! Stepping: physics timestep 0.002 s, 20 physics steps per control step (0.04 s), 250
//! control steps (10 s) per episode, then truncation (no terminal states). After the 20
//! steps `mj_forward` brings every derived quantity (site poses, sensors) up to date with
//! the state that the reward and the observation describe.
//!
//! Reset (from `RandomState(seed)`, in this order of draws): the finger closure
//! c ~ U(0, 1) (every finger at `0.15 + 1.2 c`, dm_control's `set_grasp`), the object's
//! x, y ~ U(-0.1, 0.1) and yaw ~ U(-pi, pi), the TCP's x, y ~ U(-0.1, 0.1), z ~ U(0.2, 0.4);
//! the arm joints are solved by inverse kinematics for that TCP pointing down (the pinch
//! site at dm_control's `DOWN_QUATERNION`). The object is then settled: the physics runs
//! with the arm and fingers held in place until the object is at rest on the table (or
//! 1 s passes), and the velocities are zeroed.

pub mod expert;
pub mod kinematics;
pub mod scene;
pub mod tasks;

use mmrl_shared::wire::{EnvSpec, EnvSpecParams, NO_IMAGE};
use mujoco_rs::prelude::*;
use serde::{Deserialize, Serialize};

use crate::env::{Env, EnvError, TimeStep, check_action};
use crate::render::{CameraRenderer, RenderConfig, apply_render_config, hwc_to_chw};
use crate::rng::RandomState;
use scene::{ARM_JOINTS, FINGER_JOINTS, PINCH_SITE, Prop};
pub use tasks::{JacoTask, JacoTaskDef, TASKS, find_task};
use tasks::{Reward, RewardInputs};

/// Physics steps per control step (0.04 s / 0.002 s).
pub const N_SUB_STEPS: usize = 20;
/// Control steps per episode (10 s).
pub const EPISODE_STEPS: u64 = 250;
/// Size of the proprio vector.
pub const PROPRIO_SIZE: usize = 42;
/// Size of the privileged state: object position (3), orientation quaternion (4), linear
/// velocity (3), target position (3; the object itself for reach-duplo).
pub const STATE_SIZE: usize = 13;
/// Action size: six arm joint velocities, three finger velocities.
pub const ACTION_SIZE: usize = 9;
/// TCP reset box (x, y, z lower and upper bounds).
pub const TCP_RESET_BOX: ([f64; 3], [f64; 3]) = ([-0.1, -0.1, 0.2], [0.1, 0.1, 0.4]);
/// Object reset square (x, y), half-width 0.1 around the origin.
pub const PROP_RESET_HALF_WIDTH: f64 = 0.1;
/// The object counts as settled when its speed is below this (m/s) ...
pub const SETTLED_SPEED: f64 = 1e-3;
/// ... and its angular speed below this (rad/s).
pub const SETTLED_ANGULAR_SPEED: f64 = 1e-2;
/// Longest settling, in physics steps (1 s).
pub const MAX_SETTLE_STEPS: usize = 500;

/// How a Jaco environment is built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct JacoConfig {
    /// Camera rendering settings (size 84x84, shadows, reflections, multisampling, camera;
    /// the camera defaults to `front_close`, camera 0).
    pub render: RenderConfig,
    /// Render a frame every step. Off: the task has no image modality (its spec's image is
    /// 0×0×0), no GL context is made and no frame is rendered, stored or sent (for
    /// state-only agents and benchmarks). Default on.
    pub pixels: bool,
}

impl Default for JacoConfig {
    fn default() -> Self {
        JacoConfig {
            render: RenderConfig::default(),
            pixels: true,
        }
    }
}

impl JacoConfig {
    /// No rendering (experts, physics tests, benchmarks of the physics).
    pub fn without_pixels() -> Self {
        JacoConfig {
            render: RenderConfig::default(),
            pixels: false,
        }
    }
}

/// Indices into the model, resolved once.
#[derive(Debug, Clone)]
pub struct JacoIds {
    /// qpos addresses of the six arm joints.
    pub arm_qpos: [usize; 6],
    /// dof addresses of the six arm joints.
    pub arm_dof: [usize; 6],
    /// Joint ids of the six arm joints.
    pub arm_joint: [usize; 6],
    /// qpos addresses of the three finger joints.
    pub finger_qpos: [usize; 3],
    /// dof addresses of the three finger joints.
    pub finger_dof: [usize; 3],
    /// Finger joint range (all three are equal).
    pub finger_range: [f64; 2],
    /// sensordata addresses of the arm joints' torque sensors (3 values each).
    pub torque_adr: [usize; 6],
    /// The pinch site (TCP).
    pub pinch_site: usize,
    /// qpos address of the object's free joint.
    pub prop_qpos: usize,
    /// dof address of the object's free joint.
    pub prop_dof: usize,
    /// The object's body.
    pub prop_body: usize,
    /// The site whose position is the object's centre (the duplo's bounding box), if not
    /// the body origin.
    pub prop_centre_site: Option<usize>,
    /// The object's body-origin height when it rests upright on the table.
    pub prop_rest_height: f64,
}

fn model_error(task: &str, message: impl std::fmt::Display) -> EnvError {
    EnvError::Model {
        task: task.to_string(),
        message: message.to_string(),
    }
}

fn id_of(model: &MjModel, task: &str, kind: MjtObjBase, name: &str) -> Result<usize, EnvError> {
    model
        .name_to_id(kind, name)
        .ok_or_else(|| model_error(task, format!("the model has no {kind:?} named {name}")))
}

fn resolve_ids(model: &MjModel, task: &str, prop: Prop) -> Result<JacoIds, EnvError> {
    let joint = |name: &str| id_of(model, task, MjtObjBase::mjOBJ_JOINT, name);
    let mut arm_joint = [0; 6];
    let mut arm_qpos = [0; 6];
    let mut arm_dof = [0; 6];
    let mut torque_adr = [0; 6];
    for (i, name) in ARM_JOINTS.iter().enumerate() {
        let j = joint(name)?;
        arm_joint[i] = j;
        arm_qpos[i] = model.jnt_qposadr()[j] as usize;
        arm_dof[i] = model.jnt_dofadr()[j] as usize;
        let s = id_of(
            model,
            task,
            MjtObjBase::mjOBJ_SENSOR,
            &format!("{name}_torque"),
        )?;
        torque_adr[i] = model.sensor_adr()[s] as usize;
    }
    let mut finger_qpos = [0; 3];
    let mut finger_dof = [0; 3];
    let mut finger_range = [0.0; 2];
    for (i, name) in FINGER_JOINTS.iter().enumerate() {
        let j = joint(name)?;
        finger_qpos[i] = model.jnt_qposadr()[j] as usize;
        finger_dof[i] = model.jnt_dofadr()[j] as usize;
        finger_range = model.jnt_range()[j];
    }
    let prop_joint = joint("prop_joint")?;
    let (prop_centre_site, prop_rest_height) = match prop {
        Prop::Duplo => (
            Some(id_of(
                model,
                task,
                MjtObjBase::mjOBJ_SITE,
                "duplo/bounding_box",
            )?),
            0.0,
        ),
        Prop::Box => (None, scene::BOX_HALF_SIZE),
    };
    Ok(JacoIds {
        arm_qpos,
        arm_dof,
        arm_joint,
        finger_qpos,
        finger_dof,
        finger_range,
        torque_adr,
        pinch_site: id_of(model, task, MjtObjBase::mjOBJ_SITE, PINCH_SITE)?,
        prop_qpos: model.jnt_qposadr()[prop_joint] as usize,
        prop_dof: model.jnt_dofadr()[prop_joint] as usize,
        prop_body: id_of(model, task, MjtObjBase::mjOBJ_BODY, "prop")?,
        prop_centre_site,
        prop_rest_height,
    })
}

/// The values a reset drew (for tests of the reset distribution).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResetDraw {
    /// Finger closure in [0, 1].
    pub finger_closure: f64,
    /// Object position (x, y) on the table.
    pub prop_xy: [f64; 2],
    /// Object yaw in radians.
    pub prop_yaw: f64,
    /// The TCP position asked of the inverse kinematics.
    pub tcp: [f64; 3],
    /// Physics steps the settling took.
    pub settle_steps: usize,
}

/// One Jaco task.
pub struct JacoEnv {
    def: &'static JacoTaskDef,
    data: MjData<Box<MjModel>>,
    ids: JacoIds,
    step_count: u64,
    needs_reset: bool,
    spec: EnvSpec,
    renderer: Option<CameraRenderer>,
    frame_hwc: Vec<u8>,
    action_scale: [f64; ACTION_SIZE],
    last_draw: Option<ResetDraw>,
}

impl std::fmt::Debug for JacoEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JacoEnv")
            .field("task", &self.def.name)
            .field("step", &self.step_count)
            .finish()
    }
}

impl JacoEnv {
    /// Builds the task named `name` (`jaco/<task>`).
    pub fn new(name: &str, config: &JacoConfig) -> Result<Self, EnvError> {
        let def = find_task(name).ok_or_else(|| EnvError::UnknownTask {
            name: name.to_string(),
            known: TASKS.iter().map(|t| t.name).collect::<Vec<_>>().join(", "),
        })?;
        let scene = def.task.scene();
        let mut model = scene::build_model(def.name, &scene)?;
        apply_render_config(&config.render, &mut model);
        let ids = resolve_ids(&model, def.name, scene.prop)?;
        let nu = model.ffi().nu as usize;
        if nu != ACTION_SIZE {
            return Err(model_error(
                def.name,
                format!("the scene has {nu} actuators, expected {ACTION_SIZE}"),
            ));
        }
        let mut action_scale = [0.0; ACTION_SIZE];
        for (scale, range) in action_scale.iter_mut().zip(model.actuator_ctrlrange()) {
            *scale = range[1];
        }
        let spec = EnvSpec::new(&EnvSpecParams {
            task: def.name,
            image: if config.pixels {
                (3, config.render.height, config.render.width)
            } else {
                NO_IMAGE
            },
            proprio_size: PROPRIO_SIZE as u32,
            state_size: STATE_SIZE as u32,
            action_low: &[-1.0; ACTION_SIZE],
            action_high: &[1.0; ACTION_SIZE],
            frame_stack: 1,
        })
        .map_err(|e| model_error(def.name, e))?;
        let camera = config.render.camera.unwrap_or(0);
        let renderer = if config.pixels {
            Some(CameraRenderer::new(&model, camera, &config.render)?)
        } else {
            None
        };
        let frame_hwc = vec![0; spec.frame_bytes()];
        Ok(JacoEnv {
            def,
            data: MjData::new(Box::new(model)),
            ids,
            step_count: 0,
            needs_reset: true,
            spec,
            renderer,
            frame_hwc,
            action_scale,
            last_draw: None,
        })
    }

    /// The task's registry entry.
    pub fn task(&self) -> &'static JacoTaskDef {
        self.def
    }

    /// The simulation (read-only).
    pub fn data(&self) -> &MjData<Box<MjModel>> {
        &self.data
    }

    /// The simulation, for tests that build hand-made states and for benchmarks.
    pub fn data_mut(&mut self) -> &mut MjData<Box<MjModel>> {
        &mut self.data
    }

    /// The renderer and the simulation together (for benchmarks' bare render loop).
    pub fn renderer_and_data(
        &mut self,
    ) -> (Option<&mut CameraRenderer>, &mut MjData<Box<MjModel>>) {
        (self.renderer.as_mut(), &mut self.data)
    }

    /// The model indices.
    pub fn ids(&self) -> &JacoIds {
        &self.ids
    }

    /// Control steps per episode.
    pub fn episode_steps(&self) -> u64 {
        EPISODE_STEPS
    }

    /// What the last reset drew.
    pub fn last_reset(&self) -> Option<ResetDraw> {
        self.last_draw
    }

    /// The actuator's control value for each action value 1 (the ranges are symmetric).
    pub fn action_scale(&self) -> &[f64; ACTION_SIZE] {
        &self.action_scale
    }

    /// The object's centre in world coordinates.
    pub fn prop_centre(&self) -> [f64; 3] {
        match self.ids.prop_centre_site {
            Some(site) => self.data.site_xpos()[site],
            None => self.data.xpos()[self.ids.prop_body],
        }
    }

    /// The object's orientation quaternion (w, x, y, z).
    pub fn prop_quat(&self) -> [f64; 4] {
        let q = &self.data.qpos()[self.ids.prop_qpos + 3..self.ids.prop_qpos + 7];
        [q[0], q[1], q[2], q[3]]
    }

    /// The TCP (pinch site) position.
    pub fn tcp(&self) -> [f64; 3] {
        self.data.site_xpos()[self.ids.pinch_site]
    }

    /// The target of the task (the object itself for reach-duplo).
    pub fn target(&self) -> [f64; 3] {
        self.def.task.target().unwrap_or_else(|| self.prop_centre())
    }

    /// What the reward reads, from the current (forwarded) state.
    pub fn reward_inputs(&self) -> RewardInputs {
        let m = self.data.site_xmat()[self.ids.pinch_site];
        RewardInputs {
            tcp: self.tcp(),
            obj: self.prop_centre(),
            hand_axis: [m[2], m[5], m[8]],
        }
    }

    /// The staged reward at the current state.
    pub fn reward_now(&self) -> Reward {
        tasks::reward(self.def.task, &self.reward_inputs())
    }

    /// Arm joint angles.
    pub fn arm_qpos(&self) -> [f64; 6] {
        self.ids.arm_qpos.map(|a| self.data.qpos()[a])
    }

    /// Finger joint angles.
    pub fn finger_qpos(&self) -> [f64; 3] {
        self.ids.finger_qpos.map(|a| self.data.qpos()[a])
    }

    /// Arm joint torques about their axes (the torque sensors projected on the joint axes).
    pub fn arm_torques(&self) -> [f64; 6] {
        let s = self.data.sensordata();
        let axes = self.data.model().jnt_axis();
        std::array::from_fn(|i| {
            let a = self.ids.torque_adr[i];
            let axis = axes[self.ids.arm_joint[i]];
            s[a] * axis[0] + s[a + 1] * axis[1] + s[a + 2] * axis[2]
        })
    }

    /// The 42-value proprio vector: per arm joint (sin, cos) (12), arm joint velocities (6),
    /// arm joint torques as `sign(t) ln(1 + |t|)` (6), finger angles (3) and velocities (3),
    /// pinch-site position (3) and rotation matrix, row-major (9).
    pub fn proprio(&self) -> Vec<f64> {
        let d = &self.data;
        let mut p = Vec::with_capacity(PROPRIO_SIZE);
        for q in self.arm_qpos() {
            p.push(q.sin());
            p.push(q.cos());
        }
        p.extend(self.ids.arm_dof.map(|a| d.qvel()[a]));
        p.extend(self.arm_torques().map(|t| t.signum() * t.abs().ln_1p()));
        p.extend(self.finger_qpos());
        p.extend(self.ids.finger_dof.map(|a| d.qvel()[a]));
        p.extend(self.tcp());
        p.extend(d.site_xmat()[self.ids.pinch_site]);
        p
    }

    /// The privileged state: object position, quaternion, linear velocity, target.
    pub fn state(&self) -> Vec<f64> {
        let mut s = Vec::with_capacity(STATE_SIZE);
        s.extend(self.prop_centre());
        s.extend(self.prop_quat());
        s.extend(&self.data.qvel()[self.ids.prop_dof..self.ids.prop_dof + 3]);
        s.extend(self.target());
        s
    }

    /// The object's linear and angular speed.
    pub fn prop_speeds(&self) -> (f64, f64) {
        let v = &self.data.qvel()[self.ids.prop_dof..self.ids.prop_dof + 6];
        let lin = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        let ang = (v[3] * v[3] + v[4] * v[4] + v[5] * v[5]).sqrt();
        (lin, ang)
    }

    /// Writes the arm joints, the fingers and the object pose, zeroes every velocity and
    /// forwards the model (for the reset and for hand-made test states).
    pub fn set_configuration(
        &mut self,
        arm: &[f64; 6],
        fingers: &[f64; 3],
        prop_pos: [f64; 3],
        prop_quat: [f64; 4],
    ) {
        let ids = self.ids.clone();
        let qpos = self.data.qpos_mut();
        for (a, q) in ids.arm_qpos.iter().zip(arm) {
            qpos[*a] = *q;
        }
        for (a, q) in ids.finger_qpos.iter().zip(fingers) {
            qpos[*a] = *q;
        }
        qpos[ids.prop_qpos..ids.prop_qpos + 3].copy_from_slice(&prop_pos);
        qpos[ids.prop_qpos + 3..ids.prop_qpos + 7].copy_from_slice(&prop_quat);
        self.data.qvel_mut().iter_mut().for_each(|v| *v = 0.0);
        self.data.ctrl_mut().iter_mut().for_each(|c| *c = 0.0);
        self.data.forward();
    }

    /// Runs the physics with the arm and the fingers held at their current angles until the
    /// object is at rest; returns the physics steps taken.
    fn settle(&mut self) -> usize {
        let arm = self.arm_qpos();
        let fingers = self.finger_qpos();
        let ids = self.ids.clone();
        let mut steps = 0;
        while steps < MAX_SETTLE_STEPS {
            self.data.step();
            steps += 1;
            let (qpos, qvel) = (
                ids.arm_qpos.iter().chain(&ids.finger_qpos),
                ids.arm_dof.iter().chain(&ids.finger_dof),
            );
            let held: Vec<(usize, f64)> = qpos
                .copied()
                .zip(arm.iter().chain(&fingers).copied())
                .collect();
            for (a, q) in held {
                self.data.qpos_mut()[a] = q;
            }
            for a in qvel {
                self.data.qvel_mut()[*a] = 0.0;
            }
            let (lin, ang) = self.prop_speeds();
            if steps >= 10 && lin < SETTLED_SPEED && ang < SETTLED_ANGULAR_SPEED {
                break;
            }
        }
        self.data.qvel_mut().iter_mut().for_each(|v| *v = 0.0);
        self.data.forward();
        steps
    }

    /// The time step after a reset or a step; `render`: with the camera frame (else an
    /// empty `frame`).
    fn time_step(
        &mut self,
        reward: &Reward,
        first: bool,
        truncated: bool,
        render: bool,
    ) -> Result<TimeStep, EnvError> {
        if self
            .data
            .qpos()
            .iter()
            .chain(self.data.qvel())
            .any(|v| !v.is_finite())
        {
            self.needs_reset = true;
            return Err(EnvError::Diverged("qpos/qvel", self.def.name.to_string()));
        }
        let (h, w) = (
            self.spec.image_height as usize,
            self.spec.image_width as usize,
        );
        let mut frame = if render {
            vec![0u8; 3 * h * w]
        } else {
            Vec::new()
        };
        if let Some(r) = self.renderer.as_mut().filter(|_| render) {
            r.render_hwc(&mut self.data, &mut self.frame_hwc)?;
            hwc_to_chw(&self.frame_hwc, h, w, &mut frame);
        }
        Ok(TimeStep {
            reward: if first { 0.0 } else { reward.total },
            discount: 1.0,
            first,
            terminal: false,
            truncated,
            success: reward.success,
            frame,
            proprio: self.proprio().iter().map(|&x| x as f32).collect(),
            state: self.state().iter().map(|&x| x as f32).collect(),
        })
    }
}

/// Rotation about z by `yaw` as a quaternion (w, x, y, z).
pub fn yaw_quat(yaw: f64) -> [f64; 4] {
    [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
}

impl Env for JacoEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        let seed32 = u32::try_from(seed).map_err(|_| EnvError::SeedTooLarge(seed))?;
        let mut rng = RandomState::new(seed32);
        let finger_closure = rng.random_sample();
        let h = PROP_RESET_HALF_WIDTH;
        let prop_xy = [rng.uniform(-h, h), rng.uniform(-h, h)];
        let prop_yaw = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
        let (lo, hi) = TCP_RESET_BOX;
        let tcp: [f64; 3] = std::array::from_fn(|i| rng.uniform(lo[i], hi[i]));
        self.data.reset();
        let [flo, fhi] = self.ids.finger_range;
        let fingers = [flo + (fhi - flo) * finger_closure; 3];
        let arm = kinematics::solve_tcp_pose(self, tcp, kinematics::down_rotation(0.0))
            .map_err(|e| model_error(self.def.name, e))?;
        let prop_pos = [prop_xy[0], prop_xy[1], self.ids.prop_rest_height + 5e-4];
        self.set_configuration(&arm, &fingers, prop_pos, yaw_quat(prop_yaw));
        let settle_steps = self.settle();
        // SAFETY: a plain scalar of mjData.
        unsafe { self.data.ffi_mut().time = 0.0 };
        self.last_draw = Some(ResetDraw {
            finger_closure,
            prop_xy,
            prop_yaw,
            tcp,
            settle_steps,
        });
        self.step_count = 0;
        self.needs_reset = false;
        let reward = self.reward_now();
        self.time_step(&reward, true, false, true)
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        self.step_rendering(action, true)
    }

    fn step_unseen(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        self.step_rendering(action, false)
    }
}

impl JacoEnv {
    /// One control step; the frame is rendered when `render` or when the episode ends.
    fn step_rendering(&mut self, action: &[f32], render: bool) -> Result<TimeStep, EnvError> {
        if self.needs_reset {
            return Err(EnvError::NeedsReset("before reset or after the last step"));
        }
        check_action(&self.spec, action)?;
        for ((c, a), s) in self
            .data
            .ctrl_mut()
            .iter_mut()
            .zip(action)
            .zip(self.action_scale)
        {
            *c = (*a as f64).clamp(-1.0, 1.0) * s;
        }
        for _ in 0..N_SUB_STEPS {
            self.data.step();
        }
        self.data.forward();
        let reward = self.reward_now();
        self.step_count += 1;
        let truncated = self.step_count >= EPISODE_STEPS;
        if truncated {
            self.needs_reset = true;
        }
        self.time_step(&reward, false, truncated, render || truncated)
    }
}
