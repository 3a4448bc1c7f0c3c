//! The launcher's command line as a user meets it (its integration test also makes cargo
//! build the `mmrl` binary for the workspace's multi-process tests).

use std::process::Command;

const MMRL: &str = env!("CARGO_BIN_EXE_mmrl");

#[test]
fn help_names_the_options() {
    let out = Command::new(MMRL).arg("--help").output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    for option in ["--actors", "--set", "--test"] {
        assert!(text.contains(option), "{option} missing from --help:\n{text}");
    }
}

#[test]
fn a_missing_config_file_is_named_and_nothing_starts() {
    let out = Command::new(MMRL).arg("/nonexistent/run.toml").output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("/nonexistent/run.toml"), "{stderr}");
}

#[test]
fn a_malformed_override_is_refused() {
    let out = Command::new(MMRL).args(["--test", "--set", "run.actors"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("expected key=value"), "{stderr}");
}
