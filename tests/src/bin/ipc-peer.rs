//! `ipc-peer`: a real separate process for the multi-process IPC tests and the IPC
//! benchmark. `publish` streams deterministic steps (or one kind of malformed step) on a
//! run's `steps` service; `open-steps` only opens the service (for layout-mismatch tests).

use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use iceoryx2::service::port_factory::PortFactory;
use mmrl_shared::ipc::{RunIpc, RunLimits, StepParts, write_step};
use mmrl_shared::wire::{StepHeader, step_flags};
use mmrl_tests::{EPISODE_LEN, frame_byte, proprio_value, real_size_spec};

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
    },
    /// Open the steps service with a spec of `proprio` values, then exit.
    OpenSteps {
        #[arg(long)]
        run: String,
        #[arg(long)]
        proprio: u32,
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
        } => publish(
            &run,
            actor,
            count,
            first_episode,
            proprio,
            (sleep_us, linger_ms),
            malformed,
            wait_for_subscriber,
        ),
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

#[allow(clippy::too_many_arguments)]
fn publish(
    run: &str,
    actor: u32,
    count: u64,
    first_episode: u64,
    proprio_size: u32,
    (sleep_us, linger_ms): (u64, u64),
    malformed: Option<Malformed>,
    wait_for_subscriber: bool,
) -> Result<()> {
    let spec = real_size_spec(proprio_size)?;
    let layout = spec.step_layout();
    let ipc = RunIpc::join(
        run,
        &format!("peer-{actor}"),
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
    let action = vec![0.25f32; layout.action_len];
    for step in 0..count {
        let episode = first_episode + step / EPISODE_LEN;
        let step_index = (step % EPISODE_LEN) as u32;
        for (i, byte) in frame.iter_mut().enumerate() {
            *byte = frame_byte(actor, step, i);
        }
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
            let sample = write_step(&publisher, &layout, &header, parts)?;
            sample.send().context("sending a step")?;
        } else {
            let mut sample = publisher.loan_slice_uninit(len).context("loaning a step")?;
            *sample.user_header_mut() = header;
            let sample = sample.write_from_fn(|i| frame[i % frame.len()]);
            sample.send().context("sending a step")?;
        }
        if sleep_us > 0 {
            std::thread::sleep(Duration::from_micros(sleep_us));
        }
    }
    // iceoryx2 drops the undelivered samples of a publisher that is gone: stay until the
    // subscriber has had time to take them (the actor does the same on a clean shutdown).
    std::thread::sleep(Duration::from_millis(linger_ms));
    println!("published {count}");
    Ok(())
}
