//! DeepMind Control suite environments on mujoco-rs: the wheel's suite XMLs, dm_control's
//! stepping (its "legacy step": `mj_step2`, `mj_step` x (n-1), `mj_step1`, so that
//! position- and velocity-dependent fields are current when rewards are computed), its
//! resets (`mj_resetData` and `mj_forward` without actuation, the task's randomisation from
//! `RandomState(seed)`, then `mj_forward` without actuation again) and its time limits.

pub mod tasks;

use mmrl_shared::wire::{EnvSpec, EnvSpecParams, NO_IMAGE};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_editing::MjSpec;
use serde::{Deserialize, Serialize};

pub use mmrl_shared::config::env::DmcConfig;

use crate::env::{Env, EnvError, TimeStep, check_action};
use crate::render::{CameraRenderer, apply_render_config, hwc_to_chw};
use crate::rng::RandomState;
use tasks::{HINGE_RANGE, Ids, View, axis_angle_quat, norm};
pub use tasks::{TASKS, TaskDef, TaskKind, find_task};

/// The physics state that `set_physics_state` writes (and the CLI's `--init-state` reads).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PhysicsState {
    /// Generalised positions (nq values).
    pub qpos: Vec<f64>,
    /// Generalised velocities (nv values).
    pub qvel: Vec<f64>,
    /// Actuator activations (na values; omitted: zeros).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub act: Option<Vec<f64>>,
}

/// One DMC task.
pub struct DmcEnv {
    def: &'static TaskDef,
    data: MjData<Box<MjModel>>,
    ids: Ids,
    n_sub_steps: usize,
    step_limit: f64,
    step_count: u64,
    needs_reset: bool,
    spec: EnvSpec,
    renderer: Option<CameraRenderer>,
    frame_hwc: Vec<u8>,
    proprio: Vec<f64>,
    state: Vec<f64>,
}

impl std::fmt::Debug for DmcEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DmcEnv")
            .field("task", &self.def.name)
            .field("step", &self.step_count)
            .finish()
    }
}

fn model_error(task: &str, message: impl std::fmt::Display) -> EnvError {
    EnvError::Model {
        task: task.to_string(),
        message: message.to_string(),
    }
}

/// Loads the suite model of `def`, with quadruped's `make_model` edits.
pub fn load_model(def: &TaskDef) -> Result<MjModel, EnvError> {
    let dir = mmrl_shared::native::dm_control_dir().map_err(|e| model_error(def.name, e))?;
    let path = dir.join("suite").join(format!("{}.xml", def.domain));
    match def.kind {
        TaskKind::Quadruped { desired_speed } => {
            // quadruped.make_model(floor_size=_DEFAULT_TIME_LIMIT * speed): no walls, ball,
            // target, terrain or rangefinders.
            let mut spec = MjSpec::from_xml(&path)
                .map_err(|e| model_error(def.name, format!("{}: {e}", path.display())))?;
            let floor_size = def.time_limit * desired_speed;
            spec.geom_mut("floor")
                .ok_or_else(|| model_error(def.name, "no floor geom"))?
                .with_size([floor_size, floor_size, 0.5]);
            for wall in ["wall_px", "wall_py", "wall_nx", "wall_ny", "terrain"] {
                let geom = spec
                    .geom_mut(wall)
                    .ok_or_else(|| model_error(def.name, format!("no geom {wall}")))?;
                // SAFETY: the handle is dropped right after the deletion.
                unsafe { geom.delete() }.map_err(|e| model_error(def.name, e))?;
            }
            let ball = spec
                .body_mut("ball")
                .ok_or_else(|| model_error(def.name, "no ball body"))?;
            // SAFETY: as above.
            unsafe { ball.delete() }.map_err(|e| model_error(def.name, e))?;
            let target = spec
                .site_mut("target")
                .ok_or_else(|| model_error(def.name, "no target site"))?;
            // SAFETY: as above.
            unsafe { target.delete() }.map_err(|e| model_error(def.name, e))?;
            // The terrain's heightfield asset is unused without its geom; dropping it leaves
            // physics unchanged and keeps the renderer's heightfield uploads empty.
            if let Some(hfield) = spec.hfield_iter_mut().next() {
                // SAFETY: as above.
                unsafe { hfield.delete() }.map_err(|e| model_error(def.name, e))?;
            }
            while let Some(rf) = spec
                .sensor_iter_mut()
                .find(|s| s.type_() == MjtSensor::mjSENS_RANGEFINDER)
            {
                // SAFETY: one deletion per fresh iterator.
                unsafe { rf.delete() }.map_err(|e| model_error(def.name, e))?;
            }
            spec.compile().map_err(|e| model_error(def.name, e))
        }
        _ => MjModel::from_xml(&path)
            .map_err(|e| model_error(def.name, format!("{}: {e}", path.display()))),
    }
}

fn id_of(model: &MjModel, task: &str, kind: MjtObjBase, name: &str) -> Result<usize, EnvError> {
    model
        .name_to_id(kind, name)
        .ok_or_else(|| model_error(task, format!("the model has no {kind:?} named {name}")))
}

fn resolve_ids(model: &MjModel, def: &TaskDef) -> Result<Ids, EnvError> {
    let t = def.name;
    let sensor_adr = |name: &str| -> Result<usize, EnvError> {
        let id = id_of(model, t, MjtObjBase::mjOBJ_SENSOR, name)?;
        Ok(model.sensor_adr()[id] as usize)
    };
    let mut ids = Ids::default();
    for (g, geom_type) in model.geom_type().iter().enumerate() {
        if *geom_type == MjtGeomBase::mjGEOM_PLANE {
            ids.floors.push(g as i32);
        }
    }
    match def.kind {
        TaskKind::CheetahRun => ids.subtreelinvel = sensor_adr("torso_subtreelinvel")?,
        TaskKind::Walker { .. } => {
            ids.subtreelinvel = sensor_adr("torso_subtreelinvel")?;
            ids.torso = id_of(model, t, MjtObjBase::mjOBJ_BODY, "torso")?;
        }
        TaskKind::Reacher { .. } => {
            ids.target_geom = id_of(model, t, MjtObjBase::mjOBJ_GEOM, "target")?;
            ids.finger_geom = id_of(model, t, MjtObjBase::mjOBJ_GEOM, "finger")?;
        }
        TaskKind::CartpoleSwingup => {}
        TaskKind::BallInCupCatch => {
            ids.ball_body = id_of(model, t, MjtObjBase::mjOBJ_BODY, "ball")?;
            ids.ball_geom = id_of(model, t, MjtObjBase::mjOBJ_GEOM, "ball")?;
            ids.target_site = id_of(model, t, MjtObjBase::mjOBJ_SITE, "target")?;
        }
        TaskKind::Quadruped { .. } => {
            ids.torso = id_of(model, t, MjtObjBase::mjOBJ_BODY, "torso")?;
            ids.velocimeter = sensor_adr("velocimeter")?;
            for (j, jt) in model.jnt_type().iter().enumerate() {
                if *jt == MjtJoint::mjJNT_HINGE {
                    ids.hinges.push((
                        model.jnt_qposadr()[j] as usize,
                        model.jnt_dofadr()[j] as usize,
                    ));
                }
            }
            for (s, st) in model.sensor_type().iter().enumerate() {
                let adr = model.sensor_adr()[s] as usize;
                let range = (adr, adr + model.sensor_dim()[s] as usize);
                match *st {
                    MjtSensor::mjSENS_GYRO | MjtSensor::mjSENS_ACCELEROMETER => ids.imu.push(range),
                    MjtSensor::mjSENS_FORCE | MjtSensor::mjSENS_TORQUE => {
                        ids.force_torque.push(range)
                    }
                    _ => {}
                }
            }
        }
        TaskKind::Humanoid { .. } => {
            ids.subtreelinvel = sensor_adr("torso_subtreelinvel")?;
            ids.torso = id_of(model, t, MjtObjBase::mjOBJ_BODY, "torso")?;
            ids.head = id_of(model, t, MjtObjBase::mjOBJ_BODY, "head")?;
            let mut ext = [0; 4];
            for (slot, name) in
                ext.iter_mut()
                    .zip(["left_hand", "left_foot", "right_hand", "right_foot"])
            {
                *slot = id_of(model, t, MjtObjBase::mjOBJ_BODY, name)?;
            }
            ids.extremities = ext;
        }
    }
    Ok(ids)
}

impl DmcEnv {
    /// Builds the task named `name` (`dmc/<domain>-<task>`).
    pub fn new(name: &str, config: &DmcConfig) -> Result<Self, EnvError> {
        let def = find_task(name).ok_or_else(|| EnvError::UnknownTask {
            name: name.to_string(),
            known: TASKS.iter().map(|t| t.name).collect::<Vec<_>>().join(", "),
        })?;
        let mut model = load_model(def)?;
        apply_render_config(&config.render, &mut model);
        let ids = resolve_ids(&model, def)?;
        let timestep = model.opt().timestep;
        let n_sub_steps = tasks::n_sub_steps(def.control_timestep, timestep)
            .map_err(|e| model_error(def.name, e))?;
        // dm_control: time_limit / (physics timestep * n_sub_steps), compared as a float.
        let step_limit = def.time_limit / (timestep * n_sub_steps as f64);
        let f = model.ffi();
        let (nq, nv, nu, na) = (f.nq as usize, f.nv as usize, f.nu as usize, f.na as usize);
        let (proprio_size, state_size) = def.kind.sizes(nq, nv, &ids, na);
        let low: Vec<f32> = model
            .actuator_ctrlrange()
            .iter()
            .map(|r| r[0] as f32)
            .collect();
        let high: Vec<f32> = model
            .actuator_ctrlrange()
            .iter()
            .map(|r| r[1] as f32)
            .collect();
        debug_assert_eq!(low.len(), nu);
        let camera = config.render.camera.unwrap_or(def.camera);
        let spec = EnvSpec::new(&EnvSpecParams {
            task: def.name,
            image: if config.pixels {
                (3, config.render.height, config.render.width)
            } else {
                NO_IMAGE
            },
            proprio_size: proprio_size as u32,
            state_size: state_size as u32,
            action_low: &low,
            action_high: &high,
            frame_stack: 1,
        })
        .map_err(|e| model_error(def.name, e))?;
        let renderer = if config.pixels {
            Some(CameraRenderer::new(&model, camera, &config.render)?)
        } else {
            None
        };
        let frame_hwc = vec![0; spec.frame_bytes()];
        let data = MjData::new(Box::new(model));
        Ok(DmcEnv {
            def,
            data,
            ids,
            n_sub_steps,
            step_limit,
            step_count: 0,
            needs_reset: true,
            spec,
            renderer,
            frame_hwc,
            proprio: Vec::with_capacity(proprio_size),
            state: Vec::with_capacity(state_size),
        })
    }

    /// The task's registry entry.
    pub fn task(&self) -> &'static TaskDef {
        self.def
    }

    /// Physics steps per control step.
    pub fn n_sub_steps(&self) -> usize {
        self.n_sub_steps
    }

    /// Control steps per episode (dm_control's step limit, rounded up).
    pub fn episode_steps(&self) -> u64 {
        self.step_limit.ceil() as u64
    }

    /// The simulation (read-only).
    pub fn data(&self) -> &MjData<Box<MjModel>> {
        &self.data
    }

    /// The simulation, for the perturbation wrappers' segmentation pass and benchmarks.
    pub fn data_mut(&mut self) -> &mut MjData<Box<MjModel>> {
        &mut self.data
    }

    /// The renderer (none when pixels are off).
    pub fn renderer_mut(&mut self) -> Option<&mut CameraRenderer> {
        self.renderer.as_mut()
    }

    /// The renderer and the simulation together (for a second render pass).
    pub fn renderer_and_data(
        &mut self,
    ) -> (Option<&mut CameraRenderer>, &mut MjData<Box<MjModel>>) {
        (self.renderer.as_mut(), &mut self.data)
    }

    /// Floor geoms of the model (what the background perturbation replaces, with the sky).
    pub fn floor_geoms(&self) -> Vec<i32> {
        self.ids.floors.clone()
    }

    /// `Physics.after_reset`: `mj_forward` with actuation disabled.
    fn after_reset(&mut self) {
        let flag = MjtDisableBit::mjDSBL_ACTUATION as i32;
        let opt = self.data.model_opt_mut();
        let before = opt.disableflags;
        opt.disableflags |= flag;
        self.data.forward();
        self.data.model_opt_mut().disableflags = before;
    }

    /// dm_control's `Physics.reset()`: `mj_resetData`, then `mj_forward` with actuation
    /// disabled (so that a task stepping from here, like cheetah's settling, starts from
    /// computed position-dependent quantities).
    fn physics_reset(&mut self) {
        self.data.reset();
        self.after_reset();
    }

    /// dm_control's `Physics.step(n)` with `legacy_step`.
    fn physics_step(&mut self, n: usize) {
        if self.data.model().opt().integrator != MjtIntegrator::mjINT_RK4 as i32 {
            self.data.step2();
            for _ in 1..n {
                self.data.step();
            }
        } else {
            for _ in 0..n {
                self.data.step();
            }
        }
        self.data.step1();
    }

    /// `randomizers.randomize_limited_and_rotational_joints`.
    fn randomize_joints(&mut self, rng: &mut RandomState) {
        let model = self.data.model();
        let njnt = model.ffi().njnt as usize;
        let joints: Vec<(MjtJoint, bool, [f64; 2], usize)> = (0..njnt)
            .map(|j| {
                (
                    model.jnt_type()[j],
                    model.jnt_limited()[j],
                    model.jnt_range()[j],
                    model.jnt_qposadr()[j] as usize,
                )
            })
            .collect();
        let qpos = self.data.qpos_mut();
        for (jt, limited, [lo, hi], adr) in joints {
            match (limited, jt) {
                (true, MjtJoint::mjJNT_HINGE | MjtJoint::mjJNT_SLIDE) => {
                    qpos[adr] = rng.uniform(lo, hi)
                }
                (true, MjtJoint::mjJNT_BALL) => {
                    let mut axis = [
                        rng.standard_normal(),
                        rng.standard_normal(),
                        rng.standard_normal(),
                    ];
                    let n = norm(&axis);
                    axis.iter_mut().for_each(|a| *a /= n);
                    let angle = rng.random_sample() * hi;
                    qpos[adr..adr + 4].copy_from_slice(&axis_angle_quat(axis, angle));
                }
                (false, MjtJoint::mjJNT_HINGE) => {
                    qpos[adr] = rng.uniform(HINGE_RANGE.0, HINGE_RANGE.1)
                }
                (false, MjtJoint::mjJNT_BALL) => {
                    let mut q: Vec<f64> = (0..4).map(|_| rng.standard_normal()).collect();
                    let n = norm(&q);
                    q.iter_mut().for_each(|a| *a /= n);
                    qpos[adr..adr + 4].copy_from_slice(&q);
                }
                (false, MjtJoint::mjJNT_FREE) => {
                    let mut q: Vec<f64> = (0..4).map(|_| rng.random_sample()).collect();
                    let n = norm(&q);
                    q.iter_mut().for_each(|a| *a /= n);
                    qpos[adr + 3..adr + 7].copy_from_slice(&q);
                }
                _ => {}
            }
        }
    }

    fn qpos_adr(&self, joint: &str) -> Result<usize, EnvError> {
        let id = id_of(
            self.data.model(),
            self.def.name,
            MjtObjBase::mjOBJ_JOINT,
            joint,
        )?;
        Ok(self.data.model().jnt_qposadr()[id] as usize)
    }

    /// The task's `initialize_episode`, inside dm_control's `reset_context`.
    fn initialize_episode(&mut self, rng: &mut RandomState) -> Result<(), EnvError> {
        match self.def.kind {
            TaskKind::CheetahRun => {
                let model = self.data.model();
                let limited: Vec<(usize, [f64; 2])> = (0..model.ffi().njnt as usize)
                    .filter(|&j| model.jnt_limited()[j])
                    .map(|j| (j, model.jnt_range()[j]))
                    .collect();
                for (j, [lo, hi]) in limited {
                    self.data.qpos_mut()[j] = rng.uniform(lo, hi);
                }
                self.physics_step(200);
                // SAFETY: a plain scalar of mjData.
                unsafe { self.data.ffi_mut().time = 0.0 };
            }
            TaskKind::Walker { .. } => self.randomize_joints(rng),
            TaskKind::Reacher { target_size } => {
                let target = self.ids.target_geom;
                // SAFETY: only values of existing model arrays change, no sizes.
                unsafe { self.data.model_mut() }.geom_size_mut()[target][0] = target_size;
                self.randomize_joints(rng);
                let angle = rng.uniform(0.0, 2.0 * std::f64::consts::PI);
                let radius = rng.uniform(0.05, 0.20);
                // SAFETY: as above.
                let pos = &mut unsafe { self.data.model_mut() }.geom_pos_mut()[target];
                pos[0] = radius * angle.sin();
                pos[1] = radius * angle.cos();
            }
            TaskKind::CartpoleSwingup => {
                let nv = self.data.model().ffi().nv as usize;
                let slider = rng.standard_normal();
                let hinge = rng.standard_normal();
                let rest: Vec<f64> = (0..nv - 2).map(|_| rng.standard_normal()).collect();
                let qpos = self.data.qpos_mut();
                qpos[0] = 0.01 * slider;
                qpos[1] = std::f64::consts::PI + 0.01 * hinge;
                for (q, r) in qpos[2..].iter_mut().zip(rest) {
                    *q = 0.1 * r;
                }
                let vel: Vec<f64> = (0..nv).map(|_| 0.01 * rng.standard_normal()).collect();
                self.data.qvel_mut().copy_from_slice(&vel);
            }
            TaskKind::BallInCupCatch => {
                let (bx, bz) = (self.qpos_adr("ball_x")?, self.qpos_adr("ball_z")?);
                loop {
                    let x = rng.uniform(-0.2, 0.2);
                    let z = rng.uniform(0.2, 0.5);
                    self.data.qpos_mut()[bx] = x;
                    self.data.qpos_mut()[bz] = z;
                    self.after_reset();
                    if self.data.ncon() == 0 {
                        break;
                    }
                }
            }
            TaskKind::Quadruped { .. } => {
                let mut orientation: Vec<f64> = (0..4).map(|_| rng.standard_normal()).collect();
                let n = norm(&orientation);
                orientation.iter_mut().for_each(|a| *a /= n);
                // _find_non_contacting_height: raise the body until nothing touches.
                let root = self.qpos_adr("root")?;
                let mut z = 0.0;
                let mut attempts = 0;
                loop {
                    self.physics_reset();
                    let qpos = self.data.qpos_mut();
                    qpos[root..root + 3].copy_from_slice(&[0.0, 0.0, z]);
                    qpos[root + 3..root + 7].copy_from_slice(&orientation);
                    self.after_reset();
                    z += 0.01;
                    attempts += 1;
                    if self.data.ncon() == 0 {
                        break;
                    }
                    if attempts > 10_000 {
                        return Err(model_error(
                            self.def.name,
                            "no non-contacting height in 10000 attempts",
                        ));
                    }
                }
            }
            TaskKind::Humanoid { .. } => loop {
                self.randomize_joints(rng);
                self.after_reset();
                if self.data.ncon() == 0 {
                    break;
                }
            },
        }
        Ok(())
    }

    fn view(&self) -> View<'_> {
        let d = &self.data;
        let m = d.model();
        View {
            qpos: d.qpos(),
            qvel: d.qvel(),
            act: d.act(),
            ctrl: d.ctrl(),
            xpos: d.xpos(),
            xmat: d.xmat(),
            geom_xpos: d.geom_xpos(),
            site_xpos: d.site_xpos(),
            sensordata: d.sensordata(),
            geom_size: m.geom_size(),
            site_size: m.site_size(),
            subtree_com: d.subtree_com(),
        }
    }

    /// The reward at the current simulation state.
    pub fn reward(&self) -> f64 {
        self.def.kind.reward(&self.view(), &self.ids)
    }

    /// The proprio and privileged state vectors at the current simulation state, in f64.
    pub fn observation_f64(&self) -> (Vec<f64>, Vec<f64>) {
        let (mut p, mut s) = (Vec::new(), Vec::new());
        self.def
            .kind
            .observe(&self.view(), &self.ids, &mut p, &mut s);
        (p, s)
    }

    /// Writes the physics state as dm_control's `with physics.reset_context(): qpos[:] =
    /// ...; qvel[:] = ...` does: reset the data, set the state, `mj_forward` without
    /// actuation. The episode's step count is kept.
    pub fn set_physics_state(&mut self, state: &PhysicsState) -> Result<(), EnvError> {
        let f = self.data.model().ffi();
        let (nq, nv, na) = (f.nq as usize, f.nv as usize, f.na as usize);
        let check = |name: &str, values: &[f64], n: usize| -> Result<(), EnvError> {
            if values.len() != n {
                return Err(EnvError::BadState(format!(
                    "{name} has {} values, task {} needs {n}",
                    values.len(),
                    self.def.name
                )));
            }
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(EnvError::BadState(format!("{name}[{i}] is not finite")));
            }
            Ok(())
        };
        check("qpos", &state.qpos, nq)?;
        check("qvel", &state.qvel, nv)?;
        if let Some(act) = &state.act {
            check("act", act, na)?;
        }
        self.physics_reset();
        self.data.qpos_mut().copy_from_slice(&state.qpos);
        self.data.qvel_mut().copy_from_slice(&state.qvel);
        if let Some(act) = &state.act {
            self.data.act_mut().copy_from_slice(act);
        }
        self.after_reset();
        Ok(())
    }

    /// Sets the controls without stepping (for reward checks at a given state and action).
    pub fn set_control(&mut self, action: &[f32]) -> Result<(), EnvError> {
        check_action(&self.spec, action)?;
        for (c, a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *c = *a as f64;
        }
        Ok(())
    }

    /// Renders the current state into the frame buffer (H x W x 3).
    pub fn render_frame(&mut self) -> Result<&[u8], EnvError> {
        if let Some(r) = self.renderer.as_mut() {
            r.render_hwc(&mut self.data, &mut self.frame_hwc)?;
        }
        Ok(&self.frame_hwc)
    }

    /// One control step with an f64 action (no rendering, no observation): writes `ctrl`,
    /// steps the physics, counts the step. Returns (reward, truncated).
    fn advance(&mut self, action: &[f64]) -> (f64, bool) {
        self.data.ctrl_mut().copy_from_slice(action);
        self.physics_step(self.n_sub_steps);
        let reward = self.reward();
        self.step_count += 1;
        let truncated = self.step_count as f64 >= self.step_limit;
        if truncated {
            self.needs_reset = true;
        }
        (reward, truncated)
    }

    /// A control step with an f64 action, for exact comparisons with dm_control (whose
    /// actions are f64). Returns (reward, discount). Checks the size and finiteness.
    pub fn step_f64(&mut self, action: &[f64]) -> Result<(f64, f64), EnvError> {
        if self.needs_reset {
            return Err(EnvError::NeedsReset("before reset or after the last step"));
        }
        let as_f32: Vec<f32> = action.iter().map(|&a| a as f32).collect();
        check_action(&self.spec, &as_f32)?;
        if let Some(index) = action.iter().position(|a| !a.is_finite()) {
            return Err(EnvError::NonFiniteAction {
                index,
                value: action[index] as f32,
            });
        }
        let (reward, _) = self.advance(action);
        Ok((reward, 1.0))
    }

    /// The time step after a reset or a step; `render`: with the camera frame (else an
    /// empty `frame`).
    fn time_step(
        &mut self,
        reward: f64,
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
        let (mut proprio, mut state) = (
            std::mem::take(&mut self.proprio),
            std::mem::take(&mut self.state),
        );
        self.def
            .kind
            .observe(&self.view(), &self.ids, &mut proprio, &mut state);
        (self.proprio, self.state) = (proprio, state);
        let (h, w) = (
            self.spec.image_height as usize,
            self.spec.image_width as usize,
        );
        let mut frame = if render {
            vec![0u8; 3 * h * w]
        } else {
            Vec::new()
        };
        if render && self.renderer.is_some() {
            self.render_frame()?;
            hwc_to_chw(&self.frame_hwc, h, w, &mut frame);
        }
        Ok(TimeStep {
            reward,
            discount: 1.0,
            first,
            terminal: false,
            truncated,
            success: false,
            frame,
            proprio: self.proprio.iter().map(|&x| x as f32).collect(),
            state: self.state.iter().map(|&x| x as f32).collect(),
        })
    }
}

impl Env for DmcEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        let seed32 = u32::try_from(seed).map_err(|_| EnvError::SeedTooLarge(seed))?;
        let mut rng = RandomState::new(seed32);
        self.physics_reset();
        self.initialize_episode(&mut rng)?;
        self.after_reset();
        self.step_count = 0;
        self.needs_reset = false;
        self.time_step(0.0, true, false, true)
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        self.step_rendering(action, true)
    }

    fn step_unseen(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        self.step_rendering(action, false)
    }
}

impl DmcEnv {
    /// One control step; the frame is rendered when `render` or when the episode ends.
    fn step_rendering(&mut self, action: &[f32], render: bool) -> Result<TimeStep, EnvError> {
        if self.needs_reset {
            return Err(EnvError::NeedsReset("before reset or after the last step"));
        }
        check_action(&self.spec, action)?;
        let action: Vec<f64> = action.iter().map(|&a| a as f64).collect();
        let (reward, truncated) = self.advance(&action);
        self.time_step(reward, false, truncated, render || truncated)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distinct colours and spread of an H x W x 3 frame.
    fn colour_stats(hwc: &[u8]) -> (usize, f64) {
        let mut colours: Vec<[u8; 3]> = hwc.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
        let n = colours.len() as f64;
        let mean: f64 = hwc.iter().map(|&v| v as f64).sum::<f64>() / (n * 3.0);
        let var: f64 = hwc.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (n * 3.0);
        colours.sort();
        colours.dedup();
        (colours.len(), var.sqrt())
    }

    /// The foundation's smoke test: a DMC model loaded, stepped and rendered 84x84, and the
    /// image is neither blank nor uniform.
    #[test]
    fn cheetah_loads_steps_and_renders_a_real_image() {
        let mut env = DmcEnv::new("dmc/cheetah-run", &DmcConfig::with_pixels()).unwrap();
        let first = env.reset(0).unwrap();
        assert!(first.first && !first.last());
        let t = env.step(&[0.5; 6]).unwrap();
        assert_eq!(t.frame.len(), 3 * 84 * 84);
        let hwc = crate::render::chw_to_hwc(&t.frame, 84, 84);
        let (distinct, spread) = colour_stats(&hwc);
        assert!(distinct > 50, "only {distinct} colours");
        assert!(spread > 10.0, "pixel spread {spread}");
        assert_eq!(t.proprio.len(), 12);
        assert_eq!(t.state.len(), 5);
    }

    /// One frame per domain: not blank, not uniform, and the same bits for the same seed.
    #[test]
    fn every_domain_renders_a_real_deterministic_image() {
        for name in [
            "dmc/walker-walk",
            "dmc/reacher-easy",
            "dmc/cartpole-swingup",
            "dmc/ball_in_cup-catch",
            "dmc/quadruped-walk",
            "dmc/humanoid-walk",
        ] {
            let mut env = DmcEnv::new(name, &DmcConfig::with_pixels()).unwrap();
            let n = env.spec().action_size as usize;
            let mut frame = |seed| {
                env.reset(seed).unwrap();
                env.step(&vec![0.2; n]).unwrap().frame
            };
            let f = frame(4);
            let (distinct, spread) = colour_stats(&crate::render::chw_to_hwc(&f, 84, 84));
            assert!(
                distinct > 30 && spread > 8.0,
                "{name}: {distinct} colours, spread {spread}"
            );
            assert_ne!(f, frame(5), "{name}: another seed, another frame");
            assert_eq!(f, frame(4), "{name}: same seed, same frame");
        }
    }

    #[test]
    fn without_pixels_the_task_has_no_image_and_its_steps_no_frame() {
        use crate::wrappers::FrameStack;
        let env = DmcEnv::new("dmc/cartpole-swingup", &DmcConfig::without_pixels()).unwrap();
        let mut env = env;
        assert!(env.renderer_mut().is_none(), "no GL context");
        let mut stacked = FrameStack::new(env, 3).unwrap();
        let spec = *stacked.spec();
        assert!(!spec.has_image() && spec.frame_stack == 3, "{spec}");
        assert_eq!(
            spec.step_layout().total,
            4 * (spec.proprio_size + spec.state_size + spec.action_size) as usize
        );
        let first = stacked.reset(1).unwrap();
        let next = stacked.step(&[0.5]).unwrap();
        assert!(first.frame.is_empty() && next.frame.is_empty());
        assert!(stacked.stacked().is_empty(), "an empty stack of no frames");
        assert_eq!(next.proprio.len(), spec.proprio_size as usize);
    }

    #[test]
    fn action_repeat_on_a_real_task_sums_the_single_steps() {
        use crate::wrappers::ActionRepeat;
        let mut single = DmcEnv::new("dmc/walker-run", &DmcConfig::without_pixels()).unwrap();
        let mut repeated = ActionRepeat::new(
            DmcEnv::new("dmc/walker-run", &DmcConfig::without_pixels()).unwrap(),
            2,
        )
        .unwrap();
        single.reset(9).unwrap();
        repeated.reset(9).unwrap();
        for i in 0..5 {
            let a = [0.1 * i as f32; 6];
            let r1 = single.step(&a).unwrap().reward;
            let last = single.step(&a).unwrap();
            let t = repeated.step(&a).unwrap();
            assert_eq!(t.reward, r1 + last.reward);
            assert_eq!(t.proprio, last.proprio);
        }
    }

    #[test]
    fn every_task_resets_and_steps_with_dm_control_sizes() {
        // (task, proprio + state = dm_control's observation size, action size, sub-steps)
        let want = [
            ("dmc/cheetah-run", 17, 6, 1),
            ("dmc/walker-walk", 24, 6, 10),
            ("dmc/walker-run", 24, 6, 10),
            ("dmc/reacher-easy", 6, 2, 1),
            ("dmc/cartpole-swingup", 5, 1, 1),
            ("dmc/ball_in_cup-catch", 8, 2, 10),
            ("dmc/quadruped-walk", 78, 12, 4),
            ("dmc/quadruped-run", 78, 12, 4),
            ("dmc/humanoid-stand", 67, 21, 5),
            ("dmc/humanoid-walk", 67, 21, 5),
            ("dmc/humanoid-run", 67, 21, 5),
        ];
        for (name, obs, act, sub) in want {
            let mut env = DmcEnv::new(name, &DmcConfig::without_pixels()).unwrap();
            let spec = *env.spec();
            assert_eq!(
                (spec.proprio_size + spec.state_size) as usize,
                obs,
                "{name}"
            );
            assert_eq!(spec.action_size as usize, act, "{name}");
            assert_eq!(env.n_sub_steps(), sub, "{name}");
            assert_eq!(env.episode_steps(), 1000, "{name}");
            env.reset(1).unwrap();
            let t = env.step(&vec![0.1; act]).unwrap();
            assert!(
                t.reward.is_finite() && (0.0..=1.0).contains(&t.reward),
                "{name}: {}",
                t.reward
            );
            assert_eq!(t.proprio.len() + t.state.len(), obs, "{name}");
        }
    }

    #[test]
    fn same_seed_same_episode_bit_for_bit_other_seed_differs() {
        let run = |seed| {
            let mut env = DmcEnv::new("dmc/walker-walk", &DmcConfig::without_pixels()).unwrap();
            let mut out = vec![env.reset(seed).unwrap()];
            for i in 0..20 {
                let a: Vec<f32> = (0..6).map(|j| ((i * 7 + j) as f32 * 0.37).sin()).collect();
                out.push(env.step(&a).unwrap());
            }
            out
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3)[0].proprio, run(4)[0].proprio);
    }

    #[test]
    fn episodes_truncate_at_the_time_limit() {
        let mut env = DmcEnv::new("dmc/cartpole-swingup", &DmcConfig::without_pixels()).unwrap();
        env.reset(0).unwrap();
        for i in 1..=1000 {
            let t = env.step(&[0.0]).unwrap();
            assert_eq!(t.truncated, i == 1000, "step {i}");
            assert!(!t.terminal);
            assert_eq!(t.discount, 1.0);
        }
        assert!(matches!(env.step(&[0.0]), Err(EnvError::NeedsReset(_))));
        env.reset(1).unwrap();
        assert!(env.step(&[0.0]).is_ok());
    }

    #[test]
    fn bad_inputs_get_clear_errors() {
        let e = DmcEnv::new("dmc/cheetah-fly", &DmcConfig::without_pixels()).unwrap_err();
        assert!(
            e.to_string().contains("unknown task \"dmc/cheetah-fly\"")
                && e.to_string().contains("dmc/cheetah-run"),
            "{e}"
        );
        let mut env = DmcEnv::new("dmc/reacher-easy", &DmcConfig::without_pixels()).unwrap();
        assert!(matches!(
            env.step(&[0.0, 0.0]),
            Err(EnvError::NeedsReset(_))
        ));
        env.reset(0).unwrap();
        let e = env.step(&[0.0]).unwrap_err();
        assert!(e.to_string().contains("expects 2"), "{e}");
        let e = env.step(&[0.0, f32::INFINITY]).unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
        let e = env
            .set_physics_state(&PhysicsState {
                qpos: vec![0.0; 3],
                qvel: vec![0.0; 2],
                act: None,
            })
            .unwrap_err();
        assert!(
            e.to_string().contains("qpos has 3 values") && e.to_string().contains("needs 2"),
            "{e}"
        );
        let e = env
            .set_physics_state(&PhysicsState {
                qpos: vec![0.0, f64::NAN],
                qvel: vec![0.0; 2],
                act: None,
            })
            .unwrap_err();
        assert!(e.to_string().contains("qpos[1] is not finite"), "{e}");
        assert!(matches!(env.reset(1 << 40), Err(EnvError::SeedTooLarge(_))));
    }

    #[test]
    fn config_defaults_render_pixels_and_refuse_unknown_keys() {
        assert!(DmcConfig::default().pixels);
        let c: DmcConfig = toml::from_str("[render]\nheight = 64\nwidth = 64\n").unwrap();
        assert!(c.pixels);
        assert_eq!(c.render.height, 64);
        let c: DmcConfig = toml::from_str("pixels = false").unwrap();
        assert!(!c.pixels);
        assert!(toml::from_str::<DmcConfig>("pixel = false").is_err());
    }

    #[test]
    fn quadruped_model_has_the_make_model_edits() {
        let env = DmcEnv::new("dmc/quadruped-run", &DmcConfig::without_pixels()).unwrap();
        let m = env.data().model();
        assert!(m.name_to_id(MjtObjBase::mjOBJ_BODY, "ball").is_none());
        assert!(m.name_to_id(MjtObjBase::mjOBJ_GEOM, "wall_px").is_none());
        assert!(m.name_to_id(MjtObjBase::mjOBJ_GEOM, "terrain").is_none());
        assert!(!m.sensor_type().contains(&MjtSensor::mjSENS_RANGEFINDER));
        let floor = m.name_to_id(MjtObjBase::mjOBJ_GEOM, "floor").unwrap();
        assert_eq!(m.geom_size()[floor][0], 100.0);
        assert_eq!(m.ffi().nhfield, 0);
    }
}
