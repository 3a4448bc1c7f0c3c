//! The Jaco tasks' physics, without rendering: the scene's actuators and objects, the reset
//! distribution and settling, the proprio layout, determinism, rewards on the real
//! simulation and on hand-made states, truncation and input errors.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use mmrl_actor::env::{Env, EnvError};
use mmrl_actor::jaco::scene::{
    BOX_HALF_SIZE, BOX_MASS, FINGER_JOINTS, LARGE_JOINT_MAX_TORQUE, LARGE_JOINT_MAX_VELOCITY,
    SMALL_JOINT_MAX_TORQUE, SMALL_JOINT_MAX_VELOCITY,
};
use mmrl_actor::jaco::tasks::{self, JacoTask, LIFT_TARGET, MOVE_TARGET};
use mmrl_actor::jaco::{JacoConfig, JacoEnv, TASKS, TCP_RESET_BOX, yaw_quat};
use mujoco_rs::prelude::*;

fn env(name: &str) -> JacoEnv {
    JacoEnv::new(name, &JacoConfig::without_pixels()).unwrap()
}

/// A deterministic pseudo-random action sequence.
fn wiggle(i: usize) -> Vec<f32> {
    (0..9)
        .map(|j| ((i * 7 + j * 3) as f32 * 0.61).sin())
        .collect()
}

#[test]
fn scene_has_the_papers_actuators_timestep_and_objects() {
    let mut e = env("jaco/lift-box");
    e.reset(0).unwrap();
    let m = e.data().model();
    assert_eq!(m.opt().timestep, 0.002);
    assert_eq!(m.ffi().nu, 9);
    assert_eq!(m.ffi().ncam, 1);
    assert_eq!(
        m.id_to_name(MjtObjBase::mjOBJ_CAMERA, 0),
        Some("front_close")
    );
    assert_eq!(m.cam_pos()[0], [0.0, -0.6, 0.75]);
    let base = m.name_to_id(MjtObjBase::mjOBJ_BODY, "arm/b_base").unwrap();
    assert_eq!(e.data().xpos()[base], [0.0, 0.4, 0.0]);
    for a in 0..9 {
        let (gain, ctrl, force) = (
            m.actuator_gainprm()[a][0],
            m.actuator_ctrlrange()[a],
            m.actuator_forcerange()[a],
        );
        let (kv, v, f) = match a {
            0..3 => (500.0, LARGE_JOINT_MAX_VELOCITY, LARGE_JOINT_MAX_TORQUE),
            3..6 => (500.0, SMALL_JOINT_MAX_VELOCITY, SMALL_JOINT_MAX_TORQUE),
            _ => (10.0, 5.0, 1.0),
        };
        assert_eq!((gain, ctrl, force), (kv, [-v, v], [-f, f]), "actuator {a}");
        // A velocity actuator: bias -kv * qvel.
        assert_eq!(m.actuator_biasprm()[a][2], -kv, "actuator {a}");
    }
    assert!((LARGE_JOINT_MAX_VELOCITY - 36f64.to_radians()).abs() < 1e-15);
    assert!((SMALL_JOINT_MAX_VELOCITY - 48f64.to_radians()).abs() < 1e-15);
    for name in FINGER_JOINTS {
        let j = m.name_to_id(MjtObjBase::mjOBJ_JOINT, name).unwrap();
        assert_eq!(m.jnt_range()[j], [0.15, 1.35], "{name}");
    }
    let bx = m.name_to_id(MjtObjBase::mjOBJ_GEOM, "box").unwrap();
    assert_eq!(m.geom_size()[bx], [BOX_HALF_SIZE; 3]);
    let body = m.name_to_id(MjtObjBase::mjOBJ_BODY, "prop").unwrap();
    assert!((m.body_mass()[body] - BOX_MASS).abs() < 1e-12);
    // The obstacle is only in push-box-with-obstacle, the cylinder only in pick-and-stack,
    // the duplo only in reach-duplo.
    let has = |task: &str, kind, name| env(task).data().model().name_to_id(kind, name).is_some();
    assert!(has(
        "jaco/push-box-with-obstacle",
        MjtObjBase::mjOBJ_GEOM,
        "obstacle"
    ));
    assert!(!has("jaco/move-box", MjtObjBase::mjOBJ_GEOM, "obstacle"));
    assert!(has(
        "jaco/pick-and-stack",
        MjtObjBase::mjOBJ_GEOM,
        "cylinder"
    ));
    assert!(has(
        "jaco/reach-duplo",
        MjtObjBase::mjOBJ_SITE,
        "duplo/bounding_box"
    ));
}

#[test]
fn resets_draw_within_the_documented_ranges_and_settle_the_object() {
    let (lo, hi) = TCP_RESET_BOX;
    for (name, rest_z) in [
        ("jaco/reach-duplo", 0.0119),
        ("jaco/lift-box", BOX_HALF_SIZE),
    ] {
        let mut e = env(name);
        let mut closures = Vec::new();
        for seed in 0..30 {
            let t = e.reset(seed).unwrap();
            let d = e.last_reset().unwrap();
            assert!((0.0..1.0).contains(&d.finger_closure));
            closures.push(d.finger_closure);
            for f in e.finger_qpos() {
                assert!(
                    (f - (0.15 + 1.2 * d.finger_closure)).abs() < 1e-9,
                    "{name} seed {seed}: finger {f}"
                );
            }
            assert!(
                d.prop_xy.iter().all(|v| (-0.1..=0.1).contains(v))
                    && d.prop_yaw.abs() <= std::f64::consts::PI
            );
            for i in 0..3 {
                assert!(
                    (lo[i]..=hi[i]).contains(&d.tcp[i]),
                    "{name} seed {seed}: {d:?}"
                );
            }
            let tcp = e.tcp();
            assert!(
                tasks::distance(&tcp, &d.tcp) < 1e-3,
                "{name} seed {seed}: TCP {tcp:?} vs {:?}",
                d.tcp
            );
            // Pointing down.
            let m = e.data().site_xmat()[e.ids().pinch_site];
            assert!(-m[8] > 0.9999, "{name} seed {seed}: hand axis z {}", m[8]);
            // Settled: at rest, on the table at its resting height, upright, where it was put.
            let obj = e.prop_centre();
            assert_eq!(e.prop_speeds(), (0.0, 0.0));
            assert!(
                (obj[2] - rest_z).abs() < 1.5e-3,
                "{name} seed {seed}: z {}",
                obj[2]
            );
            assert!((obj[0] - d.prop_xy[0]).abs() < 2e-3 && (obj[1] - d.prop_xy[1]).abs() < 2e-3);
            let q = e.prop_quat();
            assert!(
                q[1].abs() < 1e-3 && q[2].abs() < 1e-3,
                "{name} seed {seed}: tilted {q:?}"
            );
            let expect = yaw_quat(d.prop_yaw);
            let dot = (0..4).map(|i| q[i] * expect[i]).sum::<f64>().abs();
            assert!(dot > 0.9999, "{name} seed {seed}: yaw {q:?} vs {expect:?}");
            assert!(d.settle_steps < 500, "{name} seed {seed}: did not settle");
            assert_eq!(
                t.state[..3].iter().map(|&v| v as f64).collect::<Vec<_>>(),
                obj.map(|v| v as f32 as f64).to_vec()
            );
            // Nothing moves the object in the first step of a still arm.
            e.step(&[0.0; 9]).unwrap();
            assert!(
                tasks::distance(&e.prop_centre(), &obj) < 1e-3,
                "{name} seed {seed}"
            );
        }
        let spread = closures.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
            - closures.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(
            spread > 0.7,
            "the finger closure varies over [0, 1]: {closures:?}"
        );
    }
}

#[test]
fn proprio_layout_matches_the_joint_state() {
    let mut e = env("jaco/move-box");
    e.reset(5).unwrap();
    let mut t = e.step(&wiggle(0)).unwrap();
    for i in 1..15 {
        t = e.step(&wiggle(i)).unwrap();
    }
    assert_eq!(t.proprio.len(), 42);
    let p: Vec<f64> = t.proprio.iter().map(|&v| v as f64).collect();
    let close = |a: f64, b: f64| (a - b).abs() < 1e-5 * (1.0 + b.abs());
    let q = e.arm_qpos();
    for j in 0..6 {
        assert!(
            close(p[2 * j], q[j].sin()) && close(p[2 * j + 1], q[j].cos()),
            "joint {j}"
        );
        assert!(
            close(p[12 + j], e.data().qvel()[e.ids().arm_dof[j]]),
            "velocity {j}"
        );
    }
    let torques = e.arm_torques();
    assert!(
        torques.iter().any(|t| t.abs() > 1.0),
        "the arm carries load: {torques:?}"
    );
    for j in 0..6 {
        let want = torques[j].signum() * (1.0 + torques[j].abs()).ln();
        assert!(
            close(p[18 + j], want),
            "torque {j}: {} vs {want}",
            p[18 + j]
        );
    }
    // The torque sensor projected on the joint axis is the actuator's force there, less the
    // joint's own passive terms, so it follows the actuator force's sign on the big joints.
    let f = e.finger_qpos();
    for j in 0..3 {
        assert!(close(p[24 + j], f[j]), "finger {j}");
        assert!(
            close(p[27 + j], e.data().qvel()[e.ids().finger_dof[j]]),
            "finger velocity {j}"
        );
    }
    let tcp = e.tcp();
    let m = e.data().site_xmat()[e.ids().pinch_site];
    for i in 0..3 {
        assert!(close(p[30 + i], tcp[i]));
    }
    for i in 0..9 {
        assert!(close(p[33 + i], m[i]));
    }
}

#[test]
fn same_seed_same_episode_other_seed_differs() {
    let run = |seed| {
        let mut e = env("jaco/pick-and-stack");
        let mut out = vec![e.reset(seed).unwrap()];
        for i in 0..25 {
            out.push(e.step(&wiggle(i)).unwrap());
        }
        out
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7)[0].state, run(8)[0].state);
    // A reset does not depend on what the env did before.
    let mut e = env("jaco/pick-and-stack");
    let fresh = e.reset(7).unwrap();
    for i in 0..30 {
        e.step(&wiggle(i)).unwrap();
    }
    e.reset(3).unwrap();
    assert_eq!(e.reset(7).unwrap(), fresh);
}

#[test]
fn rewards_stay_in_the_unit_interval_and_match_the_formulas_on_the_simulation() {
    for def in TASKS {
        let mut e = env(def.name);
        let first = e.reset(2).unwrap();
        assert_eq!(first.reward, 0.0);
        for i in 0..60 {
            let t = e.step(&wiggle(i)).unwrap();
            let want = tasks::reward(def.task, &e.reward_inputs());
            assert!(
                (0.0..=1.0).contains(&t.reward),
                "{}: {}",
                def.name,
                t.reward
            );
            assert_eq!(
                (t.reward, t.success),
                (want.total, want.success),
                "{}",
                def.name
            );
        }
    }
}

#[test]
fn gates_open_on_hand_made_states_of_the_simulation() {
    let mut e = env("jaco/lift-box");
    e.reset(0).unwrap();
    let arm = e.arm_qpos();
    let fingers = e.finger_qpos();
    let tcp = e.tcp();
    // The box far from the hand, in the air at the lift target: float and lift stay shut.
    e.set_configuration(&arm, &fingers, LIFT_TARGET, [1.0, 0.0, 0.0, 0.0]);
    assert!(tasks::distance(&e.tcp(), &LIFT_TARGET) > 0.05);
    let r = e.reward_now();
    assert_eq!((r.float, r.place), (0.0, 0.0));
    assert!(
        r.success,
        "success is the box at the target, whatever the hand does"
    );
    // The box centre 3 cm under the TCP (reached) and 4 cm up (above the float gate).
    let obj = [tcp[0], tcp[1], tcp[2] - 0.03];
    e.set_configuration(&arm, &fingers, obj, [1.0, 0.0, 0.0, 0.0]);
    let r = e.reward_now();
    assert!(
        (r.float - 0.25 * (obj[2] / LIFT_TARGET[2]).min(1.0)).abs() < 1e-12,
        "{r:?}"
    );
    assert!(r.place > 0.0, "{r:?}");
    // move-box: the box on its target with the hand away, then under the hand.
    let mut e = env("jaco/move-box");
    e.reset(0).unwrap();
    e.set_configuration(&arm, &fingers, MOVE_TARGET, [1.0, 0.0, 0.0, 0.0]);
    let r = e.reward_now();
    assert_eq!(r.place, 0.0);
    assert!(r.success);
    let t = tasks::reward(
        JacoTask::MoveBox,
        &tasks::RewardInputs {
            tcp: MOVE_TARGET,
            ..e.reward_inputs()
        },
    );
    assert_eq!(t.place, 0.5);
}

#[test]
fn episodes_truncate_after_250_steps_and_bad_inputs_get_clear_errors() {
    let mut e = env("jaco/reach-duplo");
    assert!(matches!(e.step(&[0.0; 9]), Err(EnvError::NeedsReset(_))));
    e.reset(0).unwrap();
    for i in 1..=250 {
        let t = e.step(&[0.0; 9]).unwrap();
        assert_eq!(t.truncated, i == 250, "step {i}");
        assert!(!t.terminal && t.discount == 1.0);
    }
    assert!(matches!(e.step(&[0.0; 9]), Err(EnvError::NeedsReset(_))));
    e.reset(1).unwrap();
    let err = e.step(&[0.0; 6]).unwrap_err().to_string();
    assert!(
        err.contains("6 values") && err.contains("expects 9"),
        "{err}"
    );
    let err = e
        .step(&[0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        .unwrap_err()
        .to_string();
    assert!(err.contains("value 2 is not finite"), "{err}");
    assert!(matches!(e.reset(1 << 40), Err(EnvError::SeedTooLarge(_))));
    let err = JacoEnv::new("jaco/lift-duplo", &JacoConfig::without_pixels())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("jaco/lift-duplo") && err.contains("jaco/lift-box"),
        "{err}"
    );
}
