//! `ipc-peer`: a real separate process for the multi-process IPC tests and the IPC
//! benchmark. `publish` streams deterministic steps (or one kind of malformed step) on a
//! run's `steps` service; `open-steps` only opens the service (for layout-mismatch tests);
//! `misbehave` plays a misbehaving actor (good episodes with NaN rewards, infinite proprio,
//! out-of-range actions, another run's layout and steps after the episode's end between
//! them) against a real replay server; `try-attach` tries every way into a run's shared
//! memory (iceoryx2 ports, raw file opens) and prints one line per attempt (the isolation
//! test runs it as another user); `await-weights` waits for a weights version as an actor
//! (the cross-host tests run it on an actor host); `publish-weights`, `tcp-send` and
//! `tcp-sink` serve the cross-host benchmark (a weight broadcast, a plain TCP baseline).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use mmrl_shared::ipc::ServicePorts;
use mmrl_shared::ipc::{RunIpc, RunLimits, StepParts, write_step};
use mmrl_shared::spec_file::SpecFile;
use mmrl_shared::wire::{EnvSpec, StepHeader, step_flags};
use mmrl_tests::{EPISODE_LEN, PUBLISH_ACTION, fill_frame, proprio_value, real_size_spec};

#[derive(Parser)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum Malformed {
    WrongLength,
    NanReward,
    ActionOutOfBounds,
    UnknownVersion,
}

#[derive(Subcommand)]
enum Command {
    /// Publish `count` steps as actor `actor`.
    Publish {
        #[arg(long)]
        run: String,
        #[arg(long)]
        actor: u32,
        #[arg(long)]
        count: u64,
        /// Episode counter of the first episode (a restarted actor starts a new one).
        #[arg(long, default_value_t = 0)]
        first_episode: u64,
        #[arg(long, default_value_t = 42)]
        proprio: u32,
        /// Sleep between steps, in microseconds.
        #[arg(long, default_value_t = 0)]
        sleep_us: u64,
        /// Send this kind of malformed step instead of good ones.
        #[arg(long)]
        malformed: Option<Malformed>,
        /// Stay this long after the last step so that it can be delivered.
        #[arg(long, default_value_t = 300)]
        linger_ms: u64,
        /// Wait for a subscriber before publishing.
        #[arg(long, default_value_t = true)]
        wait_for_subscriber: bool,
        /// Send a step that reached no subscriber again (every 5 ms, for up to 20 s), as
        /// an actor does, rather than let it go: for a stream that must arrive whole (the
        /// multihost benchmark). Without it such a step is lost, and counted at the end.
        #[arg(long)]
        resend: bool,
        /// After the last step, ask the subscriber (a host bridge or replay server) to
        /// confirm that it holds every step, as an actor does before it ends, and wait up
        /// to this long (0: no such ask; the linger alone).
        #[arg(long, default_value_t = 0.0)]
        flush_timeout_s: f64,
        /// iceoryx2 node name (default `peer-<actor>`; a real replay server takes
        /// `actor-<actor>` for a live actor).
        #[arg(long)]
        node: Option<String>,
    },
    /// Open the steps service with a spec of `proprio` values, then exit.
    OpenSteps {
        #[arg(long)]
        run: String,
        #[arg(long)]
        proprio: u32,
    },
    /// Play a misbehaving actor: episode 0 of `good` good steps, then `per-kind` steps of
    /// each bad kind at the next index (NaN reward, infinite proprio, out-of-range action,
    /// another run's layout hash), a good terminal step, `per-kind` steps after that end,
    /// and episode 1 of `good` good steps (truncated). Good steps carry rewards 0, 1, 2, …
    /// and the deterministic frame and proprio of that number.
    Misbehave {
        #[arg(long)]
        run: String,
        #[arg(long)]
        actor: u32,
        #[arg(long, default_value_t = 40)]
        good: u64,
        #[arg(long, default_value_t = 25)]
        per_kind: u64,
        /// The run's spec file (default: the real-size test spec with 42 proprio).
        #[arg(long)]
        spec: Option<PathBuf>,
        /// Actor processes the run was sized for.
        #[arg(long, default_value_t = 2)]
        actors: usize,
        /// Evaluator processes the run was sized for.
        #[arg(long, default_value_t = 0)]
        evaluators: usize,
        /// Stay this long after the last step so that it can be delivered.
        #[arg(long, default_value_t = 500)]
        linger_ms: u64,
    },
    /// Try to get into run `run`: join it, publish a step, subscribe to steps, open every
    /// file in `files` for reading and for writing (connect, for a socket). Prints `<attempt>: ok` or
    /// `<attempt>: refused (<why>)` per attempt; exits 0 either way.
    TryAttach {
        #[arg(long)]
        run: String,
        #[arg(long, default_value_t = 42)]
        proprio: u32,
        files: Vec<PathBuf>,
    },
    /// Publish one weights version of `parameters` f32s on run `run` (as the learner),
    /// print `published unix_s=<t>`, and stay `linger_ms` (the service keeps it).
    PublishWeights {
        #[arg(long)]
        run: String,
        #[arg(long)]
        version: u64,
        #[arg(long)]
        parameters: usize,
        #[arg(long, default_value_t = 0)]
        linger_ms: u64,
    },
    /// Write the real-size test spec (`proprio` values) to `out`, for a replay server.
    WriteSpec {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 42)]
        proprio: u32,
    },
    /// A plain TCP stream of `count` messages of `bytes` bytes to `to` (`tcp-sink` at the
    /// other end): the baseline of the cross-host benchmark.
    TcpSend {
        #[arg(long)]
        to: String,
        #[arg(long)]
        count: u64,
        #[arg(long)]
        bytes: usize,
    },
    /// Accept one TCP stream on `listen`, read it to its end, print
    /// `tcp bytes=<n> seconds=<s>` (first byte to last).
    TcpSink {
        #[arg(long)]
        listen: String,
    },
    /// Wait on run `run`'s `weights` service, as an actor does, until a version of at
    /// least `version` arrives; print `weights version=<v> parameters=<n> first=<x>` and
    /// exit 0, or fail after `timeout_s`.
    AwaitWeights {
        #[arg(long)]
        run: String,
        #[arg(long)]
        version: u64,
        #[arg(long, default_value_t = 60.0)]
        timeout_s: f64,
    },
}

fn main() -> Result<()> {
    match Args::parse().command {
        Command::Publish {
            run,
            actor,
            count,
            first_episode,
            proprio,
            sleep_us,
            malformed,
            linger_ms,
            wait_for_subscriber,
            resend,
            flush_timeout_s,
            node,
        } => publish(
            &run,
            (actor, node),
            count,
            first_episode,
            proprio,
            (sleep_us, linger_ms, flush_timeout_s),
            malformed,
            (wait_for_subscriber, resend),
        ),
        Command::Misbehave {
            run,
            actor,
            good,
            per_kind,
            spec,
            actors,
            evaluators,
            linger_ms,
        } => {
            let spec = match spec {
                Some(path) => SpecFile::read(&path)?,
                None => real_size_spec(42)?,
            };
            let limits = RunLimits { actors, evaluators };
            misbehave(&run, actor, (good, per_kind), &spec, limits, linger_ms)
        }
        Command::TryAttach {
            run,
            proprio,
            files,
        } => {
            try_attach(&run, proprio, &files);
            Ok(())
        }
        Command::PublishWeights {
            run,
            version,
            parameters,
            linger_ms,
        } => {
            let ipc = RunIpc::join(
                &run,
                "peer-learner",
                RunLimits {
                    actors: 2,
                    evaluators: 0,
                },
            )?;
            let sender = ipc.weights_publisher(parameters)?;
            let values: Vec<f32> = (0..parameters).map(|i| i as f32).collect();
            let header = mmrl_shared::wire::WeightsHeader {
                schema_version: mmrl_shared::wire::SCHEMA_VERSION,
                version,
                parameter_count: parameters as u64,
                ..Default::default()
            };
            sender.publish(&header, &values)?;
            println!("published unix_s={:.6}", unix_s());
            std::thread::sleep(Duration::from_millis(linger_ms));
            Ok(())
        }
        Command::WriteSpec { out, proprio } => {
            SpecFile::write(&real_size_spec(proprio)?, 1, &out)?;
            let layout = real_size_spec(proprio)?.step_layout();
            println!("step_bytes={}", layout.total);
            Ok(())
        }
        Command::TcpSend { to, count, bytes } => {
            use std::io::Write as _;
            let mut stream = std::net::TcpStream::connect(&to).context("connecting")?;
            let message = vec![7u8; bytes];
            for _ in 0..count {
                stream.write_all(&message)?;
            }
            Ok(())
        }
        Command::TcpSink { listen } => {
            use std::io::Read as _;
            let listener = std::net::TcpListener::bind(&listen).context("binding")?;
            println!("listening");
            let (mut stream, _) = listener.accept()?;
            let mut buffer = vec![0u8; 1 << 20];
            let (mut total, mut first) = (0u64, None);
            loop {
                let n = stream.read(&mut buffer)?;
                if n == 0 {
                    break;
                }
                first.get_or_insert_with(std::time::Instant::now);
                total += n as u64;
            }
            let seconds = first.map_or(0.0, |f| f.elapsed().as_secs_f64());
            println!("tcp bytes={total} seconds={seconds:.6}");
            Ok(())
        }
        Command::AwaitWeights {
            run,
            version,
            timeout_s,
        } => await_weights(&run, version, Duration::from_secs_f64(timeout_s)),
        Command::OpenSteps { run, proprio } => {
            let spec = real_size_spec(proprio)?;
            let ipc = RunIpc::join(
                &run,
                "peer-open",
                RunLimits {
                    actors: 2,
                    evaluators: 0,
                },
            )?;
            ipc.steps(&spec)?;
            println!("opened");
            Ok(())
        }
    }
}

fn unix_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn await_weights(run: &str, version: u64, timeout: Duration) -> Result<()> {
    let limits = RunLimits {
        actors: 2,
        evaluators: 0,
    };
    let ipc = RunIpc::join(run, "peer-weights", limits)?;
    let ports = ipc.actor_ports()?;
    let start = std::time::Instant::now();
    while start.elapsed() < timeout {
        while let Some(sample) = ports
            .weights
            .receive()
            .map_err(|e| anyhow::anyhow!("weights: {e:?}"))?
        {
            let header = *sample.user_header();
            if header.version >= version {
                println!(
                    "weights version={} parameters={} first={} unix_s={:.6}",
                    header.version,
                    sample.payload().len(),
                    sample.payload().first().copied().unwrap_or(f32::NAN),
                    unix_s()
                );
                return Ok(());
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    bail!("no weights of version {version} within {timeout:?}")
}

/// How long `publish` sends a step again that reaches no subscriber before it fails.
const UNDELIVERED_LIMIT: Duration = Duration::from_secs(20);

#[allow(clippy::too_many_arguments)]
fn publish(
    run: &str,
    (actor, node): (u32, Option<String>),
    count: u64,
    first_episode: u64,
    proprio_size: u32,
    (sleep_us, linger_ms, flush_timeout_s): (u64, u64, f64),
    malformed: Option<Malformed>,
    (wait_for_subscriber, resend): (bool, bool),
) -> Result<()> {
    let spec = real_size_spec(proprio_size)?;
    let layout = spec.step_layout();
    let ipc = RunIpc::join(
        run,
        &node.unwrap_or_else(|| format!("peer-{actor}")),
        RunLimits {
            actors: 2,
            evaluators: 0,
        },
    )?;
    let steps = ipc.steps(&spec)?;
    let publisher = ipc
        .step_publisher(&steps, &spec, Duration::from_secs(20))
        .context("creating the step publisher")?;
    if wait_for_subscriber {
        let ok = mmrl_shared::ipc::wait_until(
            ipc.node(),
            Duration::from_secs(20),
            Duration::from_millis(5),
            || steps.dynamic_config().number_of_subscribers() > 0,
        );
        if !ok {
            bail!("no subscriber on the steps service within 20 s");
        }
    }
    let mut frame = vec![0u8; layout.frame_len];
    let mut proprio = vec![0f32; layout.proprio_len];
    let action = vec![PUBLISH_ACTION; layout.action_len];
    let mut undelivered = 0u64;
    for step in 0..count {
        let episode = first_episode + step / EPISODE_LEN;
        let step_index = (step % EPISODE_LEN) as u32;
        fill_frame(&mut frame, actor, step);
        for (i, value) in proprio.iter_mut().enumerate() {
            *value = proprio_value(actor, step, i);
        }
        let mut header = StepHeader {
            actor,
            episode,
            step_index,
            layout_hash: spec.layout_hash,
            reward: step as f32,
            discount: 1.0,
            flags: match u64::from(step_index) {
                0 => step_flags::FIRST,
                i if i == EPISODE_LEN - 1 => step_flags::TRUNCATED,
                _ => 0,
            },
            ..StepHeader::versioned()
        };
        let mut action = action.clone();
        let mut len = layout.total;
        match malformed {
            Some(Malformed::WrongLength) => len -= 4,
            Some(Malformed::NanReward) => header.reward = f32::NAN,
            Some(Malformed::ActionOutOfBounds) => action[3] = 7.0,
            Some(Malformed::UnknownVersion) => header.schema_version = 99,
            None => {}
        }
        if len == layout.total {
            let parts = StepParts {
                frame: &frame,
                proprio: &proprio,
                state: &[],
                action: &action,
            };
            // With `resend`, a step that reached no subscriber is sent again, as an
            // actor does (`actor::process`): with the subscriber's queue full, iceoryx2
            // can count a send delivered to none (a full used-chunk list,
            // eclipse-iceoryx/iceoryx2#1511). Said once.
            let mut since: Option<Instant> = None;
            while write_step(&publisher, &layout, &header, parts)?
                .send()
                .context("sending a step")?
                == 0
            {
                let since = *since.get_or_insert_with(Instant::now);
                if undelivered == 0 {
                    eprintln!("actor {actor}: step {step} reached no subscriber");
                }
                undelivered += 1;
                if !resend {
                    break;
                }
                if since.elapsed() >= UNDELIVERED_LIMIT {
                    bail!(
                        "no subscriber took step {step} of actor {actor} within {UNDELIVERED_LIMIT:?}"
                    );
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        } else {
            let mut sample =
                (publisher.publisher().loan_slice_uninit(len)).context("loaning a step")?;
            *sample.user_header_mut() = header;
            let sample = sample.write_from_fn(|i| frame[i % frame.len()]);
            sample.send().context("sending a step")?;
            publisher.notify();
        }
        if sleep_us > 0 {
            std::thread::sleep(Duration::from_micros(sleep_us));
        }
    }
    // iceoryx2 drops the undelivered samples of a publisher that is gone: hear from the
    // subscriber that it holds every step (as an actor does before it ends), and stay
    // until it has had time to take them.
    if flush_timeout_s > 0.0 {
        let answers = ipc.wake_listener(mmrl_shared::ipc::wake::Wake::Actors)?;
        let timeout = Duration::from_secs_f64(flush_timeout_s);
        if !mmrl_shared::ipc::wake::flush_steps(publisher.wake(), &answers, actor, timeout)? {
            eprintln!("actor {actor}: no answer to the flush within {timeout:?}");
        }
    }
    std::thread::sleep(Duration::from_millis(linger_ms));
    println!("published {count} reached_no_subscriber={undelivered}");
    Ok(())
}

/// What is wrong with one step of [`misbehave`].
#[derive(Clone, Copy, PartialEq)]
enum Defect {
    None,
    NanReward,
    InfiniteProprio,
    ActionOutOfBounds,
    OtherRunsLayout,
    /// A valid step, but after its episode's end (reward -1000 - index, so that it is
    /// recognisable if it were ever stored).
    AfterEnd,
}

fn misbehave(
    run: &str,
    actor: u32,
    (good, per_kind): (u64, u64),
    spec: &EnvSpec,
    limits: RunLimits,
    linger_ms: u64,
) -> Result<()> {
    let layout = spec.step_layout();
    // `actor-<index>`: the replay server closes the open episodes of actors whose node of
    // that name is gone.
    let ipc = RunIpc::join(run, &format!("actor-{actor}"), limits)?;
    let steps = ipc.steps(spec)?;
    let publisher = ipc
        .step_publisher(&steps, spec, Duration::from_secs(20))
        .context("creating the step publisher")?;
    let subscribed = mmrl_shared::ipc::wait_until(
        ipc.node(),
        Duration::from_secs(20),
        Duration::from_millis(5),
        || steps.dynamic_config().number_of_subscribers() > 0,
    );
    if !subscribed {
        bail!("no subscriber on the steps service within 20 s");
    }
    // Another run's layout: the same task with one more proprio value.
    let mut other = *spec;
    other.proprio_size += 1;
    let other_layout_hash = other.compute_layout_hash();
    let mut frame = vec![0u8; layout.frame_len];
    let mut proprio = vec![0f32; layout.proprio_len];
    let state = vec![0f32; layout.state_len];
    let good_sent = std::cell::Cell::new(0u64);
    let mut send = |episode: u64, step_index: u32, flags: u8, defect: Defect| -> Result<()> {
        let number = good_sent.get();
        fill_frame(&mut frame, actor, number);
        for (i, value) in proprio.iter_mut().enumerate() {
            *value = proprio_value(actor, number, i);
        }
        // A valid action: the middle of each bound.
        let mut action: Vec<f32> = spec
            .low()
            .iter()
            .zip(spec.high())
            .map(|(low, high)| 0.5 * (low + high))
            .collect();
        let mut header = StepHeader {
            actor,
            episode,
            step_index,
            layout_hash: spec.layout_hash,
            reward: number as f32,
            discount: if flags & step_flags::TERMINAL != 0 {
                0.0
            } else {
                1.0
            },
            flags,
            ..StepHeader::versioned()
        };
        let mut bad_proprio = proprio.clone();
        match defect {
            Defect::None => good_sent.set(number + 1),
            Defect::NanReward => header.reward = f32::NAN,
            Defect::InfiniteProprio => {
                if let Some(value) = bad_proprio.last_mut() {
                    *value = f32::INFINITY;
                }
            }
            Defect::ActionOutOfBounds => action[0] = spec.high()[0] + 5.0,
            Defect::OtherRunsLayout => header.layout_hash = other_layout_hash,
            Defect::AfterEnd => header.reward = -1000.0 - step_index as f32,
        }
        let parts = StepParts {
            frame: &frame,
            proprio: &bad_proprio,
            state: &state,
            action: &action,
        };
        write_step(&publisher, &layout, &header, parts)?
            .send()
            .context("sending a step")?;
        Ok(())
    };
    let bad_kinds = [
        Defect::NanReward,
        Defect::InfiniteProprio,
        Defect::ActionOutOfBounds,
        Defect::OtherRunsLayout,
    ];
    if layout.proprio_len == 0 && bad_kinds.contains(&Defect::InfiniteProprio) {
        bail!("the spec has no proprio values to make infinite");
    }
    // Episode 0: good steps, then bad ones at the next index (each refused, so the good
    // terminal step that follows still continues the episode), then steps after its end.
    for index in 0..good {
        let flags = if index == 0 { step_flags::FIRST } else { 0 };
        send(0, index as u32, flags, Defect::None)?;
    }
    for defect in bad_kinds {
        for _ in 0..per_kind {
            send(0, good as u32, 0, defect)?;
        }
    }
    send(0, good as u32, step_flags::TERMINAL, Defect::None)?;
    for extra in 0..per_kind {
        send(0, (good + 1 + extra) as u32, 0, Defect::AfterEnd)?;
    }
    // Episode 1: good again; the server must go on storing.
    for index in 0..good {
        let flags = match index {
            0 => step_flags::FIRST,
            i if i + 1 == good => step_flags::TRUNCATED,
            _ => 0,
        };
        send(1, index as u32, flags, Defect::None)?;
    }
    std::thread::sleep(Duration::from_millis(linger_ms));
    println!(
        "good {} bad {}",
        good_sent.get(),
        per_kind * (bad_kinds.len() as u64 + 1)
    );
    Ok(())
}

/// Tries every way into a run's shared memory; one line per attempt.
fn try_attach(run: &str, proprio: u32, files: &[PathBuf]) {
    let report = |attempt: &str, result: Result<(), String>| match result {
        Ok(()) => println!("{attempt}: ok"),
        Err(why) => println!("{attempt}: refused ({})", why.replace('\n', " ")),
    };
    let limits = RunLimits {
        actors: 2,
        evaluators: 0,
    };
    let joined = RunIpc::join(run, "intruder", limits).map_err(|e| e.to_string());
    match joined {
        Err(why) => {
            report("join", Err(why.clone()));
            report("publish", Err(format!("not joined: {why}")));
            report("subscribe", Err(format!("not joined: {why}")));
        }
        Ok(ipc) => {
            report("join", Ok(()));
            let spec = real_size_spec(proprio).map_err(|e| e.to_string());
            let steps = spec
                .clone()
                .and_then(|spec| ipc.steps(&spec).map_err(|e| e.to_string()));
            let published = steps.as_ref().map_err(Clone::clone).and_then(|service| {
                let spec = spec.clone()?;
                let publisher = ipc
                    .step_publisher(service, &spec, Duration::from_millis(100))
                    .map_err(|e| e.to_string())?;
                let layout = spec.step_layout();
                let sample = publisher
                    .publisher()
                    .loan_slice_uninit(layout.total)
                    .map_err(|e| format!("{e:?}"))?
                    .write_from_fn(|_| 0u8);
                sample.send().map(|_| ()).map_err(|e| format!("{e:?}"))
            });
            report("publish", published);
            let subscribed = steps.as_ref().map_err(Clone::clone).and_then(|service| {
                service
                    .subscriber_builder()
                    .create()
                    .map(|_| ())
                    .map_err(|e| format!("{e:?}"))
            });
            report("subscribe", subscribed);
        }
    }
    for file in files {
        use std::os::unix::fs::FileTypeExt;
        let is_socket = std::fs::symlink_metadata(file).is_ok_and(|m| m.file_type().is_socket());
        if is_socket {
            // iceoryx2's event sockets: connecting needs write permission on the file.
            let connect = std::os::unix::net::UnixDatagram::unbound()
                .and_then(|socket| socket.connect(file))
                .map_err(|e| e.to_string());
            report(&format!("connect {}", file.display()), connect);
            continue;
        }
        let read = std::fs::File::open(file)
            .map(|_| ())
            .map_err(|e| e.to_string());
        report(&format!("read {}", file.display()), read);
        let write = std::fs::OpenOptions::new()
            .write(true)
            .open(file)
            .map(|_| ())
            .map_err(|e| e.to_string());
        report(&format!("write {}", file.display()), write);
    }
}
