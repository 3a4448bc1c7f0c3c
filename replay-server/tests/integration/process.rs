//! Multi-process test of the `mmrl-replay` binary over the run's real iceoryx2 services:
//! steps published by this process are served back as batches; the server is SIGKILLed
//! mid-run and restarted, and its tables come back as of the last checkpoint with nothing
//! half-written served; SIGTERM ends it cleanly with a final checkpoint.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use mmrl_shared::batch::BatchView;
use mmrl_shared::ipc::{RunIpc, RunLimits, StepParts, write_step};
use mmrl_shared::wire::{
    EnvSpec, EnvSpecParams, ReplayStats, SCHEMA_VERSION, SampleRequest, StepHeader, batch_status,
    sample_kind, step_flags,
};

const SPEC_TOML: &str = "task = \"test/process\"\nimage = [3, 8, 8]\nproprio_size = 4\nstate_size = 2\n\
                         action_low = [-1.0, -1.0]\naction_high = [1.0, 1.0]\nframe_stack = 3\n";

fn spec() -> EnvSpec {
    EnvSpec::new(&EnvSpecParams {
        task: "test/process",
        image: (3, 8, 8),
        proprio_size: 4,
        state_size: 2,
        action_low: &[-1.0, -1.0],
        action_high: &[1.0, 1.0],
        frame_stack: 3,
    })
    .unwrap()
}

/// Kills the server when a failing test unwinds.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start_server(dir: &Path, run_id: &str) -> Server {
    Server(
        Command::new(env!("CARGO_BIN_EXE_mmrl-replay"))
            .args(["--run-id", run_id, "--actors", "2"])
            .arg("--spec")
            .arg(dir.join("spec.toml"))
            .arg("--config")
            .arg(dir.join("replay.toml"))
            .env("RUST_LOG", "warn")
            .spawn()
            .expect("starting mmrl-replay"),
    )
}

/// Frame byte of global step `id` (one publisher, so ids follow publish order).
fn frame_of(id: u64) -> Vec<u8> {
    (0..192).map(|i| (id as usize * 7 + i) as u8).collect()
}

/// (status, keys, rewards, obs) of one response.
type Answer = (u32, Vec<u64>, Vec<f32>, Vec<u8>);

fn reward_of(id: u64) -> f32 {
    (id % 10) as f32 * 0.5
}

#[test]
fn serves_batches_survives_sigkill_and_stops_on_sigterm() {
    let run_id = format!("replay-proc-{}", std::process::id());
    let dir: PathBuf = std::env::temp_dir().join(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("spec.toml"), SPEC_TOML).unwrap();
    let checkpoints = dir.join("checkpoints");
    std::fs::write(
        dir.join("replay.toml"),
        format!(
            "capacity = 5000\nworkers = 2\nstats_period_s = 0.1\n[rate_limiter]\nmin_size_to_sample = 1\n\
             [checkpoint]\ndir = {:?}\nperiod_s = 0.3\n",
            checkpoints.display().to_string()
        ),
    )
    .unwrap();
    let spec = spec();
    let layout = spec.step_layout();
    let mut server = start_server(&dir, &run_id);

    // Named like actor 0's process: the server closes the open episodes of actors whose
    // node is gone.
    let ipc = RunIpc::join(
        &run_id,
        "actor-0",
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )
    .unwrap();
    let steps = ipc.steps(&spec).unwrap();
    let publisher = ipc
        .step_publisher(&steps, &spec, Duration::from_secs(5))
        .unwrap();
    let client = ipc.sample_client(&spec).unwrap();
    let stats_sub = ipc
        .replay_stats()
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();

    let request = |batch: u32, timeout_ms: u32| SampleRequest {
        schema_version: SCHEMA_VERSION,
        kind: sample_kind::TRANSITIONS,
        batch,
        n_step: 1,
        sequence_len: 0,
        timeout_ms,
        gamma: 0.5,
        modalities: 0,
        request_id: 7,
        layout_hash: spec.layout_hash,
    };
    // One round trip; None when no answer came within `wait`.
    let ask = |batch: u32, wait: Duration| -> Option<Answer> {
        let pending = client.send_copy(request(batch, 200)).ok()?;
        let start = Instant::now();
        while start.elapsed() < wait {
            if let Some(response) = pending.receive().unwrap() {
                let header = *response.user_header();
                if header.status != batch_status::OK {
                    return Some((header.status, vec![], vec![], vec![]));
                }
                let view = BatchView::parse(response.payload()).unwrap();
                return Some((
                    header.status,
                    view.u64s("key").unwrap(),
                    view.f32s("reward").unwrap(),
                    view.u8s("obs").unwrap().to_vec(),
                ));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        None
    };
    let wait_for_server = |timeout: Duration| {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if ask(1, Duration::from_millis(500)).is_some() {
                return true;
            }
        }
        false
    };
    assert!(
        wait_for_server(Duration::from_secs(20)),
        "the server never answered"
    );

    let mut next_id = 0u64;
    let publish_episode = |len: u32, next_id: &mut u64| {
        let episode = *next_id;
        for index in 0..len {
            let flags = if index == 0 {
                step_flags::FIRST
            } else if index + 1 == len {
                step_flags::TERMINAL
            } else {
                0
            };
            let id = *next_id;
            let header = StepHeader {
                schema_version: SCHEMA_VERSION,
                actor: 0,
                env_slot: 0,
                step_index: index,
                episode,
                policy_version: 0,
                layout_hash: spec.layout_hash,
                reward: if index == 0 { 0.0 } else { reward_of(id) },
                discount: if flags == step_flags::TERMINAL {
                    0.0
                } else {
                    1.0
                },
                flags,
                reserved: [0; 7],
            };
            let frame = frame_of(id);
            let parts = StepParts {
                frame: &frame,
                proprio: &[0.0; 4],
                state: &[0.0; 2],
                action: &[0.1, -0.1],
            };
            write_step(&publisher, &layout, &header, parts)
                .unwrap()
                .send()
                .unwrap();
            *next_id += 1;
        }
    };
    let check = |keys: &[u64], rewards: &[f32], obs: &[u8], sent: u64| {
        assert!(!keys.is_empty());
        for (row, &key) in keys.iter().enumerate() {
            assert!(key < sent, "key {key} was never sent ({sent} sent)");
            assert_eq!(rewards[row], reward_of(key + 1), "reward of key {key}");
            // The newest frame of the stack is the step's own.
            let stack = &obs[row * 576..(row + 1) * 576];
            assert_eq!(&stack[384..], &frame_of(key)[..], "frame of key {key}");
        }
    };
    for _ in 0..8 {
        publish_episode(40, &mut next_id);
    }
    let sent_before_checkpoint = next_id;
    let mut served = None;
    let start = Instant::now();
    while served.is_none() && start.elapsed() < Duration::from_secs(10) {
        let answer = ask(64, Duration::from_secs(2));
        if let Some((batch_status::OK, keys, rewards, obs)) = answer {
            let stats: Option<ReplayStats> = stats_sub.receive().unwrap().map(|s| *s.payload());
            if stats.is_some_and(|s| s.size == sent_before_checkpoint) {
                served = Some((keys, rewards, obs));
            }
        }
    }
    let (keys, rewards, obs) = served.expect("all steps stored and served");
    check(&keys, &rewards, &obs, next_id);

    // Wait for a checkpoint that covers everything sent so far (period 0.3 s).
    std::thread::sleep(Duration::from_millis(1200));
    assert!(
        std::fs::read_dir(&checkpoints).unwrap().count() > 0,
        "no checkpoint written"
    );
    for _ in 0..3 {
        publish_episode(40, &mut next_id);
    }
    server.0.kill().unwrap(); // SIGKILL
    server.0.wait().unwrap();
    while stats_sub.receive().unwrap().is_some() {} // the dead server's last stats

    let mut server = start_server(&dir, &run_id);
    assert!(
        wait_for_server(Duration::from_secs(20)),
        "the restarted server never answered"
    );
    let start = Instant::now();
    let mut restored = None;
    while restored.is_none() && start.elapsed() < Duration::from_secs(10) {
        if let Some(stats) = stats_sub.receive().unwrap().map(|s| *s.payload()) {
            restored = Some(stats);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let restored = restored.expect("stats from the restarted server");
    assert!(
        restored.size >= sent_before_checkpoint && restored.size <= next_id,
        "restored {} steps; {sent_before_checkpoint} were checkpointed, {next_id} sent",
        restored.size
    );
    let Some((batch_status::OK, keys, rewards, obs)) = ask(128, Duration::from_secs(5)) else {
        panic!("no batch from the restored table");
    };
    check(&keys, &rewards, &obs, restored.size);

    // Actor 1 publishes an open episode of 6 steps and its process goes away: after the
    // liveness check its episode ends as truncated, so its last steps become sampleable.
    let first_id = restored.size;
    {
        let peer = RunIpc::join(
            &run_id,
            "actor-1",
            RunLimits {
                actors: 2,
                evaluators: 0,
            },
        )
        .unwrap();
        let steps = peer.steps(&spec).unwrap();
        let publisher = peer
            .step_publisher(&steps, &spec, Duration::from_secs(5))
            .unwrap();
        for index in 0..6u32 {
            let header = StepHeader {
                schema_version: SCHEMA_VERSION,
                actor: 1,
                env_slot: 0,
                step_index: index,
                episode: 1,
                policy_version: 0,
                layout_hash: spec.layout_hash,
                reward: if index == 0 {
                    0.0
                } else {
                    reward_of(first_id + u64::from(index))
                },
                discount: 1.0,
                flags: if index == 0 { step_flags::FIRST } else { 0 },
                reserved: [0; 7],
            };
            let frame = frame_of(first_id + u64::from(index));
            let parts = StepParts {
                frame: &frame,
                proprio: &[0.0; 4],
                state: &[0.0; 2],
                action: &[0.1, -0.1],
            };
            write_step(&publisher, &layout, &header, parts)
                .unwrap()
                .send()
                .unwrap();
        }
        std::thread::sleep(Duration::from_millis(200));
        let Some((batch_status::OK, keys, _, _)) = ask(4096, Duration::from_secs(5)) else {
            panic!("no batch while actor 1 lives");
        };
        assert!(
            keys.contains(&(first_id + 2)),
            "n_step 3: step 2 of 6 is ready"
        );
        assert!(
            !keys.contains(&(first_id + 3)),
            "the open episode's last steps wait for their window"
        );
    }
    std::thread::sleep(Duration::from_millis(1500));
    let Some((batch_status::OK, keys, rewards, obs)) = ask(4096, Duration::from_secs(5)) else {
        panic!("no batch after actor 1 died");
    };
    assert!(
        keys.contains(&(first_id + 3)) && keys.contains(&(first_id + 4)),
        "truncated episode's steps served"
    );
    assert!(
        !keys.contains(&(first_id + 5)),
        "the last step of an episode is never an item"
    );
    check(&keys, &rewards, &obs, first_id + 6);

    // SIGTERM: a clean exit after a final checkpoint.
    let files_before = std::fs::read_dir(&checkpoints).unwrap().count();
    // SAFETY: plain kill(2) on our child.
    unsafe { libc::kill(server.0.id() as i32, libc::SIGTERM) };
    let status = server.0.wait().unwrap();
    assert!(status.success(), "{status:?}");
    assert!(std::fs::read_dir(&checkpoints).unwrap().count() >= files_before.min(2));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Starts a server with checkpoints far apart (none falls in the test) and the given
/// journal period, stores `steps` steps of one actor, waits `settle` after the server
/// reported them stored, SIGKILLs it and restarts it; returns the restored table's size.
fn stored_after_a_kill(name: &str, journal_period_s: f64, steps: u32, settle: Duration) -> u64 {
    let run_id = format!("replay-{name}-{}", std::process::id());
    let dir: PathBuf = std::env::temp_dir().join(&run_id);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("spec.toml"), SPEC_TOML).unwrap();
    let checkpoints = dir.join("checkpoints");
    std::fs::write(
        dir.join("replay.toml"),
        format!(
            "capacity = 5000\nstats_period_s = 0.05\n[rate_limiter]\nmin_size_to_sample = 1\n\
             [checkpoint]\ndir = {:?}\nperiod_s = 3600\njournal_period_s = {journal_period_s}\n",
            checkpoints.display().to_string()
        ),
    )
    .unwrap();
    let spec = spec();
    let layout = spec.step_layout();
    let ipc = RunIpc::join(
        &run_id,
        "actor-0",
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )
    .unwrap();
    let stats_sub = ipc
        .replay_stats()
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    let latest_size = |timeout: Duration, want: Option<u64>| -> Option<u64> {
        let start = Instant::now();
        let mut size = None;
        while start.elapsed() < timeout {
            while let Some(stats) = stats_sub.receive().unwrap() {
                size = Some(stats.payload().size);
            }
            if size.is_some() && (want.is_none() || size == want) {
                return size;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        size
    };
    let mut server = start_server(&dir, &run_id);
    assert!(
        latest_size(Duration::from_secs(20), None).is_some(),
        "the server never reported"
    );
    let steps_service = ipc.steps(&spec).unwrap();
    let publisher = ipc
        .step_publisher(&steps_service, &spec, Duration::from_secs(5))
        .unwrap();
    for id in 0..steps {
        let flags = if id == 0 { step_flags::FIRST } else { 0 };
        let header = StepHeader {
            schema_version: SCHEMA_VERSION,
            actor: 0,
            env_slot: 0,
            step_index: id,
            episode: 1,
            policy_version: 0,
            layout_hash: spec.layout_hash,
            reward: if id == 0 {
                0.0
            } else {
                reward_of(u64::from(id))
            },
            discount: 1.0,
            flags,
            reserved: [0; 7],
        };
        let frame = frame_of(u64::from(id));
        let parts = StepParts {
            frame: &frame,
            proprio: &[0.0; 4],
            state: &[0.0; 2],
            action: &[0.1, -0.1],
        };
        write_step(&publisher, &layout, &header, parts)
            .unwrap()
            .send()
            .unwrap();
        if id % 50 == 49 {
            // In rounds the subscriber's buffer holds.
            latest_size(Duration::from_secs(20), Some(u64::from(id + 1)));
        }
    }
    assert_eq!(
        latest_size(Duration::from_secs(20), Some(u64::from(steps))),
        Some(u64::from(steps)),
        "every step stored before the kill"
    );
    std::thread::sleep(settle);
    server.0.kill().unwrap(); // SIGKILL
    server.0.wait().unwrap();
    while stats_sub.receive().unwrap().is_some() {} // the dead server's last stats
    let _server = start_server(&dir, &run_id);
    let restored = latest_size(Duration::from_secs(20), None).expect("the restarted server");
    let _ = std::fs::remove_dir_all(&dir);
    restored
}

#[test]
fn a_sigkill_loses_no_step_stored_a_second_before_and_without_the_journal_it_loses_all() {
    // Journal every 0.25 s, the kill 1 s after the last step was stored: nothing is lost,
    // although no checkpoint was ever written.
    assert_eq!(
        stored_after_a_kill("journal-kill", 0.25, 300, Duration::from_secs(1)),
        300
    );
    // The same without the journal: everything since the (never written) checkpoint.
    assert_eq!(
        stored_after_a_kill("no-journal-kill", 0.0, 300, Duration::from_secs(1)),
        0
    );
}
