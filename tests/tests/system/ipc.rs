//! Multi-process tests of the data plane: real `ipc-peer` processes publish real-size steps
//! over iceoryx2 shared memory to a subscriber in the test process, which validates every
//! step as the replay server does.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use std::collections::HashMap;
use std::os::unix::fs::PermissionsExt;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mmrl_shared::ipc::{RunIpc, RunLimits, StepSubscriber, run_prefix};
use mmrl_shared::validate::{EpisodeTracker, RejectionCounts, StreamEvent, check_step};
use mmrl_shared::wire::EnvSpec;
use mmrl_tests::{EPISODE_LEN, frame_byte, proprio_value, real_size_spec};

use crate::support::{self, PEER, TestRun};

fn publisher(run: &str, actor: u32, count: u64, extra: &[&str]) -> Child {
    Command::new(PEER)
        .args([
            "publish",
            "--run",
            run,
            "--actor",
            &actor.to_string(),
            "--count",
            &count.to_string(),
        ])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn ipc-peer")
}

/// The test's subscriber: validates every step, checks order and content per actor.
struct Collector {
    spec: EnvSpec,
    subscriber: StepSubscriber,
    tracker: EpisodeTracker,
    rejections: RejectionCounts,
    /// Global step numbers (the peer's `reward`) received per actor, in arrival order.
    steps: HashMap<u32, Vec<u64>>,
    content_errors: usize,
    restarts: usize,
}

impl Collector {
    fn new(ipc: &RunIpc, spec: EnvSpec) -> Self {
        let service = ipc.steps(&spec).unwrap();
        let subscriber = service.subscriber_builder().create().unwrap();
        Collector {
            spec,
            subscriber,
            tracker: EpisodeTracker::new(),
            rejections: RejectionCounts::default(),
            steps: HashMap::new(),
            content_errors: 0,
            restarts: 0,
        }
    }

    fn drain(&mut self) -> usize {
        let layout = self.spec.step_layout();
        let mut got = 0;
        while let Some(sample) = self.subscriber.receive().unwrap() {
            got += 1;
            let header = *sample.user_header();
            let payload = sample.payload();
            let verdict = check_step(&self.spec, &header, payload)
                .and_then(|()| self.tracker.accept(&header));
            match verdict {
                Err(rejection) => self.rejections.count(&rejection),
                Ok(event) => {
                    if event
                        == (StreamEvent::Starts {
                            truncated_previous: true,
                        })
                    {
                        self.restarts += 1;
                    }
                    let step = header.reward as u64;
                    let frame = layout.frame(payload);
                    let frame_ok = frame
                        .iter()
                        .enumerate()
                        .all(|(i, &b)| b == frame_byte(header.actor, step, i));
                    let mut proprio = vec![0.0; layout.proprio_len];
                    layout.proprio(payload, &mut proprio);
                    let proprio_ok = proprio
                        .iter()
                        .enumerate()
                        .all(|(i, &v)| v == proprio_value(header.actor, step, i));
                    if !(frame_ok && proprio_ok) {
                        self.content_errors += 1;
                    }
                    self.steps.entry(header.actor).or_default().push(step);
                }
            }
        }
        got
    }

    fn drain_until(&mut self, timeout: Duration, mut done: impl FnMut(&Self) -> bool) -> bool {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if self.drain() == 0 {
                if done(self) {
                    return true;
                }
                std::thread::sleep(Duration::from_micros(200));
            }
        }
        done(self)
    }

    fn count(&self, actor: u32) -> usize {
        self.steps.get(&actor).map_or(0, Vec::len)
    }
}

/// A peer's output once it exited (at most 60 s).
fn finish(child: Child) -> std::process::Output {
    support::finish(child, Duration::from_secs(60))
}

#[test]
fn steps_flow_from_two_publisher_processes_without_loss_or_reordering() {
    let run = TestRun::new("flow");
    let spec = real_size_spec(42).unwrap();
    let ipc = RunIpc::join(
        &run,
        "subscriber",
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )
    .unwrap();
    let mut collector = Collector::new(&ipc, spec);
    let count = 3000u64;
    let peers = [
        publisher(&run, 0, count, &[]),
        publisher(&run, 1, count, &[]),
    ];
    let done = collector.drain_until(Duration::from_secs(60), |c| {
        c.count(0) == count as usize && c.count(1) == count as usize
    });
    for peer in peers {
        let out = finish(peer);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    assert!(
        done,
        "received {} and {} of {count}",
        collector.count(0),
        collector.count(1)
    );
    for actor in [0, 1] {
        let expected: Vec<u64> = (0..count).collect();
        assert_eq!(
            collector.steps[&actor], expected,
            "actor {actor} lost or reordered steps"
        );
    }
    assert_eq!(collector.content_errors, 0);
    assert_eq!(
        collector.rejections.total(),
        0,
        "{:?}",
        collector.rejections.nonzero()
    );
}

#[test]
fn a_sigkilled_publisher_is_cleaned_up_and_its_restart_goes_on() {
    let run = TestRun::new("kill");
    let spec = real_size_spec(42).unwrap();
    let ipc = RunIpc::join(
        &run,
        "subscriber",
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )
    .unwrap();
    let mut collector = Collector::new(&ipc, spec);
    let mut victim = publisher(&run, 0, 1_000_000, &["--sleep-us", "200"]);
    assert!(collector.drain_until(Duration::from_secs(30), |c| c.count(0) >= 150));
    // SIGKILL mid-stream: no chance to clean up.
    victim.kill().unwrap();
    victim.wait().unwrap();
    collector.drain();
    let before = collector.count(0);
    assert!(before >= 150);

    // The restarted actor starts a new episode; its join removes the dead node's resources.
    let restart = publisher(&run, 0, 250, &["--first-episode", "1000"]);
    assert!(collector.drain_until(Duration::from_secs(30), |c| c.count(0) == before + 250));
    let out = finish(restart);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The old episode (open when killed) is reported as cut, unless the kill fell exactly
    // between two episodes.
    let cut_mid_episode = !(before as u64).is_multiple_of(EPISODE_LEN);
    assert_eq!(collector.restarts, usize::from(cut_mid_episode));
    let tail: Vec<u64> = collector.steps[&0][before..].to_vec();
    assert_eq!(
        tail,
        (0..250).collect::<Vec<u64>>(),
        "the restart's steps arrive in order"
    );
    assert_eq!(collector.content_errors, 0);
    assert_eq!(
        collector.rejections.total(),
        0,
        "{:?}",
        collector.rejections.nonzero()
    );

    // No dead node of this run is left.
    let dead = ipc.dead_node_count().unwrap();
    assert_eq!(dead, 0, "dead nodes left after the restart");
}

#[test]
fn a_peer_with_another_layout_is_refused_with_both_specs() {
    let run = TestRun::new("mismatch");
    let spec = real_size_spec(42).unwrap();
    // The same limits as the peer's: a process asking for more publishers than the
    // service was created with is refused too (DoesNotSupportRequestedAmountOfPublishers).
    let ipc = RunIpc::join(
        &run,
        "owner",
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )
    .unwrap();
    let _service = ipc.steps(&spec).unwrap();
    let out = Command::new(PEER)
        .args(["open-steps", "--run", &run, "--proprio", "40"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the mismatched peer must fail");
    assert!(stderr.contains("another environment layout"), "{stderr}");
    assert!(
        stderr.contains("proprio=42") && stderr.contains("proprio=40"),
        "{stderr}"
    );
    // The same layout opens fine.
    let out = Command::new(PEER)
        .args(["open-steps", "--run", &run, "--proprio", "42"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn two_runs_on_one_host_do_not_see_each_other() {
    let (run_a, run_b) = (TestRun::new("iso-a"), TestRun::new("iso-b"));
    assert_ne!(run_prefix(&run_a), run_prefix(&run_b));
    let spec = real_size_spec(42).unwrap();
    let limits = RunLimits {
        actors: 2,
        evaluators: 0,
    };
    let ipc_a = RunIpc::join(&run_a, "sub-a", limits).unwrap();
    let ipc_b = RunIpc::join(&run_b, "sub-b", limits).unwrap();
    let mut in_a = Collector::new(&ipc_a, spec);
    let mut in_b = Collector::new(&ipc_b, spec);
    let peer = publisher(&run_b, 0, 500, &[]);
    assert!(in_b.drain_until(Duration::from_secs(30), |c| c.count(0) == 500));
    assert!(finish(peer).status.success());
    in_a.drain();
    assert_eq!(in_a.count(0), 0, "run A received run B's steps");
    assert_eq!(in_a.rejections.total(), 0);
}

#[test]
fn malformed_steps_are_rejected_counted_and_never_passed_on() {
    let run = TestRun::new("malformed");
    let spec = real_size_spec(42).unwrap();
    let ipc = RunIpc::join(
        &run,
        "subscriber",
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )
    .unwrap();
    let mut collector = Collector::new(&ipc, spec);
    let kinds = [
        ("wrong-length", "dropped_payload_length"),
        ("nan-reward", "dropped_nan_reward"),
        ("action-out-of-bounds", "dropped_action_bounds"),
        ("unknown-version", "dropped_schema_version"),
    ];
    // Drain while each peer lives: iceoryx2 drops the undelivered samples of a publisher
    // that has gone.
    let mut expected = 0;
    for (kind, _) in kinds {
        let peer = publisher(&run, 0, 20, &["--malformed", kind]);
        expected += 20;
        let all = collector.drain_until(Duration::from_secs(20), |c| {
            c.rejections.total() == expected
        });
        let out = finish(peer);
        assert!(
            out.status.success(),
            "{kind}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            all,
            "{kind}: {:?} good {}",
            collector.rejections.nonzero(),
            collector.count(0)
        );
    }
    assert_eq!(collector.count(0), 0, "a malformed step was passed on");
    let counts: HashMap<_, _> = collector.rejections.nonzero().into_iter().collect();
    for (kind, reason) in kinds {
        assert_eq!(
            counts.get(reason),
            Some(&20),
            "{kind} → {reason}: {counts:?}"
        );
    }
}

#[test]
fn a_runs_shared_memory_is_readable_and_writable_by_its_owner_only() {
    let run = TestRun::new("perm");
    let spec = real_size_spec(42).unwrap();
    let ipc = RunIpc::join(
        &run,
        "owner",
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )
    .unwrap();
    let service = ipc.steps(&spec).unwrap();
    let _subscriber = service.subscriber_builder().create().unwrap();
    let _publisher = ipc
        .step_publisher(&service, &spec, Duration::from_millis(10))
        .unwrap();
    let prefix = run_prefix(&run);
    let mut segments = 0;
    for entry in std::fs::read_dir("/dev/shm").unwrap() {
        let entry = entry.unwrap();
        if entry.file_name().to_string_lossy().starts_with(&prefix) {
            segments += 1;
            let mode = entry.metadata().unwrap().permissions().mode();
            assert_eq!(mode & 0o077, 0, "{:?} has mode {mode:o}", entry.path());
        }
    }
    assert!(
        segments > 0,
        "no shared-memory segment of the run found under /dev/shm"
    );
    // The static service descriptions are not writable by others either.
    let mut described = 0;
    for entry in walk("/tmp/iceoryx2") {
        if entry
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with(&prefix))
        {
            described += 1;
            let mode = std::fs::metadata(&entry).unwrap().permissions().mode();
            assert_eq!(mode & 0o022, 0, "{entry:?} has mode {mode:o}");
        }
    }
    assert!(
        described > 0,
        "no iceoryx2 file of the run found under /tmp/iceoryx2"
    );
}

fn walk(dir: &str) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![std::path::PathBuf::from(dir)];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).into_iter().flatten().flatten() {
            let path = entry.path();
            if path.is_dir() {
                stack.push(path)
            } else {
                out.push(path)
            }
        }
    }
    out
}
