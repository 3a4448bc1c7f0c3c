//! `mmrl-bridge`'s refusals of bad input, as a user meets them (the real binary; as an
//! integration test it also makes `cargo nextest run --workspace` build the binary that
//! the cross-host tests in `tests/` start).

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use std::process::Command;

const BRIDGE: &str = env!("CARGO_BIN_EXE_mmrl-bridge");

fn refused(args: &[&str]) -> String {
    let out = Command::new(BRIDGE)
        .args(args)
        .output()
        .expect("run mmrl-bridge");
    assert!(!out.status.success(), "{args:?} was accepted");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn partial_tls_files_a_missing_spec_and_a_bad_host_name_are_refused_by_name() {
    let spec =
        std::env::temp_dir().join(format!("mmrl-bridge-no-spec-{}.toml", std::process::id()));
    let spec = spec.to_str().unwrap();
    let base = [
        "host",
        "--run-id",
        "r",
        "--actors",
        "1",
        "--connect",
        "tcp/127.0.0.1:1",
    ];
    let err = refused(
        &[
            &base[..],
            &["--host", "h0", "--spec", spec, "--tls-ca", "ca.pem"],
        ]
        .concat(),
    );
    assert!(
        err.contains("give all of --tls-ca, --tls-cert and --tls-key, or none"),
        "{err}"
    );
    let err = refused(&[&base[..], &["--host", "h0", "--spec", spec]].concat());
    assert!(
        err.contains("reading the spec") && err.contains(spec),
        "{err}"
    );
    let err = refused(&[&base[..], &["--host", "h/0", "--spec", spec]].concat());
    assert!(err.contains("--host"), "{err}");
    let err = refused(&["hub", "--run-id", "r", "--actors", "1", "--spec", spec]);
    assert!(err.contains("reading the spec"), "{err}");
}
