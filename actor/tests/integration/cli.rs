//! The `mmrl-actor` binary's `rollout` and `render` subcommands, run as processes.

// Test code: helpers outside #[test] functions may panic on failure too.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mmrl-actor"))
}

fn tmp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("mmrl-actor-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn rollout_prints_one_json_line_per_step_and_is_deterministic() {
    let run = || {
        bin()
            .args([
                "rollout",
                "--task",
                "dmc/cheetah-run",
                "--seed",
                "0",
                "--steps",
                "10",
            ])
            .output()
            .unwrap()
    };
    let out = run();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout.clone()).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 10);
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(l["t"], i + 1);
        assert_eq!(l["discount"], 1.0);
        assert_eq!(l["proprio"].as_array().unwrap().len(), 12);
        assert_eq!(l["state"].as_array().unwrap().len(), 5);
        assert_eq!(l["qpos"].as_array().unwrap().len(), 9);
        assert_eq!(l["qvel"].as_array().unwrap().len(), 9);
        assert!(l["reward"].as_f64().unwrap() >= 0.0);
    }
    assert_eq!(run().stdout, out.stdout, "same seed, same output");
}

#[test]
fn rollout_applies_init_state_actions_and_writes_frames() {
    let dir = tmp("init");
    let state = dir.join("s.json");
    std::fs::write(&state, r#"{"qpos": [0.1, -0.2], "qvel": [0.0, 0.0]}"#).unwrap();
    let actions = dir.join("a.json");
    std::fs::write(&actions, "[[1, 1], [1, 1], [-1, 0.5]]").unwrap();
    let frames = dir.join("frames");
    let out = bin()
        .args(["rollout", "--task", "dmc/reacher-easy", "--steps", "3"])
        .arg("--init-state")
        .arg(&state)
        .arg("--actions")
        .arg(&actions)
        .arg("--frames")
        .arg(&frames)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let first: serde_json::Value = serde_json::from_str(
        String::from_utf8(out.stdout)
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    let qpos: Vec<f64> = serde_json::from_value(first["qpos"].clone()).unwrap();
    // One 0.02 s step from (0.1, -0.2) at rest under full torque moves a little, not far.
    assert!(
        (qpos[0] - 0.1).abs() < 0.1 && (qpos[1] + 0.2).abs() < 0.1 && qpos[0] != 0.1,
        "{qpos:?}"
    );
    for t in 1..=3 {
        let png = frames.join(format!("frame_{t:04}.png"));
        assert!(
            std::fs::metadata(&png).unwrap().len() > 500,
            "{}",
            png.display()
        );
    }
}

fn stderr_of(args: &[&str]) -> String {
    let out = bin().args(args).output().unwrap();
    assert!(!out.status.success(), "{args:?} should fail");
    String::from_utf8_lossy(&out.stderr).to_string()
}

#[test]
fn rollout_errors_are_clear() {
    let e = stderr_of(&["rollout", "--task", "dmc/cheetah-fly"]);
    assert!(
        e.contains("unknown task \"dmc/cheetah-fly\"") && e.contains("dmc/walker-walk"),
        "{e}"
    );
    let dir = tmp("errors");
    let bad_size = dir.join("a.json");
    std::fs::write(&bad_size, "[[0.0]]").unwrap();
    let e = stderr_of(&[
        "rollout",
        "--task",
        "dmc/reacher-easy",
        "--steps",
        "1",
        "--actions",
        bad_size.to_str().unwrap(),
    ]);
    assert!(
        e.contains("action has 1 values") && e.contains("expects 2"),
        "{e}"
    );
    let nan = dir.join("nan.json");
    std::fs::write(&nan, "[[0.0, 1e999]]").unwrap();
    let e = stderr_of(&[
        "rollout",
        "--task",
        "dmc/reacher-easy",
        "--steps",
        "1",
        "--actions",
        nan.to_str().unwrap(),
    ]);
    assert!(e.contains("not finite") || e.contains("malformed"), "{e}");
    let short = dir.join("short.json");
    std::fs::write(&short, "[[0.0, 0.0]]").unwrap();
    let e = stderr_of(&[
        "rollout",
        "--task",
        "dmc/reacher-easy",
        "--steps",
        "2",
        "--actions",
        short.to_str().unwrap(),
    ]);
    assert!(
        e.contains("has 1 actions") && e.contains("asks for 2"),
        "{e}"
    );
    let malformed = dir.join("s.json");
    std::fs::write(&malformed, r#"{"qpos": [0.0, 0.0]}"#).unwrap();
    let e = stderr_of(&[
        "rollout",
        "--task",
        "dmc/reacher-easy",
        "--init-state",
        malformed.to_str().unwrap(),
    ]);
    assert!(e.contains("malformed") && e.contains("qvel"), "{e}");
    let wrong = dir.join("w.json");
    std::fs::write(&wrong, r#"{"qpos": [0.0], "qvel": [0.0, 0.0]}"#).unwrap();
    let e = stderr_of(&[
        "rollout",
        "--task",
        "dmc/reacher-easy",
        "--init-state",
        wrong.to_str().unwrap(),
    ]);
    assert!(e.contains("qpos has 1 values"), "{e}");
}

#[test]
fn render_writes_a_gif() {
    let out_path = tmp("gif").join("clip.gif");
    let out = bin()
        .args([
            "render",
            "--task",
            "dmc/cartpole-swingup",
            "--seconds",
            "1",
            "--size",
            "64",
        ])
        .arg("--out")
        .arg(&out_path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&out_path).unwrap();
    assert_eq!(&bytes[..6], b"GIF89a");
    // 1 s at 25 fps with a 0.01 s control step: 25 frames.
    let mut decoder = gif::DecodeOptions::new().read_info(&bytes[..]).unwrap();
    let mut n = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        n += 1;
    }
    assert_eq!(n, 25);
}
