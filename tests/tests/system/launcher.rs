//! End-to-end test of the launcher: `mmrl --test` starts the real replay server, learner,
//! actor and evaluator processes with tiny sizes; every stage must pass, the shutdown must
//! be clean, and the run directory must hold what docs/architecture.md lists.
//!
//! It uses the binaries of the workspace's test build (`cargo test/nextest --workspace`
//! builds every binary crate's binary for its integration tests).

use std::process::Command;

use crate::support;
use support::binary;

#[test]
fn the_test_mode_runs_every_process_and_leaves_a_complete_run_directory() {
    let runs = std::env::temp_dir().join(format!("mmrl-launcher-test-{}", std::process::id()));
    std::fs::create_dir_all(&runs).unwrap();
    let run_id = format!("launcher-test-{}", std::process::id());
    let first = Command::new(binary("mmrl"))
        .arg("--test")
        .arg("--set")
        .arg(format!("run.dir={:?}", runs.display().to_string()))
        .arg("--set")
        .arg(format!("run.id={run_id:?}"))
        .args(["--set", "learner.run.keep_checkpoint_every=100"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // While it runs, a second run with the same id (another folder) is refused before it
    // starts anything: the id namespaces the shared memory.
    let learner_log = runs.join(&run_id).join("logs").join("learner.log");
    let start = std::time::Instant::now();
    while !learner_log.is_file() && start.elapsed() < std::time::Duration::from_secs(120) {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    std::thread::sleep(std::time::Duration::from_secs(1));
    // While the run goes: eval.csv gets its rows as rounds complete, and the exporter's
    // TensorBoard events appear (they used to be written only at shutdown).
    let (eval_csv, tb) = (
        runs.join(&run_id).join("eval.csv"),
        runs.join(&run_id).join("tb"),
    );
    let live = |start: std::time::Instant| loop {
        let rows = std::fs::read_to_string(&eval_csv).map_or(0, |t| t.lines().count());
        let events = std::fs::read_dir(&tb).map_or(0, |d| {
            d.flatten()
                .filter(|e| e.file_name().to_string_lossy().starts_with("events."))
                .count()
        });
        if (rows >= 2 && events > 0) || start.elapsed() > std::time::Duration::from_secs(60) {
            break (rows, events);
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    let (rows, events) = live(std::time::Instant::now());
    let summary_written = runs.join(&run_id).join("summary.txt").is_file();
    assert!(
        rows >= 2 && events > 0 && !summary_written,
        "live files: {rows} eval.csv lines, {events} event files, summary written: {summary_written}"
    );
    let other = std::env::temp_dir().join(format!("mmrl-launcher-twin-{}", std::process::id()));
    let twin = Command::new(binary("mmrl"))
        .arg("--test")
        .args([
            "--set",
            &format!("run.dir={:?}", other.display().to_string()),
        ])
        .args(["--set", &format!("run.id={run_id:?}")])
        .output()
        .unwrap();
    let twin_err = String::from_utf8_lossy(&twin.stderr);
    assert!(
        !twin.status.success() && twin_err.contains("already running"),
        "{twin_err}"
    );
    assert!(
        !other.join(&run_id).exists(),
        "the refused run left its folder"
    );
    std::fs::remove_dir_all(&other).ok();
    let out = first.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "mmrl --test failed\n{stdout}\n{stderr}"
    );
    assert!(
        stdout.contains("0 failed") && !stdout.contains("FAIL"),
        "{stdout}"
    );
    let dir = runs.join(&run_id);
    for file in [
        "config.toml",
        "spec.toml",
        "metrics.csv",
        "episodes.csv",
        "eval.csv",
        "summary.txt",
        "videos/eval.gif",
        "plots/learning_curve.png",
        "tb/export-state.json",
    ] {
        let path = dir.join(file);
        assert!(
            path.is_file() && std::fs::metadata(&path).unwrap().len() > 0,
            "{} missing or empty",
            path.display()
        );
    }
    for log in ["replay", "learner", "actor-0", "eval", "tb-export"] {
        assert!(
            dir.join("logs").join(format!("{log}.log")).is_file(),
            "log of {log} missing"
        );
    }
    for folder in ["checkpoints", "replay"] {
        assert!(
            std::fs::read_dir(dir.join(folder))
                .unwrap()
                .next()
                .is_some(),
            "{folder}/ is empty"
        );
    }
    // One video per evaluation round is kept beside the newest (eval.gif).
    let rounds = std::fs::read_dir(dir.join("videos"))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("eval-v"))
        .count();
    assert!(rounds >= 1, "no per-round video in videos/");
    // The saved policy evaluates without a training run: two episodes, filmed at 64×64.
    let out = dir.join("evals").join("check");
    let eval = Command::new(binary("mmrl"))
        .arg("eval")
        .arg(&dir)
        .args([
            "--checkpoint",
            "200",
            "--episodes",
            "2",
            "--videos",
            "2",
            "--video-size",
            "64",
            "--perturbation",
            "occlusions",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let eval_out = String::from_utf8_lossy(&eval.stdout);
    assert!(
        eval.status.success(),
        "mmrl eval failed\n{eval_out}\n{}",
        String::from_utf8_lossy(&eval.stderr)
    );
    assert!(eval_out.contains("2 episodes, mean return"), "{eval_out}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["returns"].as_array().unwrap().len(), 2, "{summary}");
    assert_eq!(
        summary["learner_step"].as_u64(),
        Some(200),
        "the checkpoint kept at 200 updates: {summary}"
    );
    let gif = std::fs::read(out.join("episode-1.gif")).unwrap();
    assert_eq!(
        (
            u16::from_le_bytes([gif[6], gif[7]]),
            u16::from_le_bytes([gif[8], gif[9]])
        ),
        (64, 64),
        "the video's size"
    );
    let evaluated = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(
        evaluated.contains("occlusions"),
        "the occluders were not configured:\n{evaluated}"
    );
    let missing = Command::new(binary("mmrl"))
        .args(["eval", "/nonexistent-run"])
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&missing.stderr).contains("not an mmrl run directory"),
        "{missing:?}"
    );
    // The resolved config is complete: it names the run and the derived replay settings.
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    assert!(
        config.contains(&run_id) && config.contains("samples_per_insert"),
        "{config}"
    );
    // ... and every default of every section, resolved by the process that owns it.
    for key in [
        "every_frames = 0",
        "shadow_size = 0",
        "render_device = \"auto\"",
        "[replay.checkpoint]",
        "[learner.run]",
        "tensorboard = true",
    ] {
        assert!(config.contains(key), "config.toml lacks {key}:\n{config}");
    }
    assert!(
        mmrl_shared::ipc::run_files(&run_id).is_empty(),
        "shared memory left behind"
    );
    // progress.csv: the replay's timeline grows, and no step of the well-behaved actors was
    // rejected — in particular none of the first steps an actor sends before the replay
    // server has subscribed (they used to be lost, then dropped as out of order).
    let progress = std::fs::read_to_string(dir.join("progress.csv")).unwrap();
    let mut lines = progress.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let column = |name: &str| header.iter().position(|c| *c == name).unwrap();
    // Every column is a count but the two clocks (perf/unix_s, perf/wall_s).
    let clocks = [column("perf/unix_s"), column("perf/wall_s")];
    let rows: Vec<Vec<u64>> = lines
        .map(|l| {
            l.split(',')
                .enumerate()
                .filter(|(at, _)| !clocks.contains(at))
                .map(|(_, v)| v.parse::<u64>().unwrap())
                .collect()
        })
        .collect();
    let count_column = |name: &str| {
        let at = column(name);
        at - clocks.iter().filter(|&&c| c < at).count()
    };
    assert!(rows.len() >= 2, "progress.csv has {} rows", rows.len());
    let (inserts, rejected) = (count_column("agent_step"), count_column("replay/rejected"));
    let last = rows.last().unwrap();
    assert!(
        last[inserts] > rows[0][inserts],
        "inserts did not grow: {progress}"
    );
    assert_eq!(last[rejected], 0, "steps were rejected: {progress}");
    // The frame column is agent steps × the run's action repeat.
    let repeat = toml::from_str::<toml::Table>(&config).unwrap()["env"]["wrappers"]["action_repeat"]
        .as_integer()
        .unwrap() as u64;
    assert_eq!(
        last[count_column("frame")],
        repeat * last[inserts],
        "{progress}"
    );
    // Refused steps per reason, one column each, every row complete.
    let by_reason = count_column("replay/dropped_nan_reward");
    assert!(
        rows.iter().all(|r| r.len() == header.len() - 2),
        "ragged progress.csv: {progress}"
    );
    assert_eq!(last[by_reason], 0, "{progress}");
    std::fs::remove_dir_all(&runs).ok();
}

#[test]
fn a_bad_config_fails_before_any_process_starts_and_names_the_key() {
    let runs = std::env::temp_dir().join(format!("mmrl-launcher-bad-{}", std::process::id()));
    for (set, expected) in [
        ("run.actorz=2", "actorz"),
        ("env.task=\"dmc/no-such-task\"", "no-such-task"),
        ("replay.capacityy=5", "capacityy"),
        ("learner.agent.ddpg.batch_sise=5", "batch_sise"),
        ("run.actors=0", "run.actors"),
    ] {
        let out = Command::new(binary("mmrl"))
            .arg("--test")
            .arg("--set")
            .arg(format!("run.dir={:?}", runs.display().to_string()))
            .arg("--set")
            .arg(set)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{set} was accepted");
        assert!(
            stderr.contains(expected),
            "{set}: the error does not name {expected}:\n{stderr}"
        );
        assert!(
            !String::from_utf8_lossy(&out.stdout).contains("mmrl: run "),
            "{set}: a run started"
        );
        // Nothing stored half-way: no run directory is left behind.
        let left: Vec<_> = std::fs::read_dir(&runs)
            .map(|d| d.flatten().map(|e| e.path()).collect())
            .unwrap_or_default();
        assert!(left.is_empty(), "{set}: left {left:?}");
    }
    std::fs::remove_dir_all(&runs).ok();
}

#[test]
fn two_actors_end_their_uniform_phase_at_the_run_s_global_count() {
    // 1600 exploration steps for the run: the two actors' own steps at the end of their
    // uniform phases add up to about 1600 however the load splits them (counting its own
    // steps, each would explore 1600: 3200 together). The learner's 2200 updates keep the
    // run going well past them.
    let runs = std::env::temp_dir().join(format!("mmrl-launcher-explore-{}", std::process::id()));
    let run_id = format!("launcher-explore-{}", std::process::id());
    let out = Command::new(binary("mmrl"))
        .arg("--test")
        .args([
            "--actors",
            "2",
            "--set",
            "actor.exploration_steps=1600",
            "--set",
            "replay.stats_period_s=0.5",
        ])
        .args(["--set", "learner.run.max_updates=2200"])
        .args([
            "--set",
            &format!("run.dir={:?}", runs.display().to_string()),
            "--set",
            &format!("run.id={run_id:?}"),
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "mmrl --test failed\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let field = |line: &str, key: &str| -> Option<u64> {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(&format!("{key}=")))
            .and_then(|v| v.parse().ok())
    };
    let mut own_total = 0;
    let mut lines = Vec::new();
    for actor in 0..2 {
        let log = std::fs::read_to_string(
            runs.join(&run_id)
                .join("logs")
                .join(format!("actor-{actor}.log")),
        )
        .unwrap();
        let log = support::strip_ansi(&log);
        let line = log
            .lines()
            .find(|l| l.contains("actor/exploration_done"))
            .unwrap_or_else(|| panic!("actor-{actor} never ended its uniform phase:\n{log}"));
        let (run_steps, own_steps) = (
            field(line, "run_env_steps").unwrap(),
            field(line, "agent_steps").unwrap(),
        );
        assert!(
            run_steps >= 1600,
            "actor-{actor} ended at run step {run_steps}: {line}"
        );
        own_total += own_steps;
        lines.push(line.to_string());
    }
    // Halfway between the run's count (1600) and two actors each counting alone (3200).
    assert!(
        own_total < 2400,
        "the actors explored {own_total} of their own steps together, as if each were alone:\n{}",
        lines.join("\n")
    );
    std::fs::remove_dir_all(&runs).ok();
}

#[test]
fn a_run_without_an_image_modality_renders_stores_and_sends_no_frame() {
    // A state agent (proprio + privileged state) on a task with pixels off: the spec says
    // "no image", the actors load no GL driver, the replay stores only the vectors and the
    // learner trains on batches whose image arrays are empty.
    let runs = std::env::temp_dir().join(format!("mmrl-launcher-blind-{}", std::process::id()));
    let run_id = format!("launcher-blind-{}", std::process::id());
    let out = Command::new(binary("mmrl"))
        .arg("--test")
        .args([
            "--set",
            "env.dmc.pixels=false",
            "--set",
            "learner.agent.network.modalities=[\"proprio\", \"state\"]",
        ])
        .args(["--set", "learner.run.max_updates=400"])
        // The run is shorter than one stats period: the replay's last stats, sent on its
        // way out, are all the launcher learns of its steps (the check "steps stored in
        // the replay" fails without them).
        .args(["--set", "replay.stats_period_s=600"])
        .args([
            "--set",
            &format!("run.dir={:?}", runs.display().to_string()),
            "--set",
            &format!("run.id={run_id:?}"),
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "mmrl --test failed\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("PASS no eval video (the task has no image)")
            && stdout.contains("0 failed"),
        "{stdout}"
    );
    let dir = runs.join(&run_id);
    let spec = mmrl_shared::spec_file::SpecFile::read(&dir.join("spec.toml")).unwrap();
    assert!(!spec.has_image() && spec.frame_bytes() == 0, "{spec}");
    assert!(
        !dir.join("videos").join("eval.gif").exists(),
        "a video of no image was written"
    );
    let log = |name: &str| {
        support::strip_ansi(
            &std::fs::read_to_string(dir.join("logs").join(format!("{name}.log"))).unwrap(),
        )
    };
    for actor in ["actor-0", "eval"] {
        let text = log(actor);
        let line = text
            .lines()
            .find(|l| l.contains("actor/renderer"))
            .unwrap_or_else(|| panic!("{actor}: {text}"));
        assert!(
            line.contains("loaded=[]"),
            "{actor} loaded a GL driver: {line}"
        );
    }
    // The replay's record is the step's vectors only: 4 bytes per proprio, state and
    // action value (and the table's own metadata), no frame.
    let replay = log("replay");
    let line = replay
        .lines()
        .find(|l| l.contains("replay table ready"))
        .unwrap_or_else(|| panic!("{replay}"));
    let bytes: usize = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("bytes_per_step="))
        .unwrap()
        .parse()
        .unwrap();
    let vectors = 4 * (spec.proprio_size + spec.state_size + spec.action_size) as usize;
    assert!(
        bytes >= vectors && bytes < vectors + 256,
        "{bytes} bytes a step for {vectors} bytes of vectors: {line}"
    );
    let metrics = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    assert!(
        metrics
            .lines()
            .next()
            .unwrap()
            .contains("losses/critic_loss")
            && metrics.lines().count() >= 3,
        "{metrics}"
    );
    std::fs::remove_dir_all(&runs).ok();
}
