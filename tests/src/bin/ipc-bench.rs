//! `ipc-bench`: the data-plane benchmark behind `deploy/bench.sh ipc`.
//!
//! In one run, on this host: steps/s and GB/s of real-size steps (84×84×3 frame + 42
//! proprio + 9 action + header) from 1 and 2 publisher processes to 1 subscriber over
//! iceoryx2, every payload fully written by the publisher (copied in from prepared
//! buffers, as the actor copies its rendered frame) and fully read by the subscriber
//! (validated and copied into a ring, as the replay server stores it); the same against
//! an in-process memcpy of the same bytes and against a Unix-domain-socket stream of the
//! same messages; the latency of a 32 MB batch response against a 32 MB memcpy; and of a
//! 30 MB weight broadcast to 2 subscriber processes. It re-executes itself for the peer
//! processes. Ends with `RESULT ipc ...`.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use mmrl_shared::ipc::ServicePorts;
use mmrl_shared::ipc::{RunIpc, RunLimits, StepParts, remove_run_leftovers, write_step};
use mmrl_shared::validate::check_step;
use mmrl_shared::wire::{
    BatchHeader, EnvSpec, EpisodeStats, SCHEMA_VERSION, SampleRequest, StepHeader, WeightsHeader,
    sample_kind,
};
use mmrl_tests::real_size_spec;

/// Distinct prepared step buffers the publishers copy from.
const SOURCES: usize = 64;
/// Slots of the subscriber's ring (about 87 MB of steps, larger than any cache).
const RING_SLOTS: usize = 4096;
/// Bytes of the UDS message prefix (actor, step, payload length).
const UDS_PREFIX: usize = 16;

#[derive(Parser)]
struct Args {
    #[command(subcommand)]
    role: Option<Role>,
    /// Steps per publisher.
    #[arg(long, default_value_t = 200_000)]
    steps: u64,
    /// Batch responses and weight broadcasts to time.
    #[arg(long, default_value_t = 60)]
    rounds: usize,
}

#[derive(Subcommand)]
enum Role {
    PubShm {
        run: String,
        actor: u32,
        count: u64,
    },
    PubUds {
        socket: String,
        actor: u32,
        count: u64,
    },
    SampleServer {
        run: String,
        bytes: usize,
        count: usize,
    },
    WeightsSub {
        run: String,
        id: u32,
        count: usize,
        floats: usize,
    },
}

fn main() -> Result<()> {
    let args = Args::parse();
    match args.role {
        None => orchestrate(args.steps, args.rounds),
        Some(Role::PubShm { run, actor, count }) => pub_shm(&run, actor, count),
        Some(Role::PubUds {
            socket,
            actor,
            count,
        }) => pub_uds(&socket, actor, count),
        Some(Role::SampleServer { run, bytes, count }) => sample_server(&run, bytes, count),
        Some(Role::WeightsSub {
            run,
            id,
            count,
            floats,
        }) => weights_sub(&run, id, count, floats),
    }
}

fn limits() -> RunLimits {
    RunLimits {
        actors: 2,
        evaluators: 2,
    }
}

fn spec() -> Result<EnvSpec> {
    Ok(real_size_spec(42)?)
}

/// Prepared step payload sources, all distinct.
fn sources(spec: &EnvSpec) -> Vec<(Vec<u8>, Vec<f32>, Vec<f32>)> {
    let layout = spec.step_layout();
    (0..SOURCES)
        .map(|k| {
            let frame = (0..layout.frame_len)
                .map(|i| ((i * 7 + k * 13) % 251) as u8)
                .collect();
            let proprio = (0..layout.proprio_len)
                .map(|i| (i + k) as f32 * 0.01)
                .collect();
            let action = (0..layout.action_len)
                .map(|i| ((i + k) % 3) as f32 * 0.5 - 0.5)
                .collect();
            (frame, proprio, action)
        })
        .collect()
}

fn header(spec: &EnvSpec, actor: u32, step: u64) -> StepHeader {
    StepHeader {
        actor,
        episode: step,
        step_index: 0,
        layout_hash: spec.layout_hash,
        reward: 1.0,
        discount: 1.0,
        flags: mmrl_shared::wire::step_flags::FIRST,
        ..StepHeader::versioned()
    }
}

fn pub_shm(run: &str, actor: u32, count: u64) -> Result<()> {
    let spec = spec()?;
    let layout = spec.step_layout();
    let ipc = RunIpc::join(run, &format!("bench-pub-{actor}"), limits())?;
    let steps = ipc.steps(&spec)?;
    let publisher = ipc.step_publisher(&steps, &spec, Duration::from_secs(30))?;
    let ready = mmrl_shared::ipc::wait_until(
        ipc.node(),
        Duration::from_secs(30),
        Duration::from_millis(1),
        || steps.dynamic_config().number_of_subscribers() > 0,
    );
    if !ready {
        bail!("no subscriber");
    }
    let sources = sources(&spec);
    for step in 0..count {
        let (frame, proprio, action) = &sources[step as usize % SOURCES];
        let parts = StepParts {
            frame,
            proprio,
            state: &[],
            action,
        };
        write_step(&publisher, &layout, &header(&spec, actor, step), parts)?.send()?;
    }
    std::thread::sleep(Duration::from_millis(500));
    Ok(())
}

fn pub_uds(socket: &str, actor: u32, count: u64) -> Result<()> {
    let spec = spec()?;
    let layout = spec.step_layout();
    let mut stream = UnixStream::connect(socket).context("connecting to the bench socket")?;
    let sources = sources(&spec);
    let mut message = vec![0u8; UDS_PREFIX + layout.total];
    for step in 0..count {
        let (frame, proprio, action) = &sources[step as usize % SOURCES];
        message[0..4].copy_from_slice(&actor.to_le_bytes());
        message[4..12].copy_from_slice(&step.to_le_bytes());
        message[12..16].copy_from_slice(&(layout.total as u32).to_le_bytes());
        layout.write(&mut message[UDS_PREFIX..], frame, proprio, &[], action)?;
        stream.write_all(&message)?;
    }
    stream.flush()?;
    Ok(())
}

fn spawn(args: &[String]) -> Result<Child> {
    Ok(Command::new(std::env::current_exe()?)
        .args(args)
        .stdin(Stdio::null())
        .spawn()?)
}

fn s(v: impl ToString) -> String {
    v.to_string()
}

/// One copy into the ring, as the replay server stores a step.
struct Ring {
    slots: Vec<u8>,
    slot_len: usize,
    next: usize,
}

impl Ring {
    fn new(slot_len: usize) -> Self {
        // Touch every page up front so that first-touch faults are not measured.
        Ring {
            slots: vec![1u8; slot_len * RING_SLOTS],
            slot_len,
            next: 0,
        }
    }

    fn store(&mut self, bytes: &[u8]) {
        let at = (self.next % RING_SLOTS) * self.slot_len;
        self.slots[at..at + bytes.len()].copy_from_slice(bytes);
        self.next += 1;
    }
}

struct Throughput {
    steps: u64,
    seconds: f64,
    bytes_per_step: usize,
}

impl Throughput {
    fn steps_per_s(&self) -> f64 {
        self.steps as f64 / self.seconds
    }
    fn gb_per_s(&self) -> f64 {
        self.steps_per_s() * self.bytes_per_step as f64 / 1e9
    }
}

fn memcpy_baseline(spec: &EnvSpec, count: u64) -> Throughput {
    let layout = spec.step_layout();
    let sources: Vec<Vec<u8>> = sources(spec)
        .into_iter()
        .map(|(f, p, a)| {
            let mut out = vec![0u8; layout.total];
            layout.write(&mut out, &f, &p, &[], &a).ok();
            out
        })
        .collect();
    let mut ring = Ring::new(layout.total);
    let start = Instant::now();
    for step in 0..count {
        ring.store(&sources[step as usize % SOURCES]);
    }
    std::hint::black_box(&ring.slots);
    Throughput {
        steps: count,
        seconds: start.elapsed().as_secs_f64(),
        bytes_per_step: layout.total,
    }
}

fn shm_steps(spec: &EnvSpec, publishers: u32, count: u64) -> Result<Throughput> {
    let run = format!("bench-ipc-{}-{publishers}", std::process::id());
    let ipc = RunIpc::join(&run, "bench-sub", limits())?;
    let service = ipc.steps(spec)?;
    let subscriber = service.subscriber_builder().create()?;
    let layout = spec.step_layout();
    let mut ring = Ring::new(layout.total);
    let children: Vec<Child> = (0..publishers)
        .map(|actor| spawn(&[s("pub-shm"), run.clone(), s(actor), s(count)]))
        .collect::<Result<_>>()?;
    let total = count * u64::from(publishers);
    let mut received = 0u64;
    let mut rejected = 0u64;
    let mut start = None;
    let deadline = Instant::now() + Duration::from_secs(120);
    // An empty queue: spin briefly, then yield the core (the publishers need it more than
    // a polling subscriber does when there are more processes than cores).
    let mut empty_polls = 0u32;
    while received + rejected < total && Instant::now() < deadline {
        match subscriber.receive()? {
            Some(sample) => {
                empty_polls = 0;
                start.get_or_insert_with(Instant::now);
                if check_step(spec, sample.user_header(), sample.payload()).is_ok() {
                    ring.store(sample.payload());
                    received += 1;
                } else {
                    rejected += 1;
                }
            }
            None => {
                empty_polls += 1;
                if empty_polls < 64 {
                    std::hint::spin_loop()
                } else {
                    std::thread::yield_now()
                }
            }
        }
    }
    let seconds = start.map_or(f64::NAN, |s| s.elapsed().as_secs_f64());
    for mut child in children {
        child.wait()?;
    }
    drop(subscriber);
    drop(service);
    drop(ipc);
    remove_run_leftovers(&run)?;
    if received != total {
        bail!("shm: received {received} of {total} steps ({rejected} rejected)");
    }
    Ok(Throughput {
        steps: total,
        seconds,
        bytes_per_step: layout.total,
    })
}

fn uds_steps(spec: &EnvSpec, publishers: u32, count: u64) -> Result<Throughput> {
    let path = std::env::temp_dir().join(format!(
        "mmrl-bench-{}-{publishers}.sock",
        std::process::id()
    ));
    std::fs::remove_file(&path).ok();
    let listener = UnixListener::bind(&path)?;
    let layout = spec.step_layout();
    let socket = path.to_string_lossy().to_string();
    let children: Vec<Child> = (0..publishers)
        .map(|actor| spawn(&[s("pub-uds"), socket.clone(), s(actor), s(count)]))
        .collect::<Result<_>>()?;
    let mut streams = Vec::new();
    for _ in 0..publishers {
        streams.push(listener.accept()?.0);
    }
    // One reader thread per connection, as a socket server would run.
    let start = Instant::now();
    let readers: Vec<_> = streams
        .into_iter()
        .map(|mut stream| {
            std::thread::spawn(move || -> Result<u64> {
                let mut ring = Ring::new(layout.total);
                let mut message = vec![0u8; UDS_PREFIX + layout.total];
                let mut got = 0;
                for _ in 0..count {
                    stream.read_exact(&mut message)?;
                    ring.store(&message[UDS_PREFIX..]);
                    got += 1;
                }
                Ok(got)
            })
        })
        .collect();
    let mut received = 0;
    for reader in readers {
        received += reader
            .join()
            .map_err(|_| anyhow::anyhow!("reader panicked"))??;
    }
    let seconds = start.elapsed().as_secs_f64();
    for mut child in children {
        child.wait()?;
    }
    std::fs::remove_file(&path).ok();
    Ok(Throughput {
        steps: received,
        seconds,
        bytes_per_step: layout.total,
    })
}

fn sample_server(run: &str, bytes: usize, count: usize) -> Result<()> {
    let spec = spec()?;
    let ipc = RunIpc::join(run, "bench-server", limits())?;
    let service = ipc.sample(&spec)?;
    let server = service
        .server_builder()
        .initial_max_slice_len(bytes)
        .create()?;
    let source: Vec<u8> = (0..bytes).map(|i| (i % 253) as u8).collect();
    let mut served = 0;
    while served < count {
        match server.receive()? {
            Some(request) => {
                let mut response = request.loan_slice_uninit(bytes)?;
                *response.user_header_mut() = BatchHeader {
                    schema_version: SCHEMA_VERSION,
                    request_id: request.payload().request_id,
                    total_bytes: bytes as u64,
                    ..Default::default()
                };
                let response = response.write_from_slice(&source);
                response.send()?;
                served += 1;
            }
            None => std::thread::sleep(Duration::from_micros(20)),
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    Ok(())
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let index = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[index]
}

fn batch_latency(spec: &EnvSpec, bytes: usize, rounds: usize) -> Result<(f64, f64)> {
    let run = format!("bench-sample-{}", std::process::id());
    let ipc = RunIpc::join(&run, "bench-client", limits())?;
    let service = ipc.sample(spec)?;
    let client = service.client_builder().create()?;
    let mut server = spawn(&[s("sample-server"), run.clone(), s(bytes), s(rounds + 3)])?;
    let ready = mmrl_shared::ipc::wait_until(
        ipc.node(),
        Duration::from_secs(30),
        Duration::from_millis(1),
        || service.dynamic_config().number_of_servers() > 0,
    );
    if !ready {
        bail!("the sample server did not come up");
    }
    let mut times = Vec::new();
    for round in 0..rounds + 3 {
        let request = SampleRequest {
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::TRANSITIONS,
            batch: 256,
            n_step: 3,
            gamma: 0.99,
            request_id: round as u64,
            layout_hash: spec.layout_hash,
            ..Default::default()
        };
        let start = Instant::now();
        let pending = client.send_copy(request)?;
        let response = loop {
            if let Some(response) = pending.receive()? {
                break response;
            }
            std::hint::spin_loop();
        };
        let elapsed = start.elapsed().as_secs_f64();
        if response.payload().len() != bytes || response.user_header().request_id != round as u64 {
            bail!("bad batch response");
        }
        std::hint::black_box(response.payload()[bytes - 1]);
        if round >= 3 {
            times.push(elapsed);
        }
    }
    server.wait()?;
    drop(client);
    drop(service);
    drop(ipc);
    remove_run_leftovers(&run)?;
    times.sort_by(f64::total_cmp);
    Ok((percentile(&times, 0.5), percentile(&times, 0.99)))
}

fn memcpy_latency(bytes: usize, rounds: usize) -> (f64, f64) {
    let source: Vec<u8> = (0..bytes).map(|i| (i % 253) as u8).collect();
    let mut target = vec![1u8; bytes];
    let mut times = Vec::new();
    for _ in 0..rounds {
        let start = Instant::now();
        target.copy_from_slice(&source);
        std::hint::black_box(&target);
        times.push(start.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    (percentile(&times, 0.5), percentile(&times, 0.99))
}

fn weights_sub(run: &str, id: u32, count: usize, floats: usize) -> Result<()> {
    let ipc = RunIpc::join(run, &format!("bench-weights-{id}"), limits())?;
    let weights = ipc.weights()?;
    let subscriber = weights.subscriber_builder().create()?;
    // Acks ride on the episodes service: one record per version received.
    let episodes = ipc.episodes()?;
    let ack = episodes.publisher_builder().create()?;
    let mut seen = 0;
    let deadline = Instant::now() + Duration::from_secs(120);
    while seen < count && Instant::now() < deadline {
        match subscriber.receive()? {
            Some(sample) => {
                if sample.payload().len() != floats {
                    bail!(
                        "weights of {} floats, expected {floats}",
                        sample.payload().len()
                    );
                }
                // Read every parameter, as an actor loading them does.
                let sum: f32 = sample.payload().iter().sum();
                std::hint::black_box(sum);
                let stats = EpisodeStats {
                    schema_version: SCHEMA_VERSION,
                    actor: id,
                    policy_version: sample.user_header().version,
                    ..Default::default()
                };
                ack.send_copy(stats)?;
                seen += 1;
            }
            None => std::hint::spin_loop(),
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    Ok(())
}

fn weights_latency(floats: usize, rounds: usize) -> Result<(f64, f64)> {
    let run = format!("bench-weights-{}", std::process::id());
    let ipc = RunIpc::join(&run, "bench-learner", limits())?;
    let weights = ipc.weights()?;
    let publisher = weights
        .publisher_builder()
        .initial_max_slice_len(floats)
        .create()?;
    let episodes = ipc.episodes()?;
    let acks = episodes.subscriber_builder().create()?;
    let mut subs: Vec<Child> = (0..2)
        .map(|id| {
            spawn(&[
                s("weights-sub"),
                run.clone(),
                s(id),
                s(rounds + 3),
                s(floats),
            ])
        })
        .collect::<Result<_>>()?;
    let ready = mmrl_shared::ipc::wait_until(
        ipc.node(),
        Duration::from_secs(30),
        Duration::from_millis(1),
        || {
            weights.dynamic_config().number_of_subscribers() == 2
                && episodes.dynamic_config().number_of_publishers() == 2
        },
    );
    if !ready {
        bail!("weight subscribers did not come up");
    }
    let source: Vec<f32> = (0..floats).map(|i| (i % 1000) as f32 * 1e-3).collect();
    let mut times = Vec::new();
    for round in 0..rounds + 3 {
        let version = round as u64 + 1;
        let start = Instant::now();
        let mut sample = publisher.loan_slice_uninit(floats)?;
        *sample.user_header_mut() = WeightsHeader {
            schema_version: SCHEMA_VERSION,
            version,
            parameter_count: floats as u64,
            ..Default::default()
        };
        sample.write_from_slice(&source).send()?;
        let mut acked = [false; 2];
        let deadline = Instant::now() + Duration::from_secs(30);
        while !(acked[0] && acked[1]) {
            if Instant::now() > deadline {
                bail!("weight version {version} not acknowledged by both subscribers");
            }
            match acks.receive()? {
                Some(ack) if ack.policy_version == version => acked[ack.actor as usize % 2] = true,
                Some(_) => {}
                None => std::hint::spin_loop(),
            }
        }
        if round >= 3 {
            times.push(start.elapsed().as_secs_f64());
        }
    }
    for sub in &mut subs {
        sub.wait()?;
    }
    drop((publisher, acks, weights, episodes, ipc));
    remove_run_leftovers(&run)?;
    times.sort_by(f64::total_cmp);
    Ok((percentile(&times, 0.5), percentile(&times, 0.99)))
}

fn orchestrate(steps: u64, rounds: usize) -> Result<()> {
    let spec = spec()?;
    let layout = spec.step_layout();
    let step_bytes = layout.total + std::mem::size_of::<StepHeader>();
    println!(
        "ipc benchmark: step = {} payload bytes (84x84x3 frame + 42 proprio + 9 action) + {} header bytes; {} steps per publisher; {} cores",
        layout.total,
        std::mem::size_of::<StepHeader>(),
        steps,
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    let memcpy = memcpy_baseline(&spec, steps * 2);
    let shm1 = shm_steps(&spec, 1, steps)?;
    let shm2 = shm_steps(&spec, 2, steps)?;
    let uds1 = uds_steps(&spec, 1, steps / 2)?;
    let uds2 = uds_steps(&spec, 2, steps / 2)?;
    println!("\n| path | steps/s | GB/s | × memcpy | × socket |");
    println!("|---|---:|---:|---:|---:|");
    println!(
        "| memcpy into ring (in-process) | {:.0} | {:.2} | 1.00 | |",
        memcpy.steps_per_s(),
        memcpy.gb_per_s()
    );
    for (label, shm, uds) in [
        ("1 publisher", &shm1, &uds1),
        ("2 publishers", &shm2, &uds2),
    ] {
        println!(
            "| iceoryx2, {label} | {:.0} | {:.2} | {:.2} | {:.2} |",
            shm.steps_per_s(),
            shm.gb_per_s(),
            shm.gb_per_s() / memcpy.gb_per_s(),
            shm.gb_per_s() / uds.gb_per_s()
        );
        println!(
            "| unix socket, {label} | {:.0} | {:.2} | {:.2} | 1.00 |",
            uds.steps_per_s(),
            uds.gb_per_s(),
            uds.gb_per_s() / memcpy.gb_per_s()
        );
    }
    let batch_bytes = 32 << 20;
    let (batch_p50, batch_p99) = batch_latency(&spec, batch_bytes, rounds)?;
    let (copy_p50, copy_p99) = memcpy_latency(batch_bytes, rounds);
    let weight_floats = (30 << 20) / 4;
    let (weights_p50, weights_p99) = weights_latency(weight_floats, rounds)?;
    println!("\n| latency | p50 ms | p99 ms | p50 × memcpy |");
    println!("|---|---:|---:|---:|");
    println!(
        "| memcpy 32 MB | {:.2} | {:.2} | 1.00 |",
        copy_p50 * 1e3,
        copy_p99 * 1e3
    );
    println!(
        "| 32 MB batch response (request → readable) | {:.2} | {:.2} | {:.2} |",
        batch_p50 * 1e3,
        batch_p99 * 1e3,
        batch_p50 / copy_p50
    );
    println!(
        "| 30 MB weights to 2 subscribers (both read it) | {:.2} | {:.2} | {:.2} |",
        weights_p50 * 1e3,
        weights_p99 * 1e3,
        weights_p50 / copy_p50
    );
    let _ = step_bytes;
    println!(
        "RESULT ipc shm1_steps_per_s={:.0} shm1_gb_per_s={:.2} shm2_steps_per_s={:.0} shm2_gb_per_s={:.2} \
         memcpy_gb_per_s={:.2} uds1_gb_per_s={:.2} uds2_gb_per_s={:.2} shm1_vs_memcpy={:.2} shm2_vs_memcpy={:.2} \
         shm1_vs_uds={:.2} shm2_vs_uds={:.2} batch32mb_p50_ms={:.2} batch32mb_p99_ms={:.2} memcpy32mb_p50_ms={:.2} \
         weights30mb_p50_ms={:.2} weights30mb_p99_ms={:.2}",
        shm1.steps_per_s(),
        shm1.gb_per_s(),
        shm2.steps_per_s(),
        shm2.gb_per_s(),
        memcpy.gb_per_s(),
        uds1.gb_per_s(),
        uds2.gb_per_s(),
        shm1.gb_per_s() / memcpy.gb_per_s(),
        shm2.gb_per_s() / memcpy.gb_per_s(),
        shm1.gb_per_s() / uds1.gb_per_s(),
        shm2.gb_per_s() / uds2.gb_per_s(),
        batch_p50 * 1e3,
        batch_p99 * 1e3,
        copy_p50 * 1e3,
        weights_p50 * 1e3,
        weights_p99 * 1e3
    );
    Ok(())
}
