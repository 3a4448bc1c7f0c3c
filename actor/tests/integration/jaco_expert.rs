//! The scripted expert solves the Jaco tasks with these dynamics and rewards: success in at
//! least 18 of 20 seeded episodes of each task (physics only, no rendering).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use mmrl_actor::jaco::expert::run_episode;
use mmrl_actor::jaco::{JacoConfig, JacoEnv};

const SEEDS: u64 = 20;

/// Plays the expert on seeds 0..20; returns (successes, mean return).
fn play(task: &str) -> (u64, f64) {
    let mut env = JacoEnv::new(task, &JacoConfig::without_pixels()).unwrap();
    let mut ok = 0;
    let mut total = 0.0;
    for seed in 0..SEEDS {
        let e = run_episode(&mut env, seed).unwrap();
        ok += e.success as u64;
        total += e.episode_return;
        assert!(e.episode_return <= 250.0);
    }
    let mean = total / SEEDS as f64;
    eprintln!("{task}: expert success {ok}/{SEEDS}, mean return {mean:.1}");
    (ok, mean)
}

#[test]
fn expert_reaches_the_duplo() {
    let (ok, mean) = play("jaco/reach-duplo");
    assert!(ok >= 18, "{ok}/20");
    assert!(mean > 150.0, "mean return {mean}");
}

#[test]
fn expert_moves_the_box() {
    let (ok, mean) = play("jaco/move-box");
    assert!(ok >= 18, "{ok}/20");
    assert!(mean > 140.0, "mean return {mean}");
}

#[test]
fn expert_lifts_the_box() {
    let (ok, mean) = play("jaco/lift-box");
    assert!(ok >= 18, "{ok}/20");
    assert!(mean > 150.0, "mean return {mean}");
}

#[test]
fn expert_moves_the_box_under_the_obstacle() {
    let (ok, mean) = play("jaco/push-box-with-obstacle");
    assert!(ok >= 18, "{ok}/20");
    assert!(mean > 160.0, "mean return {mean}");
}

#[test]
fn expert_stacks_the_box() {
    let (ok, mean) = play("jaco/pick-and-stack");
    assert!(ok >= 18, "{ok}/20");
    assert!(mean > 150.0, "mean return {mean}");
}
