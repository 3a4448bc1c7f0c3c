//! Assembly of the Jaco table scene through MuJoCo's model editor (`MjSpec`): the wheel's
//! `third_party/kinova/jaco_arm.xml` with `jaco_hand.xml` attached at its `wristsite`, the
//! arm mounted at (0, 0.4, 0) on a table arena that this file owns (dm_control's
//! `manipulation/shared/arenas.py` `Standard` arena: checker plane, skybox, one light), the
//! `front_close` camera, the velocity actuators and joint torque sensors that dm_control's
//! `JacoArm` / `JacoHand` add in Python, and each task's own objects (the wheel's
//! `entities/props/duplo/duplo2x4.xml`, a box, a target marker, a cylinder, an obstacle).
//!
//! No file of the wheel is copied: the wheel's files are read from
//! [`mmrl_shared::native::dm_control_dir`] at run time and combined with the MJCF text below.

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_editing::MjSpec;

use crate::env::EnvError;

/// Velocity-actuator gain of the six arm joints (`jaco_arm.py` `_VELOCITY_GAIN`).
pub const ARM_VELOCITY_GAIN: f64 = 500.0;
/// Velocity limit of joints 1-3 in rad/s (36 deg/s).
pub const LARGE_JOINT_MAX_VELOCITY: f64 = 36.0 * std::f64::consts::PI / 180.0;
/// Velocity limit of joints 4-6 in rad/s (48 deg/s).
pub const SMALL_JOINT_MAX_VELOCITY: f64 = 48.0 * std::f64::consts::PI / 180.0;
/// Torque limit of joints 1-3 in N m.
pub const LARGE_JOINT_MAX_TORQUE: f64 = 30.5;
/// Torque limit of joints 4-6 in N m.
pub const SMALL_JOINT_MAX_TORQUE: f64 = 6.8;
/// Finger velocity-actuator gain (`jaco_hand.py`).
pub const FINGER_VELOCITY_GAIN: f64 = 10.0;
/// Finger control limit in rad/s.
pub const FINGER_MAX_VELOCITY: f64 = 5.0;
/// Finger force limit.
pub const FINGER_MAX_FORCE: f64 = 1.0;
/// Where the arm's base stands (`robots.ARM_OFFSET`).
pub const ARM_OFFSET: [f64; 3] = [0.0, 0.4, 0.0];
/// Half-size of the box of move, lift, push and stack, in metres.
pub const BOX_HALF_SIZE: f64 = 0.025;
/// Mass of the box in kg.
pub const BOX_MASS: f64 = 0.1;
/// Radius of the push task's occluding disk. The disk is an occluder: it is drawn but
/// collides with nothing (contype and conaffinity 0). TASKS.md gives it only the role of
/// hiding part of the workspace from the camera (seen from `front_close` it hides the back
/// of the box's spawn square, y from about 0.03 to 0.23); as a solid it would make the task
/// unsolvable with the hand pointing down (the vertical reward term) whenever the box starts
/// under it, since the hand reaches about 0.2 m above the TCP.
pub const OBSTACLE_RADIUS: f64 = 0.085;
/// Height of the occluding disk's centre over the table.
pub const OBSTACLE_HEIGHT: f64 = 0.135;
/// Radius of the stack task's cylinder.
pub const CYLINDER_RADIUS: f64 = 0.03;
/// Half-height of the stack task's cylinder (it stands 8 cm tall).
pub const CYLINDER_HALF_HEIGHT: f64 = 0.04;
/// Where the stack task's cylinder stands on the table (x, y), clear of the box's spawn
/// square (the box's reach from the square's edge is at most 0.1 + 0.036 m).
pub const CYLINDER_XY: [f64; 2] = [0.2, 0.0];
/// Names of the six arm joints (and of their actuators), after the arm's `arm/` prefix.
pub const ARM_JOINTS: [&str; 6] = [
    "arm/joint_1",
    "arm/joint_2",
    "arm/joint_3",
    "arm/joint_4",
    "arm/joint_5",
    "arm/joint_6",
];
/// Names of the three finger joints, after the `arm/` and `hand/` prefixes.
pub const FINGER_JOINTS: [&str; 3] = [
    "arm/hand/finger_1",
    "arm/hand/finger_2",
    "arm/hand/finger_3",
];
/// The tool centre point (dm_control's `use_pinch_site_as_tcp=True`).
pub const PINCH_SITE: &str = "arm/hand/pinchsite";

/// The object a task manipulates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prop {
    /// The wheel's 2x4 duplo brick (red, as dm_control's `Duplo` default colour).
    Duplo,
    /// A box of half-size [`BOX_HALF_SIZE`] and mass [`BOX_MASS`].
    Box,
}

/// What a task adds to the common scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneSpec {
    /// The manipulated object.
    pub prop: Prop,
    /// A visible target marker at this position (none for reach).
    pub target_marker: Option<[f64; 3]>,
    /// Add the occluding disk of push-box-with-obstacle.
    pub obstacle: bool,
    /// Add the stack task's cylinder.
    pub cylinder: bool,
}

fn model_error(task: &str, message: impl std::fmt::Display) -> EnvError {
    EnvError::Model {
        task: task.to_string(),
        message: message.to_string(),
    }
}

/// The arena, camera, actuators, sensors and task objects, in MJCF.
fn arena_xml(scene: &SceneSpec) -> String {
    let mut objects = String::new();
    match scene.prop {
        Prop::Duplo => objects.push_str(r#"<body name="prop"><freejoint name="prop_joint"/></body>"#),
        Prop::Box => objects.push_str(&format!(
            r#"<body name="prop"><freejoint name="prop_joint"/><geom name="box" type="box" size="{h} {h} {h}" mass="{BOX_MASS}" rgba="0.85 0.2 0.15 1" condim="4" friction="1 0.005 0.0001" solimp="0.99 0.999 0.001" solref="0.01 1"/></body>"#,
            h = BOX_HALF_SIZE
        )),
    }
    objects.push_str(r#"<site name="prop_home" pos="0 0 0" size="0.001" group="3"/>"#);
    if let Some([x, y, z]) = scene.target_marker {
        objects.push_str(&format!(
            r#"<site name="target" type="sphere" pos="{x} {y} {z}" size="0.012" rgba="0.1 0.9 0.2 0.6"/>"#
        ));
    }
    if scene.obstacle {
        objects.push_str(&format!(
            r#"<geom name="obstacle" type="cylinder" pos="0 0 {OBSTACLE_HEIGHT}" size="{OBSTACLE_RADIUS} 0.004" rgba="0.95 0.85 0.3 1" contype="0" conaffinity="0"/>"#
        ));
    }
    if scene.cylinder {
        let [x, y] = CYLINDER_XY;
        objects.push_str(&format!(
            r#"<geom name="cylinder" type="cylinder" pos="{x} {y} {CYLINDER_HALF_HEIGHT}" size="{CYLINDER_RADIUS} {CYLINDER_HALF_HEIGHT}" rgba="0.2 0.45 0.85 1" condim="4"/>"#
        ));
    }
    let mut actuators = String::new();
    for (i, joint) in ARM_JOINTS.iter().enumerate() {
        let (v, t) = if i < 3 {
            (LARGE_JOINT_MAX_VELOCITY, LARGE_JOINT_MAX_TORQUE)
        } else {
            (SMALL_JOINT_MAX_VELOCITY, SMALL_JOINT_MAX_TORQUE)
        };
        actuators.push_str(&format!(
            r#"<velocity name="{joint}" joint="{joint}" kv="{ARM_VELOCITY_GAIN}" ctrllimited="true" ctrlrange="{lo} {v}" forcelimited="true" forcerange="{tlo} {t}"/>"#,
            lo = -v,
            tlo = -t
        ));
    }
    for joint in FINGER_JOINTS {
        actuators.push_str(&format!(
            r#"<velocity name="{joint}" joint="{joint}" kv="{FINGER_VELOCITY_GAIN}" ctrllimited="true" ctrlrange="{lo} {FINGER_MAX_VELOCITY}" forcelimited="true" forcerange="{flo} {FINGER_MAX_FORCE}"/>"#,
            lo = -FINGER_MAX_VELOCITY,
            flo = -FINGER_MAX_FORCE
        ));
    }
    let mut sensors = String::new();
    for joint in ARM_JOINTS {
        sensors.push_str(&format!(
            r#"<torque name="{joint}_torque" site="{joint}_site"/>"#
        ));
    }
    let [ax, ay, az] = ARM_OFFSET;
    format!(
        r#"<mujoco model="mmrl_jaco_table">
  <compiler angle="radian" boundmass="1e-5" boundinertia="1e-11"/>
  <option timestep="0.002" cone="elliptic" noslip_iterations="5" noslip_tolerance="0">
    <flag nativeccd="disable" multiccd="disable"/>
  </option>
  <visual>
    <map znear="0.01"/>
    <headlight diffuse=".6 .6 .6" ambient=".3 .3 .3" specular="0 0 0"/>
  </visual>
  <statistic center="0 0 0"/>
  <asset>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1="0.4 0.6 0.8" rgb2="0 0 0" width="100" height="100"/>
    <texture name="table" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3" width="300" height="300" mark="edge" markrgb="0.8 0.8 0.8"/>
    <material name="table" texture="table" texrepeat="5 5" texuniform="true" reflectance="0.2"/>
  </asset>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" diffuse="0.7 0.7 0.7" specular="0.3 0.3 0.3" directional="false" castshadow="true"/>
    <geom name="table" type="plane" size="1 1 0.1" material="table" friction="0.4" solimp="0.95 0.99 0.001" solref="0.002 1"/>
    <camera name="front_close" pos="0 -0.6 0.75" xyaxes="1 0 0 0 0.7 0.75"/>
    <frame name="arm_mount" pos="{ax} {ay} {az}"/>
    {objects}
  </worldbody>
  <actuator>{actuators}</actuator>
  <sensor>{sensors}</sensor>
</mujoco>"#
    )
}

/// Builds and compiles the scene of one task.
pub fn build_model(task: &str, scene: &SceneSpec) -> Result<MjModel, EnvError> {
    let dir = mmrl_shared::native::dm_control_dir().map_err(|e| model_error(task, e))?;
    let kinova = dir.join("third_party").join("kinova");
    let load = |path: std::path::PathBuf| {
        MjSpec::from_xml(&path).map_err(|e| model_error(task, format!("{}: {e}", path.display())))
    };
    let mut arm = load(kinova.join("jaco_arm.xml"))?;
    let mut hand = load(kinova.join("jaco_hand.xml"))?;
    // dm_control's `_add_torque_sensor`: a site in the body that holds each joint.
    // Named `joint_<i>_site` here, `arm/joint_<i>_site` after the attachment.
    for i in 1..=ARM_JOINTS.len() {
        let body = format!("b_{i}");
        let b = arm
            .body_mut(&body)
            .ok_or_else(|| model_error(task, format!("jaco_arm.xml has no body {body}")))?;
        b.add_site()
            .with_name(&format!("joint_{i}_site"))
            .with_size([1e-3, 0.0, 0.0])
            .with_group(4);
    }
    arm.site_mut("wristsite")
        .ok_or_else(|| model_error(task, "jaco_arm.xml has no site wristsite"))?
        .attach_by_deep_copy(&mut hand, "hand/", "")
        .map_err(|e| model_error(task, format!("attaching the hand: {e}")))?;
    let mut world = MjSpec::from_xml_string(&arena_xml(scene))
        .map_err(|e| model_error(task, format!("scene MJCF: {e}")))?;
    world
        .frame_mut("arm_mount")
        .ok_or_else(|| model_error(task, "no arm_mount frame"))?
        .attach_by_deep_copy(&mut arm, "arm/", "")
        .map_err(|e| model_error(task, format!("attaching the arm: {e}")))?;
    if scene.prop == Prop::Duplo {
        let path = dir
            .join("entities")
            .join("props")
            .join("duplo")
            .join("duplo2x4.xml");
        let mut duplo = load(path)?;
        world
            .body_mut("prop")
            .ok_or_else(|| model_error(task, "no prop body"))?
            .attach_by_deep_copy(&mut duplo, "duplo/", "")
            .map_err(|e| model_error(task, format!("attaching the duplo: {e}")))?;
    }
    let mut model = world
        .compile()
        .map_err(|e| model_error(task, format!("compiling the scene: {e}")))?;
    if scene.prop == Prop::Duplo {
        // dm_control's `Duplo(color=(1, 0, 0))` sets the default geom colour; the opaque
        // geoms of the brick (alpha 1) are the ones that inherited it.
        let names: Vec<bool> = (0..model.ffi().ngeom as usize)
            .map(|g| {
                model
                    .id_to_name(MjtObjBase::mjOBJ_GEOM, g)
                    .is_some_and(|n| n.starts_with("duplo/"))
            })
            .collect();
        for (rgba, is_duplo) in model.geom_rgba_mut().iter_mut().zip(names) {
            if is_duplo && rgba[3] == 1.0 {
                *rgba = [1.0, 0.0, 0.0, 1.0];
            }
        }
    }
    Ok(model)
}
