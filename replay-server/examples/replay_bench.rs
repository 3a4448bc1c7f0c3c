//! Replay benchmark (driven by `benchmarks/replay/run.sh`): 84×84×3 frames, frame stack 3,
//! 42 proprio, 9 actions. Prints figures as `key=value` lines:
//! - `insert_steps_per_s`: steps/s stored by the `mmrl-replay` binary from 2 actor
//!   processes over iceoryx2 (this binary in `actor` mode); `_checkpointed` with a
//!   checkpoint folder and no journal (the durability before the journal), `_journaled`
//!   with the insert journal at its default period, and `journal_vs_checkpointed` (each the
//!   median of `BENCH_INSERT_REPEATS` = 5 interleaved runs);
//! - `paced_lost_*`: 2 actors at `BENCH_PACED_RATE` (2500) steps/s each for 8 s, the server
//!   SIGKILLed right after the last step was stored: the steps a restart does not restore,
//!   with checkpoints only and with the journal; `paced_server_cpu_us_per_step_*`: the
//!   server's CPU per stored step in those runs;
//! - `transitions_per_s_1w` / `transitions_per_s_all`: batch 256, n-step 3, one worker and
//!   every core;
//! - `transitions_per_s_ipc`: the same batches received by a learner process over the
//!   `sample` service (2 requests in flight);
//! - `sequences_per_s`: 32 sub-sequences of 32 steps per batch;
//! - `assembly_gb_s` against `gather_gb_s`, a random 21 KB-gather memcpy measured here;
//! - `rss_per_step` against `step_bytes` (one frame plus its vectors).
//!
//! `replay_bench latency` measures instead the step→stored latency through the real
//! server: this process publishes one step every `BENCH_LATENCY_GAP_MS` (10) ms, its
//! reward the step's number, and polls the server with one-transition LIFO requests until
//! the newest stored transition ends at that step; it prints the p50/p99/max of send →
//! seen over `BENCH_LATENCY_STEPS` (400) steps (`latency_us_p50=` …). Between steps the
//! server has nothing to do, so the figure includes its wake-up.

use std::process::{Child, Command};
use std::time::{Duration, Instant};

use mmrl_replay::config::RateLimiterConfig;
use mmrl_replay::{ReplayConfig, Table};
use mmrl_shared::ipc::{RunIpc, RunLimits, StepParts, write_step};
use mmrl_shared::wire::{
    EnvSpec, EnvSpecParams, SCHEMA_VERSION, SampleRequest, StepHeader, sample_kind, step_flags,
};

const EPISODE: u32 = 1000;

fn spec() -> anyhow::Result<EnvSpec> {
    Ok(EnvSpec::new(&EnvSpecParams {
        task: "bench/replay",
        image: (3, 84, 84),
        proprio_size: 42,
        state_size: 0,
        action_low: &[-1.0; 9],
        action_high: &[1.0; 9],
        frame_stack: 3,
    })?)
}

const SPEC_TOML: &str = "task = \"bench/replay\"\nimage = [3, 84, 84]\nproprio_size = 42\nstate_size = 0\n\
    action_low = [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0]\n\
    action_high = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]\nframe_stack = 3\n";

fn header(spec: &EnvSpec, actor: u32, index: u64) -> StepHeader {
    let step_index = (index % u64::from(EPISODE)) as u32;
    let flags = if step_index == 0 {
        step_flags::FIRST
    } else if step_index + 1 == EPISODE {
        step_flags::TRUNCATED
    } else {
        0
    };
    StepHeader {
        schema_version: SCHEMA_VERSION,
        actor,
        env_slot: 0,
        step_index,
        episode: index / u64::from(EPISODE),
        policy_version: 0,
        layout_hash: spec.layout_hash,
        reward: (index % 7) as f32 * 0.1,
        discount: 1.0,
        flags,
        reserved: [0; 7],
    }
}

fn frame(index: u64, bytes: usize) -> Vec<u8> {
    (0..bytes)
        .map(|i| (i as u64 ^ index.wrapping_mul(2654435761)) as u8)
        .collect()
}

fn rss_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|kb| kb.parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

/// `actor` mode: publish `steps` steps as fast as backpressure allows, or at `rate` steps/s
/// when it is above 0.
fn actor(run_id: &str, actor: u32, steps: u64, rate: f64) -> anyhow::Result<()> {
    let spec = spec()?;
    let layout = spec.step_layout();
    let ipc = RunIpc::join(
        run_id,
        &format!("actor-{actor}"),
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )?;
    let service = ipc.steps(&spec)?;
    let publisher = ipc.step_publisher(&service, &spec, Duration::from_secs(10))?;
    let frames: Vec<Vec<u8>> = (0..16).map(|i| frame(i, layout.frame_len)).collect();
    let proprio = [0.25f32; 42];
    let action = [0.5f32; 9];
    let started = Instant::now();
    for index in 0..steps {
        if rate > 0.0 {
            let due = started + Duration::from_secs_f64(index as f64 / rate);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        let h = header(&spec, actor, index);
        let parts = StepParts {
            frame: &frames[(index % 16) as usize],
            proprio: &proprio,
            state: &[],
            action: &action,
        };
        write_step(&publisher, &layout, &h, parts)?
            .send()
            .map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
    }
    Ok(())
}

/// The server's durability in one insert measurement.
#[derive(Clone, Copy, PartialEq)]
enum Durability {
    /// No checkpoint folder.
    None,
    /// Checkpoints (period 300 s: none falls in the measurement) without the journal: the
    /// durability before the journal.
    Checkpoints,
    /// Checkpoints and the insert journal at its default period.
    Journal,
}

/// One run of the server fed by 2 actor processes.
#[derive(Clone, Copy)]
struct Measure {
    steps_per_actor: u64,
    durability: Durability,
    /// Then measure transitions/s a learner process receives.
    sample: bool,
    /// Steps/s of each actor; 0: as fast as backpressure allows.
    rate_per_actor: f64,
    /// Right after the last step was stored: the server's CPU seconds, then SIGKILL and
    /// `mmrl-replay --verify` of what a restart would restore.
    kill: bool,
}

/// What one [`Measure`] saw.
#[derive(Clone, Copy, Default)]
struct Measured {
    insert_rate: f64,
    sample_rate: f64,
    /// Steps a restart after the kill restores.
    restored: u64,
    /// The server's CPU seconds (user + system) when it was killed.
    server_cpu_s: f64,
}

/// CPU seconds (user + system) of a process so far.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the command's closing parenthesis; utime and stime are the 12th and
    // 13th of them, in clock ticks (100 per second on Linux).
    let fields: Vec<&str> = stat
        .rsplit_once(')')
        .map_or("", |(_, rest)| rest)
        .split_whitespace()
        .collect();
    let tick = |index: usize| fields.get(index).and_then(|v| v.parse::<f64>().ok());
    tick(11)
        .zip(tick(12))
        .map_or(0.0, |(user, system)| (user + system) / 100.0)
}

/// Steps/s the server stores from 2 actor processes, and what the [`Measure`] asks for.
fn insert_from_processes(measure: Measure) -> anyhow::Result<Measured> {
    let Measure {
        steps_per_actor,
        durability,
        sample,
        rate_per_actor,
        kill,
    } = measure;
    // A run of its own per measurement: no peer of an earlier one is found.
    let variant = match durability {
        Durability::None => "none",
        Durability::Checkpoints => "checkpoints",
        Durability::Journal => "journal",
    };
    let run_id = format!("replay-bench-{}-{variant}", std::process::id());
    let dir = std::env::temp_dir().join(&run_id);
    let checkpoints = dir.join("checkpoints");
    let checkpoint = match durability {
        Durability::None => String::new(),
        Durability::Checkpoints => format!(
            "[checkpoint]\ndir = {:?}\nperiod_s = 300\njournal_period_s = 0\n",
            checkpoints.display().to_string()
        ),
        Durability::Journal => format!(
            "[checkpoint]\ndir = {:?}\nperiod_s = 300\n",
            checkpoints.display().to_string()
        ),
    };
    let mut server = start_server(
        &run_id,
        &dir,
        &format!(
            "capacity = 20000\nstats_period_s = 0.05\n[rate_limiter]\nmin_size_to_sample = 1\n{checkpoint}"
        ),
    )?;
    let exe = std::env::current_exe()?;
    let ipc = RunIpc::join(
        &run_id,
        "bench-main",
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )?;
    let stats = wait_until_serving(&ipc)?;
    let spawn_actor = |actor: u32| -> anyhow::Result<Child> {
        Ok(Command::new(&exe)
            .args([
                "actor",
                &run_id,
                &actor.to_string(),
                &steps_per_actor.to_string(),
                &rate_per_actor.to_string(),
            ])
            .spawn()?)
    };
    let mut actors = [spawn_actor(0)?, spawn_actor(1)?];
    // Time from the first stored step to the last.
    let total = 2 * steps_per_actor;
    let mut first: Option<(Instant, u64)> = None;
    let mut last = (Instant::now(), 0u64);
    let deadline = Instant::now() + Duration::from_secs(120);
    while last.1 < total && Instant::now() < deadline {
        if let Some(sample) = stats.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            let inserts = sample.payload().inserts;
            let now = Instant::now();
            if first.is_none() && inserts > 0 {
                first = Some((now, inserts));
            }
            last = (now, inserts);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    for actor in actors.iter_mut() {
        let _ = actor.wait();
    }
    let (t0, n0) = first.ok_or_else(|| anyhow::anyhow!("no steps stored"))?;
    let insert_rate = (last.1 - n0) as f64 / (last.0 - t0).as_secs_f64().max(1e-9);
    let mut measured = Measured {
        insert_rate,
        ..Measured::default()
    };
    if kill {
        measured.server_cpu_s = cpu_seconds(server.id());
        let _ = server.kill();
        let _ = server.wait();
        let verified = Command::new(server_exe()?)
            .args(["--run-id", &format!("{run_id}-verify"), "--verify"])
            .arg("--spec")
            .arg(dir.join("spec.toml"))
            .arg("--config")
            .arg(dir.join("replay.toml"))
            .env("RUST_LOG", "error")
            .output()?;
        // "... (next id N): ..." when something was restored; an error when nothing was.
        measured.restored = String::from_utf8_lossy(&verified.stdout)
            .split("(next id ")
            .nth(1)
            .and_then(|rest| rest.split(')').next())
            .and_then(|id| id.parse().ok())
            .unwrap_or(0);
    }
    if !sample {
        let _ = server.kill();
        let _ = server.wait();
        let _ = std::fs::remove_dir_all(&dir);
        return Ok(measured);
    }

    // A learner process's view: transitions/s over the `sample` service, 2 requests in flight.
    let spec = spec()?;
    let client = ipc.sample_client(&spec)?;
    let req = request(&spec, sample_kind::TRANSITIONS, 256, 0);
    let mut in_flight = std::collections::VecDeque::new();
    let mut received = 0u64;
    let mut checksum = 0u64;
    let seconds: f64 = std::env::var("BENCH_SECONDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3.0);
    let started = Instant::now();
    let mut measuring_from = None;
    while started.elapsed().as_secs_f64() < seconds + 1.0 {
        while in_flight.len() < 2 {
            in_flight.push_back(
                client
                    .send_copy(req)
                    .map_err(|e| anyhow::anyhow!("{e:?}"))?,
            );
        }
        let Some(pending) = in_flight.front() else {
            break;
        };
        if let Some(response) = pending.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            if response.user_header().status == mmrl_shared::wire::batch_status::OK {
                let bytes = response.payload();
                checksum = checksum.wrapping_add(u64::from(bytes[bytes.len() / 2]));
                if measuring_from.is_none() && started.elapsed().as_secs_f64() >= 1.0 {
                    measuring_from = Some((Instant::now(), received));
                }
                received += 256;
            }
            drop(response);
            in_flight.pop_front();
        } else {
            std::thread::yield_now();
        }
    }
    let ipc_rate = measuring_from.map_or(0.0, |(t, n)| {
        (received - n) as f64 / t.elapsed().as_secs_f64()
    });
    std::hint::black_box(checksum);
    drop(in_flight);
    let _ = server.kill();
    let _ = server.wait();
    let _ = std::fs::remove_dir_all(&dir);
    measured.sample_rate = ipc_rate;
    Ok(measured)
}

fn request(spec: &EnvSpec, kind: u32, batch: u32, len: u32) -> SampleRequest {
    SampleRequest {
        schema_version: SCHEMA_VERSION,
        kind,
        batch,
        n_step: 3,
        sequence_len: len,
        timeout_ms: 1000,
        gamma: 0.99,
        modalities: 0,
        request_id: 0,
        layout_hash: spec.layout_hash,
    }
}

/// The `mmrl-replay` binary of this build (the examples folder's parent holds it).
fn server_exe() -> anyhow::Result<std::path::PathBuf> {
    std::env::current_exe()?
        .parent()
        .and_then(|p| p.parent())
        .map(|p| p.join("mmrl-replay"))
        .ok_or_else(|| anyhow::anyhow!("no target folder"))
}

/// Starts `mmrl-replay` on run `run_id` with `config`, its files in `dir`.
fn start_server(run_id: &str, dir: &std::path::Path, config: &str) -> anyhow::Result<Child> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("spec.toml"), SPEC_TOML)?;
    std::fs::write(dir.join("replay.toml"), config)?;
    Ok(Command::new(server_exe()?)
        .args(["--run-id", run_id, "--actors", "2"])
        .arg("--spec")
        .arg(dir.join("spec.toml"))
        .arg("--config")
        .arg(dir.join("replay.toml"))
        .env("RUST_LOG", "warn")
        .spawn()?)
}

/// Waits until the run's replay server publishes stats (it is up); returns the subscriber.
fn wait_until_serving(ipc: &RunIpc) -> anyhow::Result<mmrl_shared::ipc::ReplayStatsSubscriber> {
    let stats = ipc.replay_stats_subscriber()?;
    let start = Instant::now();
    while stats
        .receive()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?
        .is_none()
    {
        if start.elapsed() > Duration::from_secs(20) {
            anyhow::bail!("the replay server did not start");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(stats)
}

/// `latency` mode (see the module docs).
fn latency() -> anyhow::Result<()> {
    let env = |key: &str, default: u64| {
        std::env::var(key)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let steps = env("BENCH_LATENCY_STEPS", 400);
    let gap = Duration::from_millis(env("BENCH_LATENCY_GAP_MS", 10));
    let run_id = format!("replay-bench-{}-latency", std::process::id());
    let dir = std::env::temp_dir().join(&run_id);
    let mut server = start_server(
        &run_id,
        &dir,
        "capacity = 20000\nn_step = 1\nselector = \"lifo\"\n[rate_limiter]\nmin_size_to_sample = 1\n",
    )?;
    // The server goes whatever happens to the measurement.
    let measured = (|| -> anyhow::Result<Vec<f64>> {
        let spec = spec()?;
        let layout = spec.step_layout();
        let ipc = RunIpc::join(
            &run_id,
            "actor-0",
            RunLimits {
                actors: 2,
                evaluators: 0,
            },
        )?;
        let _stats = wait_until_serving(&ipc)?;
        let service = ipc.steps(&spec)?;
        let publisher = ipc.step_publisher(&service, &spec, Duration::from_secs(10))?;
        let client = ipc.sample_client(&spec)?;
        let frame = frame(0, layout.frame_len);
        let (proprio, action) = ([0.25f32; 42], [0.5f32; 9]);
        let mut request = request(&spec, sample_kind::TRANSITIONS, 1, 0);
        request.n_step = 1;
        // The reward of the newest stored transition's last step (None: no answer yet).
        let newest_reward = || -> anyhow::Result<Option<f32>> {
            let pending = (client.send_copy(request)).map_err(|e| anyhow::anyhow!("{e:?}"))?;
            let started = Instant::now();
            loop {
                if let Some(response) = pending.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
                    let view = mmrl_shared::batch::BatchView::parse(response.payload())?;
                    return Ok(view.f32s("reward").and_then(|r| r.first().copied()));
                }
                if started.elapsed() > Duration::from_secs(5) {
                    anyhow::bail!("no answer from the replay server in 5 s");
                }
                std::thread::yield_now();
            }
        };
        let mut latencies = Vec::new();
        for index in 0..=steps {
            let mut h = header(&spec, 0, index);
            h.reward = index as f32;
            let parts = StepParts {
                frame: &frame,
                proprio: &proprio,
                state: &[],
                action: &action,
            };
            let sent = Instant::now();
            write_step(&publisher, &layout, &h, parts)?
                .send()
                .map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
            // Step 0 opens the episode: the first transition ends at step 1.
            if index > 0 {
                while newest_reward()? != Some(index as f32) {
                    if sent.elapsed() > Duration::from_secs(10) {
                        anyhow::bail!("step {index} was not stored within 10 s");
                    }
                }
                latencies.push(sent.elapsed().as_secs_f64() * 1e6);
            }
            std::thread::sleep(gap);
        }
        Ok(latencies)
    })();
    let _ = server.kill();
    let _ = server.wait();
    let _ = std::fs::remove_dir_all(&dir);
    let mut latencies = measured?;
    latencies.sort_by(f64::total_cmp);
    let at = |q: f64| latencies[((latencies.len() - 1) as f64 * q).round() as usize];
    println!("latency_steps={}", latencies.len());
    println!("latency_gap_ms={}", gap.as_millis());
    println!("latency_us_p50={:.0}", at(0.5));
    println!("latency_us_p99={:.0}", at(0.99));
    println!("latency_us_max={:.0}", at(1.0));
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("latency") {
        return latency();
    }
    if args.get(1).map(String::as_str) == Some("actor") {
        let index: u32 = args[3].parse()?;
        let steps: u64 = args[4].parse()?;
        let rate: f64 = args.get(5).map_or(Ok(0.0), |rate| rate.parse())?;
        return actor(&args[2], index, steps, rate);
    }
    let capacity: u64 = std::env::var("BENCH_CAPACITY")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(50_000);
    let seconds: f64 = std::env::var("BENCH_SECONDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3.0);
    let spec = spec()?;
    let layout = spec.step_layout();
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let config = ReplayConfig {
        capacity,
        workers: cores,
        rate_limiter: RateLimiterConfig {
            min_size_to_sample: 1,
            ..Default::default()
        },
        ..Default::default()
    };

    // Memory: RSS growth while filling (the ring is calloc'd, pages count once written).
    let rss_before = rss_bytes();
    let table = Table::new(spec, &config)?;
    let frames: Vec<Vec<u8>> = (0..64).map(|i| frame(i, layout.frame_len)).collect();
    let proprio = [0.25f32; 42];
    let action = [0.5f32; 9];
    let mut payload = vec![0u8; layout.total];
    let fill = capacity + capacity / 10;
    let started = Instant::now();
    for index in 0..fill {
        let actor = (index % 2) as u32;
        let h = header(&spec, actor, index / 2);
        layout.write(
            &mut payload,
            &frames[(index % 64) as usize],
            &proprio,
            &[],
            &action,
        )?;
        table.insert(&h, &payload)?;
    }
    let insert_in_process = fill as f64 / started.elapsed().as_secs_f64();
    let rss_per_step = (rss_bytes().saturating_sub(rss_before)) as f64 / capacity as f64;
    let step_bytes = layout.total as f64;

    // Random 21 KB gather memcpy baseline over the same amount of memory.
    let source = vec![7u8; (capacity as usize) * layout.frame_len];
    let batch = 256usize;
    let frames_per_batch = batch * 6;
    let mut out = vec![0u8; frames_per_batch * layout.frame_len];
    let mut rng = mmrl_replay::selector::SplitMix64(1);
    let mut gathered = 0u64;
    let started = Instant::now();
    while started.elapsed().as_secs_f64() < seconds {
        for chunk in out.chunks_exact_mut(layout.frame_len) {
            let at = rng.below(capacity) as usize * layout.frame_len;
            chunk.copy_from_slice(&source[at..at + layout.frame_len]);
        }
        gathered += out.len() as u64;
    }
    let gather_gb_s = gathered as f64 / started.elapsed().as_secs_f64() / 1e9;
    drop(source);

    let transitions = request(&spec, sample_kind::TRANSITIONS, batch as u32, 0);
    let mut response = vec![0u8; table.response_bytes(&transitions)?];
    let time_sampling =
        |req: &SampleRequest, workers: usize, out: &mut Vec<u8>| -> anyhow::Result<(f64, f64)> {
            out.resize(table.response_bytes(req)?, 0);
            table.sample_into_with(req, out, workers)?; // warm-up
            let started = Instant::now();
            let mut batches = 0u64;
            while started.elapsed().as_secs_f64() < seconds {
                table.sample_into_with(req, out, workers)?;
                batches += 1;
            }
            let per_s = batches as f64 / started.elapsed().as_secs_f64();
            Ok((per_s * f64::from(req.batch), per_s * out.len() as f64))
        };
    let (t1, _) = time_sampling(&transitions, 1, &mut response)?;
    let (t_all, bytes_all) = time_sampling(&transitions, cores, &mut response)?;
    let sequences = request(&spec, sample_kind::SEQUENCES, 32, 32);
    let (s_all, _) = time_sampling(&sequences, cores, &mut response)?;
    let assembly_gb_s = bytes_all / 1e9;
    drop(table);

    let steps_per_actor: u64 = std::env::var("BENCH_ACTOR_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100_000);
    let run = |measure: Measure| {
        insert_from_processes(measure).unwrap_or_else(|err| {
            eprintln!("insert from processes failed: {err:#}");
            Measured::default()
        })
    };
    let full_speed = |durability: Durability, sample: bool| Measure {
        steps_per_actor,
        durability,
        sample,
        rate_per_actor: 0.0,
        kill: false,
    };
    let measure = |durability: Durability, sample: bool| {
        let measured = run(full_speed(durability, sample));
        (measured.insert_rate, measured.sample_rate)
    };
    let (_, sample_ipc) = measure(Durability::None, true);
    // Inserts: each durability `repeats` times, interleaved, the median of each (the
    // machine's other load moves single figures by 10 % and more).
    let repeats: usize = std::env::var("BENCH_INSERT_REPEATS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let mut rates = [Vec::new(), Vec::new(), Vec::new()];
    for _ in 0..repeats.max(1) {
        for (index, durability) in [
            Durability::None,
            Durability::Checkpoints,
            Durability::Journal,
        ]
        .into_iter()
        .enumerate()
        {
            rates[index].push(measure(durability, false).0);
        }
    }
    let median = |values: &mut Vec<f64>| {
        values.sort_by(f64::total_cmp);
        values[values.len() / 2]
    };
    let insert_ipc = median(&mut rates[0]);
    let insert_checkpointed = median(&mut rates[1]);
    let insert_journaled = median(&mut rates[2]);
    // Paced below the disk's speed (the journal keeps up), SIGKILLed right after the last
    // step was stored: what a restart restores, and the server's CPU per step.
    let paced_rate: f64 = std::env::var("BENCH_PACED_RATE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2500.0);
    let paced_steps = (paced_rate * 8.0) as u64;
    let paced = |durability: Durability| {
        run(Measure {
            steps_per_actor: paced_steps,
            durability,
            sample: false,
            rate_per_actor: paced_rate,
            kill: true,
        })
    };
    let paced_checkpoints = paced(Durability::Checkpoints);
    let paced_journal = paced(Durability::Journal);
    let paced_total = 2 * paced_steps;

    println!("cores={cores}");
    println!("capacity={capacity}");
    println!("insert_steps_per_s={insert_ipc:.0}");
    println!("insert_steps_per_s_checkpointed={insert_checkpointed:.0}");
    println!("insert_steps_per_s_journaled={insert_journaled:.0}");
    println!(
        "journal_vs_checkpointed={:.3}",
        insert_journaled / insert_checkpointed.max(1e-9)
    );
    println!("paced_steps_per_s={:.0}", 2.0 * paced_rate);
    println!("paced_steps={paced_total}");
    println!(
        "paced_lost_checkpointed={}",
        paced_total.saturating_sub(paced_checkpoints.restored)
    );
    println!(
        "paced_lost_journaled={}",
        paced_total.saturating_sub(paced_journal.restored)
    );
    println!(
        "paced_server_cpu_us_per_step_checkpointed={:.2}",
        paced_checkpoints.server_cpu_s * 1e6 / paced_total as f64
    );
    println!(
        "paced_server_cpu_us_per_step_journaled={:.2}",
        paced_journal.server_cpu_s * 1e6 / paced_total as f64
    );
    println!("insert_steps_per_s_in_process={insert_in_process:.0}");
    println!("transitions_per_s_1w={t1:.0}");
    println!("transitions_per_s_ipc={sample_ipc:.0}");
    println!("transitions_per_s_all={t_all:.0}");
    println!("sequences_per_s={:.0}", s_all);
    println!("sequence_batches_per_s={:.1}", s_all / 32.0);
    println!("assembly_gb_s={assembly_gb_s:.2}");
    println!("gather_gb_s={gather_gb_s:.2}");
    println!("assembly_vs_gather={:.2}", assembly_gb_s / gather_gb_s);
    println!("rss_per_step={rss_per_step:.0}");
    println!("step_bytes={step_bytes:.0}");
    println!("memory_ratio={:.3}", rss_per_step / step_bytes);
    Ok(())
}
