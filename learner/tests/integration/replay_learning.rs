//! Learning test through the real processes: a real `mmrl-replay` server is filled (by
//! this test, publishing on the run's `steps` service as an actor would) with random-action
//! episodes of the two-modality drawn-target task (`mmrl_learner::data::synthetic`); a real
//! `mmrl-learner` process with the CPU preset trains from it over iceoryx2 and stops
//! after its updates, writing a checkpoint; the policy in that checkpoint must earn
//! clearly more than the random policy on fresh contexts, and more than the best policy
//! that ignores either modality. No actor process takes part.
//!
//! Needs the workspace's binaries (`cargo build --workspace --bins`; deploy/test.sh does).

// Test code: the helpers outside #[test] fns panic on setup failures too.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mmrl_learner::agent::Agent;
use mmrl_learner::agents::merl::MerlAgent;
use mmrl_learner::config::{AgentConfig, LearnerConfig};
use mmrl_learner::data::synthetic::DrawnTargetTask;
use mmrl_learner::run::checkpoint_dir;
use mmrl_shared::ipc::{RunIpc, RunLimits, StepParts, write_step};
use mmrl_shared::wire::StepHeader;
use tch::{Device, Kind};

const EPISODES: i64 = 4096;
const UPDATES: u64 = 800;

fn updates() -> u64 {
    std::env::var("MMRL_LEARNING_UPDATES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(UPDATES)
}

fn replay_binary() -> PathBuf {
    let exe = std::env::current_exe().expect("test exe");
    let profile_dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("target/<profile>");
    let path = profile_dir.join("mmrl-replay");
    assert!(
        path.is_file(),
        "{} is missing: build the workspace's binaries first (cargo build --workspace --bins; deploy/test.sh does)",
        path.display()
    );
    path
}

fn spawn(binary: &Path, args: &[&str], log: &Path) -> Child {
    let out = std::fs::File::create(log).unwrap();
    let err = out.try_clone().unwrap();
    Command::new(binary)
        .args(args)
        .env("RUST_LOG", "info")
        .stdout(Stdio::from(out))
        .stderr(Stdio::from(err))
        .spawn()
        .unwrap_or_else(|e| panic!("starting {}: {e}", binary.display()))
}

fn terminate(child: &mut Child) {
    // SAFETY: kill(2) on the pid of a child this test started.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    let start = Instant::now();
    while child.try_wait().ok().flatten().is_none() && start.elapsed() < Duration::from_secs(20) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// A fresh run of the drawn-target task: its folder with `spec.toml` and `replay.toml`
/// (`replay_toml`), and a real replay server serving it.
struct TestRun {
    run_id: String,
    dir: PathBuf,
    task: DrawnTargetTask,
    spec: mmrl_shared::wire::EnvSpec,
    replay: Child,
}

fn start_run(tag: &str, replay_toml: &str) -> TestRun {
    let pid = std::process::id();
    let run_id = format!("learner-{tag}-{pid}");
    let dir = std::env::temp_dir().join(format!("mmrl-learner-{tag}-{pid}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let task = DrawnTargetTask::default();
    let spec = task.spec().unwrap();
    let side = task.image_size;
    std::fs::write(
        dir.join("spec.toml"),
        format!(
            "task = \"test/drawn-target\"\nimage = [3, {side}, {side}]\nproprio_size = 2\nstate_size = 0\n\
             action_low = [-1.0, -1.0]\naction_high = [1.0, 1.0]\nframe_stack = 1\n"
        ),
    )
    .unwrap();
    std::fs::write(dir.join("replay.toml"), replay_toml).unwrap();
    let spec_path = dir.join("spec.toml").display().to_string();
    let replay_config = dir.join("replay.toml").display().to_string();
    let args = [
        "--run-id",
        run_id.as_str(),
        "--spec",
        spec_path.as_str(),
        "--actors",
        "1",
        "--evaluators",
        "0",
        "--config",
        replay_config.as_str(),
    ];
    let replay = spawn(&replay_binary(), &args, &dir.join("replay.log"));
    TestRun {
        run_id,
        dir,
        task,
        spec,
        replay,
    }
}

/// Publishes episodes `episodes` of `data` on the run's `steps` service, as an actor would.
fn publish_episodes(
    run: &mut TestRun,
    publisher: &mmrl_shared::ipc::StepSender,
    data: &mmrl_learner::data::synthetic::Dataset,
    episodes: std::ops::Range<i64>,
) {
    let layout = run.spec.step_layout();
    let start = Instant::now();
    for episode in episodes {
        for step in data.episode_steps(episode).unwrap() {
            let header = StepHeader {
                actor: 0,
                env_slot: 0,
                step_index: step.step_index,
                episode: episode as u64,
                policy_version: 0,
                layout_hash: run.spec.layout_hash,
                reward: step.reward,
                discount: step.discount,
                flags: step.flags,
                ..StepHeader::versioned()
            };
            let parts = StepParts {
                frame: &step.frame,
                proprio: &step.proprio,
                state: &[],
                action: &step.action,
            };
            // Until the replay's subscriber is connected a send reaches nobody: resend.
            loop {
                let sample = write_step(publisher, &layout, &header, parts).unwrap();
                if matches!(sample.send(), Ok(n) if n > 0) {
                    break;
                }
                assert!(
                    start.elapsed() < Duration::from_secs(60),
                    "the replay server never took a step"
                );
                assert!(
                    run.replay.try_wait().unwrap().is_none(),
                    "the replay server exited; see {}",
                    run.dir.display()
                );
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    }
}

#[test]
fn merl_learns_from_a_real_replay_server() {
    tch::set_num_threads(1);
    let mut run = start_run(
        "replay",
        "capacity = 20000\nbyte_budget = 268435456\nn_step = 3\nworkers = 1\nstats_period_s = 0.5\n\
         [rate_limiter]\nmin_size_to_sample = 1000\n",
    );
    let (run_id, dir, task, spec) = (run.run_id.clone(), run.dir.clone(), run.task, run.spec);
    let preset = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/merl-cpu.toml");
    let mut config = LearnerConfig::from_file(&preset).unwrap();
    config.run.threads = 1;
    config.run.max_updates = updates();
    config.run.checkpoint_every = 0;
    config.run.metrics_every = 100;
    config.run.sample_timeout_ms = 20_000;
    std::fs::write(dir.join("learner.toml"), toml::to_string(&config).unwrap()).unwrap();
    let AgentConfig::Merl(merl) = config.agent.clone() else {
        panic!("merl-cpu is not a merl preset")
    };

    let spec_path = dir.join("spec.toml").display().to_string();
    let common = [
        "--run-id",
        run_id.as_str(),
        "--spec",
        spec_path.as_str(),
        "--actors",
        "1",
        "--evaluators",
        "0",
    ];

    // Fill the replay with random-action episodes, as an actor would publish them.
    let data = task.random_dataset(EPISODES, 21);
    {
        let ipc = RunIpc::join(
            &run_id,
            "filler",
            RunLimits {
                actors: 1,
                evaluators: 0,
            },
        )
        .unwrap();
        let steps = ipc.steps(&spec).unwrap();
        let publisher = ipc
            .step_publisher(&steps, &spec, Duration::from_secs(5))
            .unwrap();
        publish_episodes(&mut run, &publisher, &data, 0..EPISODES);
    }

    let learner_bin = env!("CARGO_BIN_EXE_mmrl-learner");
    let learner_config = dir.join("learner.toml").display().to_string();
    let run_dir = dir.join("run").display().to_string();
    let mut learner_args = common.to_vec();
    learner_args.extend([
        "--config",
        learner_config.as_str(),
        "--run-dir",
        run_dir.as_str(),
    ]);
    let mut learner = spawn(
        Path::new(learner_bin),
        &learner_args,
        &dir.join("learner.log"),
    );
    let start = Instant::now();
    let status = loop {
        if let Some(status) = learner.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > Duration::from_secs(600) {
            terminate(&mut learner);
            terminate(&mut run.replay);
            panic!(
                "the learner did not finish {UPDATES} updates in 600 s; see {}",
                dir.display()
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    terminate(&mut run.replay);
    let log = std::fs::read_to_string(dir.join("learner.log")).unwrap_or_default();
    assert!(status.success(), "learner failed: {status}\n{log}");

    let metrics = std::fs::read_to_string(dir.join("run/metrics.csv")).unwrap();
    assert_eq!(
        metrics.lines().count() as u64,
        1 + updates() / 100,
        "{metrics}"
    );
    let header: Vec<&str> = metrics.lines().next().unwrap().split(',').collect();
    let last: Vec<f64> = metrics
        .lines()
        .last()
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    let column = |name: &str| {
        last[header
            .iter()
            .position(|c| *c == name)
            .unwrap_or_else(|| panic!("no {name} column"))]
    };
    assert!(
        column("replay/size") >= (2 * EPISODES) as f64 * 0.5,
        "replay stats reach the metrics: {metrics}"
    );
    assert!(
        column("perf/batch_wait_share") < 0.5,
        "the learner mostly waited for batches: {metrics}"
    );
    assert!(column("losses/critic_loss").is_finite() && column("train/policy_version") >= 2.0);

    let mut agent = MerlAgent::new(&merl, &task.dims(), Device::Cpu, 0).unwrap();
    agent.load(&checkpoint_dir(&dir.join("run"))).unwrap();
    assert_eq!(agent.updates(), updates());
    let fresh = task.contexts(2000, 22);
    let learned = task
        .reward(&fresh, &agent.act(&fresh.obs).unwrap())
        .mean(Kind::Float)
        .double_value(&[]);
    let random = task
        .random_dataset(2000, 23)
        .reward
        .mean(Kind::Float)
        .double_value(&[]);
    let proprio_only = task
        .reward(&fresh, &(-&fresh.hand))
        .mean(Kind::Float)
        .double_value(&[]);
    let image_only = task
        .reward(&fresh, &fresh.goal)
        .mean(Kind::Float)
        .double_value(&[]);
    println!(
        "learned {learned:.3} random {random:.3} proprio-only {proprio_only:.3} image-only {image_only:.3} \
         ({:.0} s of learner)",
        start.elapsed().as_secs_f64()
    );
    assert!(
        learned > 3.0 * random && learned > random + 0.3,
        "learned {learned:.3} vs random {random:.3}\n{log}"
    );
    assert!(
        learned > proprio_only.max(image_only),
        "learned {learned:.3} does not beat one-modality policies"
    );
    // This test process joined the run itself (as the filler), so iceoryx2's per-process
    // management segment of the run's prefix outlives the node: remove what is left.
    let _ = mmrl_shared::ipc::remove_run_leftovers(&run_id);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn prefetch_keeps_its_requests_in_flight_and_delivers_batches_in_order() {
    use mmrl_learner::data::batch::BatchSpec;
    use mmrl_learner::data::replay_client::{Batch, BatchSource, ReplaySource, Request};
    // The rate limiter holds every request until 300 items (2-step episodes: one item
    // each) are stored.
    let mut run = start_run(
        "prefetch",
        "capacity = 20000\nbyte_budget = 268435456\nn_step = 3\nworkers = 1\nstats_period_s = 0.1\nprefetch = 2\n\
         [rate_limiter]\nmin_size_to_sample = 300\n",
    );
    let (run_id, spec) = (run.run_id.clone(), run.spec);
    let limits = RunLimits {
        actors: 1,
        evaluators: 0,
    };
    let filler = RunIpc::join(&run_id, "filler", limits).unwrap();
    let steps = filler.steps(&spec).unwrap();
    let publisher = filler
        .step_publisher(&steps, &spec, Duration::from_secs(5))
        .unwrap();
    let data = run.task.random_dataset(400, 31);
    // 2-step episodes: 100 episodes are 100 items, below the limiter's minimum.
    publish_episodes(&mut run, &publisher, &data, 0..100);

    let dims = run.task.dims();
    let request = Request::Transitions {
        spec: BatchSpec {
            batch: 8,
            dims,
            modalities: vec![],
            layout_hash: spec.layout_hash,
        },
        n_step: 3,
        gamma: 0.99,
    };
    let ipc = RunIpc::join(&run_id, "learner", limits).unwrap();
    let mut source =
        ReplaySource::connect(ipc, &spec, request, Duration::from_secs(30), 2).unwrap();
    source.prefetch().unwrap();
    // Both requests reach the server and wait there; never more than two.
    let mut most = 0;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(60) {
        let pending = source.replay_stats().map_or(0, |s| s.pending_requests);
        most = most.max(pending);
        if most == 2 {
            break;
        }
        assert!(
            run.replay.try_wait().unwrap().is_none(),
            "the replay server exited; see {}",
            run.dir.display()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(
        most, 2,
        "the replay never held two requests of the learner's"
    );
    let held = Instant::now();
    while held.elapsed() < Duration::from_millis(600) {
        assert!(
            source.replay_stats().map_or(0, |s| s.pending_requests) <= 2,
            "more than prefetch requests in flight"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // Enough steps: the batches come, in request order, each once.
    publish_episodes(&mut run, &publisher, &data, 100..400);
    let ids: Vec<u64> = (0..12)
        .map(|_| {
            let Batch::Transitions(batch) = source.next_batch().unwrap() else {
                panic!("a transitions request answered with another kind");
            };
            assert_eq!(batch.len(), 8);
            source.last_request_id()
        })
        .collect();
    assert_eq!(ids, (1..=12).collect::<Vec<u64>>());
    drop(source);
    terminate(&mut run.replay);
    let _ = mmrl_shared::ipc::remove_run_leftovers(&run_id);
    std::fs::remove_dir_all(&run.dir).ok();
}
