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
        assert!(
            text.contains(option),
            "{option} missing from --help:\n{text}"
        );
    }
}

#[test]
fn a_missing_config_file_is_named_and_nothing_starts() {
    let out = Command::new(MMRL)
        .arg("/nonexistent/run.toml")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("/nonexistent/run.toml"), "{stderr}");
}

#[test]
fn a_malformed_override_is_refused() {
    let out = Command::new(MMRL)
        .args(["--test", "--set", "run.actors"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("expected key=value"), "{stderr}");
}

#[test]
fn a_cuda_device_on_a_host_without_one_is_refused_naming_the_key_before_anything_starts() {
    let learner = std::path::Path::new(MMRL).with_file_name("mmrl-learner");
    let probe = Command::new(learner).arg("probe").output();
    let has_cuda =
        probe.is_ok_and(|out| String::from_utf8_lossy(&out.stdout).contains("cuda_available=true"));
    // Index 7: no host of this project has eight GPUs, so this holds on a GPU host too.
    let device = if has_cuda { "cuda:7" } else { "cuda:0" };
    let dir = std::env::temp_dir().join(format!("mmrl-cli-cuda-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let configs = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/test.toml");
    for check in [true, false] {
        let mut command = Command::new(MMRL);
        command
            .arg(configs)
            .args(["--set", &format!("learner.run.device=\"{device}\"")]);
        command.args([
            "--set",
            &format!("run.dir={:?}", dir.display().to_string()),
            "--set",
            "run.id=\"cuda-refused\"",
        ]);
        if check {
            command.arg("--check");
        }
        let out = command.output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        // `--check` refuses with 2; a run refused by a process's check exits non-zero too.
        if check {
            assert_eq!(out.status.code(), Some(2), "{stderr}");
        } else {
            assert!(!out.status.success(), "{stderr}");
        }
        assert!(
            stderr.contains("learner.run.device") && stderr.contains(device),
            "check={check}: {stderr}"
        );
        assert!(
            !dir.join("cuda-refused").exists(),
            "a refused config left its run directory behind"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn setup_installs_no_cuda_wheel_for_a_cpu_host_and_every_one_for_a_cuda_host() {
    let setup = concat!(env!("CARGO_MANIFEST_DIR"), "/setup.sh");
    let wheels = |device: &str| {
        let out = Command::new("bash")
            .arg(setup)
            .arg("--print-wheels")
            .env("MMRL_DEVICE", device)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let cuda_math = [
        "nvidia-cublas",
        "nvidia-cudnn-cu13",
        "nvidia-nccl-cu13",
        "nvidia-cusparse",
        "nvidia-cufft",
        "nvidia-curand",
        "nvidia-cuda-nvrtc",
        "nvidia-cufile",
        "nvidia-cusparselt-cu13",
    ];
    let cpu = wheels("cpu");
    assert!(
        cpu.starts_with("device=cpu\n") && cpu.contains("torch==2.11.0\n"),
        "{cpu}"
    );
    for name in cuda_math {
        assert!(
            !cpu.contains(&format!("{name}==")),
            "a CPU host would download {name}:\n{cpu}"
        );
    }
    let cuda = wheels("cuda");
    assert!(cuda.starts_with("device=cuda\n") && cuda.contains("torch==2.11.0\n"));
    for name in cuda_math {
        assert!(
            cuda.contains(&format!("{name}==")),
            "a CUDA host would miss {name}:\n{cuda}"
        );
    }
    let bad = Command::new("bash")
        .arg(setup)
        .arg("--print-wheels")
        .env("MMRL_DEVICE", "tpu")
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("MMRL_DEVICE"));
    // This checkout's own install, where setup ran for the CPU: no CUDA math wheel in it.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap();
    let installed =
        std::fs::read_to_string(root.join(".venv/mmrl-libs/DEVICE")).unwrap_or_default();
    if installed == "cpu" {
        let site = std::fs::read_dir(root.join(".venv/lib"))
            .unwrap()
            .flatten()
            .next()
            .unwrap()
            .path()
            .join("site-packages");
        for entry in std::fs::read_dir(&site).unwrap().flatten() {
            let name = entry
                .file_name()
                .to_string_lossy()
                .replace('_', "-")
                .to_lowercase();
            for wheel in cuda_math {
                assert!(
                    !name.starts_with(&format!("{wheel}-")),
                    "{} is installed on a CPU setup",
                    entry.path().display()
                );
            }
        }
    }
}

#[test]
fn check_names_the_learner_device_and_warns_of_a_paper_size_agent_on_the_cpu() {
    let learner = std::path::Path::new(MMRL).with_file_name("mmrl-learner");
    let probe = Command::new(learner).arg("probe").output().unwrap();
    let has_cuda = String::from_utf8_lossy(&probe.stdout).contains("cuda_available=true");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/merl-reach-duplo.toml");
    let out = Command::new(MMRL)
        .args([config, "--check"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    if has_cuda {
        assert!(
            stdout.contains("mmrl: learner device: cuda:0 ("),
            "{stdout}"
        );
        assert!(!stdout.contains("warning:"), "{stdout}");
    } else {
        assert!(stdout.contains("mmrl: learner device: cpu\n"), "{stdout}");
        assert!(
            stdout.contains("warning:") && stdout.contains("resolved to the CPU"),
            "{stdout}"
        );
    }
    // A CPU preset on the CPU: no warning.
    let small = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/merl-cartpole-cpu.toml"
    );
    let out = Command::new(MMRL)
        .args([small, "--check"])
        .output()
        .unwrap();
    assert!(!String::from_utf8_lossy(&out.stdout).contains("warning:"));
}

#[test]
fn the_config_reference_covers_every_section_and_docs_config_md_is_current() {
    let out = Command::new(MMRL)
        .arg("--config-reference")
        .output()
        .unwrap();
    let page = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for needle in [
        "## `[run]`",
        "## `[env]`",
        "## `[env.dmc.render]`",
        "## `[actor]`",
        "## `[eval]`",
        "## `[replay.rate_limiter]`",
        "## `[learner.agent]` with `kind = \"coral\"`",
        "## `[learner.run]`",
        "| `every_frames` | integer | `0` |",
        "| `exploration_steps` | integer | `2000` |",
    ] {
        assert!(
            page.contains(needle),
            "{needle} missing from the reference:\n{page}"
        );
    }
    let committed =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/config.md"))
            .unwrap_or_default();
    assert!(
        committed == page,
        "docs/config.md is stale (a config key, default or doc comment changed): regenerate it with \
         `target/debug/mmrl --config-reference > docs/config.md`"
    );
}

#[test]
fn print_config_shows_every_default_and_the_overrides_and_refuses_a_bad_key() {
    let configs = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/merl-cartpole-cpu.toml"
    );
    let out = Command::new(MMRL)
        .args(["--print-config", configs, "--set", "run.seed=3"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table: toml::Table = toml::from_str(&text).unwrap();
    assert_eq!(
        table["actor"]["seed"].as_integer(),
        Some(3),
        "run.seed reached the actor"
    );
    assert_eq!(table["replay"]["seed"].as_integer(), Some(3));
    assert_eq!(
        table["env"]["dmc"]["render"]["shadow_size"].as_integer(),
        Some(0),
        "a default filled in"
    );
    assert_eq!(
        table["learner"]["run"]["publish_every"].as_integer(),
        Some(50),
        "the config's own value"
    );
    for section in ["run", "env", "actor", "eval", "replay", "learner"] {
        assert!(table.contains_key(section), "[{section}] missing:\n{text}");
    }
    let bad = Command::new(MMRL)
        .args(["--print-config", configs, "--set", "eval.every_framez=1"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("every_framez"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}
