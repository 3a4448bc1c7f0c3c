//! Parity with dm_control: the fixtures under `tests/fixtures/dmc/` were recorded by
//! `record.py` there with dm-control 1.0.52 on MuJoCo 4.0.1 (Python); these tests replay
//! them on the Rust side (mujoco-rs, MuJoCo 3.17).
//!
//! - Rewards and observations at identical physics states: 1e-5 relative (plus 1e-9
//!   absolute for values near 0).
//! - Initial states of `reset(seed)`: the NumPy-exact seeding draws the same numbers, so
//!   qpos agrees to 1e-9 and qvel to 1e-8 for every task and seed (cheetah's 200 settling
//!   steps included).
//! - Open-loop action sequences (6 control steps from dm_control's initial state): rewards,
//!   qpos within 1e-9, qvel and every observation within 1e-8 (measured: at most 1.4e-12,
//!   humanoid's velocities; the two MuJoCo versions step these models identically up to
//!   rounding).
//! - Episode length and the final discount.

// Test code: helpers outside #[test] functions may panic on failure too.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use mmrl_actor::dmc::{DmcConfig, DmcEnv, PhysicsState};
use mmrl_actor::env::Env;
use serde::Deserialize;

#[derive(Deserialize)]
struct State {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    act: Vec<f64>,
}

#[derive(Deserialize)]
struct Step {
    action: Vec<f64>,
    reward: f64,
    discount: f64,
    last: bool,
    observation: Vec<f64>,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

#[derive(Deserialize)]
struct Check {
    state: State,
    ctrl: Vec<f64>,
    reward: f64,
    observation: Vec<f64>,
}

#[derive(Deserialize)]
struct SeedRecord {
    seed: u64,
    initial: State,
    initial_observation: Vec<f64>,
    #[serde(default)]
    target_pos: Option<Vec<f64>>,
    #[serde(default)]
    cheetah_draws: Option<Vec<f64>>,
    steps: Vec<Step>,
    checks: Vec<Check>,
}

#[derive(Deserialize)]
struct Fixture {
    name: String,
    n_sub_steps: usize,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    seeds: Vec<SeedRecord>,
    episode_length: u64,
    final_discount: f64,
}

const TASKS: &[&str] = &[
    "cheetah-run",
    "walker-walk",
    "walker-run",
    "reacher-easy",
    "cartpole-swingup",
    "ball_in_cup-catch",
    "quadruped-walk",
    "quadruped-run",
    "humanoid-stand",
    "humanoid-walk",
    "humanoid-run",
];

fn load(task: &str) -> Fixture {
    let path = format!(
        "{}/../tests/fixtures/dmc/{task}.json",
        env!("CARGO_MANIFEST_DIR")
    );
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// dm_control's flattened observation (its dict order) from our proprio / state split.
fn dm_order(task: &str, p: &[f64], s: &[f64]) -> Vec<f64> {
    let cat = |parts: &[&[f64]]| parts.concat();
    match task {
        "cheetah-run" => cat(&[&s[0..2], &p[0..6], &s[2..5], &p[6..12]]),
        "walker-walk" | "walker-run" => cat(&[&p[0..14], &s[0..1], &s[1..4], &p[14..20]]),
        "reacher-easy" => cat(&[&p[0..2], &s[0..2], &p[2..4]]),
        "cartpole-swingup" => cat(&[&p[0..1], &s[0..2], &p[1..2], &s[2..3]]),
        "ball_in_cup-catch" => cat(&[&p[0..2], &s[0..2], &p[2..4], &s[2..4]]),
        "quadruped-walk" | "quadruped-run" => cat(&[p, s]),
        "humanoid-stand" | "humanoid-walk" | "humanoid-run" => {
            cat(&[&p[0..21], &s[0..19], &s[19..25], &p[21..42]])
        }
        other => panic!("no order for {other}"),
    }
}

fn close(a: f64, b: f64, rel: f64, abs: f64) -> bool {
    (a - b).abs() <= abs + rel * a.abs().max(b.abs())
}

fn assert_all_close(what: &str, got: &[f64], want: &[f64], rel: f64, abs: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            close(*g, *w, rel, abs),
            "{what}[{i}]: rust {g} vs dm_control {w}\nrust {got:?}\ndm   {want:?}"
        );
    }
}

fn env_for(f: &Fixture) -> DmcEnv {
    DmcEnv::new(&f.name, &DmcConfig::without_pixels()).unwrap()
}

#[test]
fn rewards_and_observations_match_at_identical_states() {
    let mut checked = 0;
    let mut nonzero = 0;
    for task in TASKS {
        let f = load(task);
        let mut env = env_for(&f);
        let rec = &f.seeds[0];
        env.reset(rec.seed).unwrap();
        for (k, c) in rec.checks.iter().enumerate() {
            let act = if c.state.act.is_empty() {
                None
            } else {
                Some(c.state.act.clone())
            };
            env.set_physics_state(&PhysicsState {
                qpos: c.state.qpos.clone(),
                qvel: c.state.qvel.clone(),
                act,
            })
            .unwrap();
            let ctrl: Vec<f32> = c.ctrl.iter().map(|&x| x as f32).collect();
            env.set_control(&ctrl).unwrap();
            // The fixture's control is f64; ours goes through the f32 action: recompute with
            // the exact f64 control for the reward check.
            for (dst, src) in env.data_mut().ctrl_mut().iter_mut().zip(&c.ctrl) {
                *dst = *src;
            }
            let reward = env.reward();
            assert!(
                close(reward, c.reward, 1e-5, 1e-9),
                "{task} check {k}: reward {reward} vs dm_control {}",
                c.reward
            );
            let (p, s) = env.observation_f64();
            assert_all_close(
                &format!("{task} check {k} observation"),
                &dm_order(task, &p, &s),
                &c.observation,
                1e-5,
                1e-9,
            );
            checked += 1;
            if c.reward > 1e-3 {
                nonzero += 1;
            }
        }
    }
    assert!(checked >= 11 * 12, "{checked} checks");
    assert!(
        nonzero >= 40,
        "only {nonzero} checks had a non-zero reward: the fixtures do not exercise the rewards"
    );
}

#[test]
fn reset_draws_dm_control_initial_states() {
    for task in TASKS {
        let f = load(task);
        let mut env = env_for(&f);
        for rec in &f.seeds {
            env.reset(rec.seed).unwrap();
            let d = env.data();
            let what = format!("{task} seed {}", rec.seed);
            if let Some(draws) = &rec.cheetah_draws {
                // The limited-joint draws before cheetah's 200 settling steps.
                let mut rng = mmrl_actor::rng::RandomState::new(rec.seed as u32);
                let model = d.model();
                let ours: Vec<f64> = (0..model.ffi().njnt as usize)
                    .filter(|&j| model.jnt_limited()[j])
                    .map(|j| rng.uniform(model.jnt_range()[j][0], model.jnt_range()[j][1]))
                    .collect();
                assert_all_close(&format!("{what} draws"), &ours, draws, 1e-14, 0.0);
            }
            assert_all_close(
                &format!("{what} qpos"),
                d.qpos(),
                &rec.initial.qpos,
                1e-9,
                1e-9,
            );
            assert_all_close(
                &format!("{what} qvel"),
                d.qvel(),
                &rec.initial.qvel,
                1e-8,
                1e-8,
            );
            if let Some(target) = &rec.target_pos {
                let id = env
                    .data()
                    .model()
                    .name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_GEOM, "target")
                    .unwrap();
                assert_all_close(
                    &format!("{what} target"),
                    &env.data().model().geom_pos()[id],
                    target,
                    1e-12,
                    1e-12,
                );
            }
            let (p, s) = env.observation_f64();
            assert_all_close(
                &format!("{what} initial observation"),
                &dm_order(task, &p, &s),
                &rec.initial_observation,
                1e-4,
                1e-5,
            );
        }
    }
}

#[test]
fn open_loop_actions_track_dm_control() {
    for task in TASKS {
        let f = load(task);
        let mut env = env_for(&f);
        assert_eq!(env.n_sub_steps(), f.n_sub_steps, "{task}");
        let spec = *env.spec();
        assert_all_close(
            &format!("{task} action low"),
            &spec.low().iter().map(|&x| x as f64).collect::<Vec<_>>(),
            &f.action_low,
            1e-7,
            0.0,
        );
        assert_all_close(
            &format!("{task} action high"),
            &spec.high().iter().map(|&x| x as f64).collect::<Vec<_>>(),
            &f.action_high,
            1e-7,
            0.0,
        );
        let rec = &f.seeds[0];
        env.reset(rec.seed).unwrap();
        // Start from dm_control's own initial state (so the comparison is of the steps).
        let i0 = &rec.initial;
        let act = if i0.act.is_empty() {
            None
        } else {
            Some(i0.act.clone())
        };
        env.set_physics_state(&PhysicsState {
            qpos: i0.qpos.clone(),
            qvel: i0.qvel.clone(),
            act,
        })
        .unwrap();
        for (i, st) in rec.steps.iter().enumerate() {
            // Ctrl gets the fixture's f64 action exactly (the f32 wire action would round it).
            for (dst, src) in env.data_mut().ctrl_mut().iter_mut().zip(&st.action) {
                *dst = *src;
            }
            let t = step_with_current_ctrl(&mut env);
            let what = format!("{task} open-loop step {i}");
            assert!(
                close(t.0, st.reward, 1e-9, 1e-9),
                "{what}: reward {} vs {}",
                t.0,
                st.reward
            );
            assert_eq!(t.1, st.discount, "{what}");
            assert!(!st.last);
            assert_all_close(
                &format!("{what} qpos"),
                env.data().qpos(),
                &st.qpos,
                1e-9,
                1e-9,
            );
            assert_all_close(
                &format!("{what} qvel"),
                env.data().qvel(),
                &st.qvel,
                1e-8,
                1e-8,
            );
            let (p, s) = env.observation_f64();
            // Every observation, acceleration-stage sensors (quadruped's IMU, forces) included.
            assert_all_close(
                &format!("{what} observation"),
                &dm_order(task, &p, &s),
                &st.observation,
                1e-8,
                1e-8,
            );
        }
    }
}

/// Steps with the controls already in `ctrl` (the step's own action write is the same
/// values in f32, which would round the fixture's f64 actions).
fn step_with_current_ctrl(env: &mut DmcEnv) -> (f64, f64) {
    let ctrl: Vec<f64> = env.data().ctrl().to_vec();
    env.step_f64(&ctrl).unwrap()
}

#[test]
fn episode_length_and_final_discount_match() {
    for task in ["cheetah-run", "walker-walk", "ball_in_cup-catch"] {
        let f = load(task);
        let mut env = env_for(&f);
        env.reset(0).unwrap();
        let zero = vec![0.0; env.spec().action_size as usize];
        let mut n = 0;
        loop {
            let t = env.step(&zero).unwrap();
            n += 1;
            if t.last() {
                assert!(t.truncated && !t.terminal, "{task}");
                assert_eq!(t.discount, f.final_discount, "{task}");
                break;
            }
        }
        assert_eq!(n, f.episode_length, "{task}");
    }
}
