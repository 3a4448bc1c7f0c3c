//! The `mmrl-actor` binary: `rollout` (step one task without wrappers and print every step
//! as JSON) and `render` (write a random-policy GIF). The actor process's `run` subcommand
//! joins these.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use mmrl_actor::dmc::{DmcConfig, DmcEnv, PhysicsState};
use mmrl_actor::env::Env;
use mmrl_actor::render::{RenderConfig, chw_to_hwc, write_png};
use mmrl_actor::rng::RandomState;

#[derive(Parser)]
#[command(name = "mmrl-actor", about = "mmrl actor: MuJoCo environments with images and proprioception")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Steps a task without wrappers (action repeat 1) and prints one JSON line per step:
    /// {"t", "reward", "discount", "proprio", "state", "qpos", "qvel"}; t counts the actions
    /// applied (line t is the state after action t-1, t = 1..=steps).
    Rollout {
        /// Task name, e.g. dmc/cheetah-run.
        #[arg(long)]
        task: String,
        /// Episode seed (dm_control's RandomState seed).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Control steps to take (stops early at the episode's end).
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// JSON {"qpos": [...], "qvel": [...]} set after the reset (derived quantities are
        /// recomputed with mj_forward).
        #[arg(long)]
        init_state: Option<PathBuf>,
        /// JSON list of action vectors, one per step (default: zeros).
        #[arg(long)]
        actions: Option<PathBuf>,
        /// Write each step's camera frame as DIR/frame_<t>.png.
        #[arg(long)]
        frames: Option<PathBuf>,
    },
    /// Writes a GIF of a uniformly random policy.
    Render {
        /// Task name, e.g. dmc/walker-walk.
        #[arg(long)]
        task: String,
        /// Clip length in simulated seconds.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Output GIF path.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the episode and of the random actions.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Frame size in pixels (square).
        #[arg(long, default_value_t = 240)]
        size: u32,
        /// GIF frames per second (frames are taken every k-th control step to match).
        #[arg(long, default_value_t = 25.0)]
        fps: f64,
    },
    /// Runs an actor (or, with --eval, the evaluator) of a run; the launcher starts it.
    Run(mmrl_actor::process::RunArgs),
    /// Checks the actor's sections of a run config and writes the run's EnvSpec TOML.
    Spec(mmrl_actor::process::SpecArgs),
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Rollout { task, seed, steps, init_state, actions, frames } => {
            rollout(&task, seed, steps, init_state, actions, frames)
        }
        Command::Render { task, seconds, out, seed, size, fps } => render(&task, seconds, &out, seed, size, fps),
        Command::Run(args) => {
            let steps = mmrl_actor::process::cli_run(&args).context("actor run")?;
            eprintln!("actor {} stopped after {steps} agent steps", args.index);
            Ok(())
        }
        Command::Spec(args) => {
            let spec = mmrl_actor::process::cli_spec(&args).context("actor spec")?;
            println!("{spec}");
            Ok(())
        }
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &PathBuf, what: &str) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {what} file {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{what} file {} is malformed", path.display()))
}

fn rollout(
    task: &str,
    seed: u64,
    steps: usize,
    init_state: Option<PathBuf>,
    actions: Option<PathBuf>,
    frames: Option<PathBuf>,
) -> Result<()> {
    let config = if frames.is_some() { DmcConfig::with_pixels() } else { DmcConfig::without_pixels() };
    let mut env = DmcEnv::new(task, &config).with_context(|| format!("making task {task}"))?;
    let n_act = env.spec().action_size as usize;
    let actions: Vec<Vec<f32>> = match &actions {
        Some(path) => {
            let list: Vec<Vec<f32>> = read_json(path, "actions")?;
            if list.len() < steps {
                bail!("actions file {} has {} actions, --steps asks for {steps}", path.display(), list.len());
            }
            list
        }
        None => vec![vec![0.0; n_act]; steps],
    };
    if let Some(dir) = &frames {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    env.reset(seed).with_context(|| format!("resetting {task} with seed {seed}"))?;
    if let Some(path) = &init_state {
        let state: PhysicsState = read_json(path, "state")?;
        env.set_physics_state(&state).with_context(|| format!("state file {}", path.display()))?;
    }
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    for (i, action) in actions.iter().take(steps).enumerate() {
        let t = env.step(action).with_context(|| format!("step {} (action {action:?})", i + 1))?;
        let line = serde_json::json!({
            "t": i + 1,
            "reward": t.reward,
            "discount": t.discount,
            "proprio": t.proprio,
            "state": t.state,
            "qpos": env.data().qpos(),
            "qvel": env.data().qvel(),
        });
        writeln!(out, "{line}")?;
        if let Some(dir) = &frames {
            let (h, w) = (env.spec().image_height, env.spec().image_width);
            let path = dir.join(format!("frame_{:04}.png", i + 1));
            write_png(&path, &chw_to_hwc(&t.frame, h as usize, w as usize), w, h)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        if t.last() {
            tracing::warn!("the episode ended after {} steps", i + 1);
            break;
        }
    }
    Ok(())
}

fn render(task: &str, seconds: f64, out: &PathBuf, seed: u64, size: u32, fps: f64) -> Result<()> {
    if !(seconds > 0.0 && seconds.is_finite()) || !(fps > 0.0 && fps.is_finite()) || size == 0 {
        bail!("--seconds and --fps must be positive and --size at least 1");
    }
    let config = DmcConfig { render: RenderConfig { height: size, width: size, ..RenderConfig::default() }, pixels: true };
    let mut env = DmcEnv::new(task, &config).with_context(|| format!("making task {task}"))?;
    let control_dt = env.data().model().opt().timestep * env.n_sub_steps() as f64;
    let steps = (seconds / control_dt).round() as usize;
    let every = ((1.0 / fps) / control_dt).round().max(1.0) as usize;
    let delay_cs = (every as f64 * control_dt * 100.0).round() as u16;
    let spec = *env.spec();
    let mut rng = RandomState::new(u32::try_from(seed).context("--seed must fit in 32 bits")?);
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut encoder = gif::Encoder::new(std::io::BufWriter::new(file), size as u16, size as u16, &[])
        .context("starting the GIF")?;
    encoder.set_repeat(gif::Repeat::Infinite).context("GIF repeat")?;
    let mut t = env.reset(seed)?;
    let mut written = 0;
    for i in 0..steps {
        if i % every == 0 {
            let rgb = chw_to_hwc(&t.frame, size as usize, size as usize);
            let mut frame = gif::Frame::from_rgb_speed(size as u16, size as u16, &rgb, 10);
            frame.delay = delay_cs.max(2);
            encoder.write_frame(&frame).context("writing a GIF frame")?;
            written += 1;
        }
        let action: Vec<f32> =
            spec.low().iter().zip(spec.high()).map(|(&lo, &hi)| rng.uniform(lo as f64, hi as f64) as f32).collect();
        t = env.step(&action)?;
        if t.last() {
            break;
        }
    }
    eprintln!("wrote {written} frames ({size}x{size}, every {every} control steps) to {}", out.display());
    Ok(())
}
