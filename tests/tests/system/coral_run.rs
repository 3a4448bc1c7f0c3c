//! CoRAL end to end through the distributed system: `mmrl --test
//! deploy/configs/coral-test.toml` starts the real replay server, a CoRAL learner, an actor
//! with two env slots running the RSSM filter, and the evaluator, at toy sizes over real
//! iceoryx2 shared memory. Every test-mode stage must pass, and beyond them: the learner
//! trained on sub-sequences (CoRAL's representation and SAC metrics; CoRAL refuses
//! transition batches), the replay's ratio came from the CoRAL mapping (`samples_per_insert
//! = updates_per_step × batch_size` sub-sequences), the actor and the evaluator loaded the
//! learner's weights into their filter's network (its layout hash matched), training and
//! evaluation episodes ran on learned weights, and the shutdown was clean.

use std::process::Command;

use crate::support;
use support::{binary, strip_ansi};

/// Column `name` of a CSV text, parsed as f64, one value per row.
fn column(csv: &str, name: &str) -> Vec<f64> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let index = header
        .iter()
        .position(|c| *c == name)
        .unwrap_or_else(|| panic!("no column {name} in {header:?}"));
    lines
        .map(|l| {
            l.split(',')
                .nth(index)
                .and_then(|v| v.parse().ok())
                .unwrap_or(f64::NAN)
        })
        .collect()
}

#[test]
fn a_tiny_coral_run_trains_on_sequences_and_its_weights_reach_the_actors_filter() {
    let runs = std::env::temp_dir().join(format!("mmrl-coral-run-{}", std::process::id()));
    std::fs::create_dir_all(&runs).unwrap();
    let run_id = format!("coral-run-{}", std::process::id());
    let config =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/coral-test.toml");
    let out = Command::new(binary("mmrl"))
        .arg("--test")
        .arg(&config)
        .arg("--set")
        .arg(format!("run.dir={:?}", runs.display().to_string()))
        .arg("--set")
        .arg(format!("run.id={run_id:?}"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "mmrl --test coral-test.toml failed\n{stdout}\n{stderr}"
    );
    assert!(
        stdout.contains(" 0 failed") && !stdout.contains("FAIL"),
        "{stdout}"
    );
    let dir = runs.join(&run_id);
    let read = |name: &str| {
        std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
    };

    // The learner ran CoRAL updates (representation and SAC metrics) to max_updates.
    let metrics = read("metrics.csv");
    let updates = column(&metrics, "train/update");
    assert_eq!(updates.last().copied(), Some(150.0), "{metrics}");
    for name in [
        "losses/image_nce",
        "losses/proprio_nll",
        "train/kl",
        "losses/critic_loss",
    ] {
        let values = column(&metrics, name);
        assert!(
            !values.is_empty() && values.iter().all(|v| v.is_finite()),
            "{name}: {values:?}"
        );
    }
    assert!(
        column(&metrics, "replay/samples")
            .last()
            .is_some_and(|&s| s > 0.0),
        "{metrics}"
    );
    // The replay's ratio is CoRAL's mapping: 0.5 updates per step × 4 sub-sequences.
    let resolved: toml::Table = toml::from_str(&read("config.toml")).unwrap();
    let replay = &resolved["replay"];
    assert_eq!(
        replay["rate_limiter"]["samples_per_insert"].as_float(),
        Some(2.0),
        "{replay}"
    );
    assert_eq!(replay["n_step"].as_integer(), Some(1), "{replay}");

    // The actor and the evaluator loaded learner weights into the CoRAL network.
    for log in ["actor-0", "eval"] {
        let text = strip_ansi(&read(&format!("logs/{log}.log")));
        assert!(
            text.contains("loaded policy weights"),
            "{log} never loaded weights:\n{text}"
        );
        assert!(
            !text.contains("refused weights"),
            "{log} refused weights:\n{text}"
        );
    }
    // Training episodes from both env slots and an evaluation ran on learned weights.
    let episodes = read("episodes.csv");
    let (eval, version, slot) = (
        column(&episodes, "eval"),
        column(&episodes, "policy_version"),
        column(&episodes, "env_slot"),
    );
    for s in [0.0, 1.0] {
        assert!(
            (0..eval.len()).any(|i| eval[i] == 0.0 && slot[i] == s && version[i] > 0.0),
            "no training episode of slot {s} on learned weights:\n{episodes}"
        );
    }
    assert!(
        (0..eval.len()).any(|i| eval[i] == 1.0 && version[i] > 0.0),
        "{episodes}"
    );
    let curve = read("eval.csv");
    assert!(
        column(&curve, "eval/policy_version")
            .iter()
            .any(|&v| v > 0.0),
        "{curve}"
    );
    assert!(
        column(&curve, "eval/mean_return")
            .iter()
            .all(|r| r.is_finite()),
        "{curve}"
    );
    assert!(
        mmrl_shared::ipc::run_files(&run_id).is_empty(),
        "shared memory left behind"
    );
    std::fs::remove_dir_all(&runs).ok();
}

#[test]
fn the_concat_variant_reads_proprio_from_the_replay_outside_the_rssm() {
    // Concat: an image-only RSSM, proprio projected beside it into the actor's and the
    // critics' input. The learner must still ask the replay for proprio (it once did not,
    // and failed at its first batch: "modality Proprio is configured but the input has none").
    let runs = std::env::temp_dir().join(format!("mmrl-coral-concat-{}", std::process::id()));
    std::fs::create_dir_all(&runs).unwrap();
    let run_id = format!("coral-concat-{}", std::process::id());
    let config =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/coral-test.toml");
    let out = Command::new(binary("mmrl"))
        .arg("--test")
        .arg(&config)
        .args([
            "--set",
            &format!("run.dir={:?}", runs.display().to_string()),
        ])
        .args(["--set", &format!("run.id={run_id:?}")])
        .args(["--set", "learner.agent.network.modalities=[\"image\"]"])
        .args(["--set", "learner.agent.network.concat_proprio=true"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "mmrl --test (Concat) failed\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let metrics = std::fs::read_to_string(runs.join(&run_id).join("metrics.csv")).unwrap();
    assert_eq!(
        column(&metrics, "train/update").last().copied(),
        Some(150.0),
        "{metrics}"
    );
    let nce = column(&metrics, "losses/image_nce");
    assert!(
        !nce.is_empty() && nce.iter().all(|v| v.is_finite()),
        "{metrics}"
    );
    // Proprio is not in the RSSM: no proprio loss.
    assert!(
        !metrics
            .lines()
            .next()
            .unwrap_or_default()
            .contains("losses/proprio"),
        "{metrics}"
    );
    assert!(
        mmrl_shared::ipc::run_files(&run_id).is_empty(),
        "shared memory left behind"
    );
    std::fs::remove_dir_all(&runs).ok();
}
