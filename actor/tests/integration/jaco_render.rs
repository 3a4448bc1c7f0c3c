//! Rendering of the Jaco scene (the smoke test): an 84x84 `front_close` frame that is a
//! real image, the occluding disk of push-box-with-obstacle hiding a box that the same seed
//! of move-box shows, and the CLI's `rollout --policy scripted` and `render` on Jaco tasks.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use mmrl_actor::env::Env;
use mmrl_actor::jaco::{JacoConfig, JacoEnv};
use mmrl_actor::render::chw_to_hwc;

/// Pixels of the box's colour (0.85, 0.2, 0.15) under the headlight: red well above green
/// and blue.
fn box_pixels(hwc: &[u8]) -> usize {
    hwc.chunks_exact(3)
        .filter(|p| {
            p[0] > 90
                && (p[0] as i32) > 2 * p[1] as i32 + 20
                && (p[0] as i32) > 2 * p[2] as i32 + 20
        })
        .count()
}

#[test]
fn frames_are_real_images_and_the_obstacle_hides_the_box() {
    let mut push = JacoEnv::new("jaco/push-box-with-obstacle", &JacoConfig::default()).unwrap();
    let mut open = JacoEnv::new("jaco/move-box", &JacoConfig::default()).unwrap();
    // Seed 18 puts the box at (0.001, 0.076), behind the disk as the camera sees it.
    let t_push = push.reset(18).unwrap();
    let t_open = open.reset(18).unwrap();
    assert_eq!(
        t_push.state[..3],
        t_open.state[..3],
        "same draws in both tasks"
    );
    assert_eq!(t_push.frame.len(), 3 * 84 * 84);
    let (hp, ho) = (
        chw_to_hwc(&t_push.frame, 84, 84),
        chw_to_hwc(&t_open.frame, 84, 84),
    );
    let mut colours: Vec<&[u8]> = ho.chunks_exact(3).collect();
    colours.sort();
    colours.dedup();
    assert!(colours.len() > 50, "only {} colours", colours.len());
    let (seen, hidden) = (box_pixels(&ho), box_pixels(&hp));
    assert!(seen >= 8, "move-box shows the box: {seen} pixels");
    assert!(
        hidden * 4 <= seen,
        "the disk hides most of the box: {hidden} of {seen} pixels"
    );
    // A box in front of the disk stays visible (seed 1: the box at y = -0.1).
    let t = push.reset(1).unwrap();
    assert!(box_pixels(&chw_to_hwc(&t.frame, 84, 84)) >= 8);
    // Frames follow the state.
    let next = push.step(&[0.5; 9]).unwrap();
    assert_ne!(next.frame, t.frame);
}

#[test]
fn cli_plays_the_expert_and_renders_every_task() {
    let bin = env!("CARGO_BIN_EXE_mmrl-actor");
    let out = Command::new(bin)
        .args([
            "rollout",
            "--task",
            "jaco/lift-box",
            "--policy",
            "scripted",
            "--seed",
            "3",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 250, "the whole episode");
    assert!(
        lines.iter().any(|l| l["success"] == true),
        "the expert lifts the box"
    );
    assert!(
        lines
            .iter()
            .all(|l| (0.0..=1.0).contains(&l["reward"].as_f64().unwrap()))
    );
    assert_eq!(lines[0]["proprio"].as_array().unwrap().len(), 42);
    assert!(String::from_utf8_lossy(&out.stderr).contains("success true"));
    let err = Command::new(bin)
        .args([
            "rollout",
            "--task",
            "dmc/cheetah-run",
            "--policy",
            "scripted",
        ])
        .output()
        .unwrap();
    assert!(!err.status.success());
    assert!(String::from_utf8_lossy(&err.stderr).contains("no scripted expert"));
    let dir = std::env::temp_dir().join(format!("mmrl-jaco-render-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for task in [
        "reach-duplo",
        "move-box",
        "lift-box",
        "push-box-with-obstacle",
        "pick-and-stack",
    ] {
        let gif = dir.join(format!("{task}.gif"));
        let out = Command::new(bin)
            .args([
                "render",
                "--task",
                &format!("jaco/{task}"),
                "--seconds",
                "0.4",
                "--size",
                "64",
                "--out",
            ])
            .arg(&gif)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{task}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let bytes = std::fs::read(&gif).unwrap();
        assert!(
            bytes.starts_with(b"GIF89a") && bytes.len() > 1000,
            "{task}: {} bytes",
            bytes.len()
        );
    }
}
