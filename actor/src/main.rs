//! The `mmrl-actor` binary: `rollout` (step one task without wrappers and print every step
//! as JSON) and `render` (write a random-policy GIF). The actor process's `run` subcommand
//! joins these.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use mmrl_actor::dmc::{DmcConfig, DmcEnv, PhysicsState};
use mmrl_actor::env::Env;
use mmrl_actor::jaco::expert::ScriptedExpert;
use mmrl_actor::jaco::{JacoConfig, JacoEnv};
use mmrl_actor::render::{RenderConfig, chw_to_hwc, write_png};
use mmrl_actor::rng::RandomState;

#[derive(Parser)]
#[command(
    name = "mmrl-actor",
    about = "mmrl actor: MuJoCo environments with images and proprioception"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Steps a task without wrappers (action repeat 1) and prints one JSON line per step:
    /// {"t", "reward", "discount", "success", "proprio", "state", "qpos", "qvel"}; t counts
    /// the actions applied (line t is the state after action t-1, t = 1..=steps). The
    /// episode's return and success go to stderr at the end.
    Rollout {
        /// Task name, e.g. dmc/cheetah-run.
        #[arg(long)]
        task: String,
        /// Episode seed (dm_control's RandomState seed).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Control steps to take (stops early at the episode's end). Default: 10, or the
        /// whole episode with `--policy scripted`.
        #[arg(long)]
        steps: Option<usize>,
        /// Where the actions come from: `zeros` (or the --actions file) or `scripted` (the
        /// Jaco tasks' scripted expert, which reads the privileged state).
        #[arg(long, value_enum, default_value_t = Policy::Zeros)]
        policy: Policy,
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
        /// `random` (uniform actions) or `scripted` (the Jaco tasks' expert).
        #[arg(long, value_enum, default_value_t = RenderPolicy::Random)]
        policy: RenderPolicy,
    },
    /// Runs an actor (or, with --eval, the evaluator) of a run; the launcher starts it.
    Run(mmrl_actor::process::RunArgs),
    /// Checks the actor's sections of a run config and writes the run's EnvSpec TOML.
    Spec(mmrl_actor::process::SpecArgs),
    /// Evaluates a saved policy (`mmrl-learner export-policy`) in fresh envs, without a
    /// learner: returns, success, videos (`mmrl eval RUN_DIR` runs it).
    Evaluate(mmrl_actor::evaluate::EvaluateArgs),
}

/// Actions of `rollout`.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Policy {
    /// All-zero actions, or the --actions file.
    Zeros,
    /// The scripted expert of a Jaco task.
    Scripted,
}

/// Actions of `render`.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum RenderPolicy {
    /// Uniformly random actions.
    Random,
    /// The scripted expert of a Jaco task.
    Scripted,
}

/// A DMC or a Jaco task, for the commands that need more than the `Env` trait.
enum TaskEnv {
    Dmc(Box<DmcEnv>),
    Jaco(Box<JacoEnv>),
}

impl TaskEnv {
    fn new(task: &str, render: RenderConfig, pixels: bool) -> Result<Self> {
        Ok(if task.starts_with("jaco/") {
            TaskEnv::Jaco(Box::new(
                JacoEnv::new(task, &JacoConfig { render, pixels })
                    .with_context(|| format!("making task {task}"))?,
            ))
        } else {
            TaskEnv::Dmc(Box::new(
                DmcEnv::new(task, &DmcConfig { render, pixels })
                    .with_context(|| format!("making task {task}"))?,
            ))
        })
    }

    fn env(&mut self) -> &mut dyn Env {
        match self {
            TaskEnv::Dmc(e) => e.as_mut(),
            TaskEnv::Jaco(e) => e.as_mut(),
        }
    }

    fn qpos_qvel(&self) -> (Vec<f64>, Vec<f64>) {
        match self {
            TaskEnv::Dmc(e) => (e.data().qpos().to_vec(), e.data().qvel().to_vec()),
            TaskEnv::Jaco(e) => (e.data().qpos().to_vec(), e.data().qvel().to_vec()),
        }
    }

    fn control_dt(&self) -> f64 {
        match self {
            TaskEnv::Dmc(e) => e.data().model().opt().timestep * e.n_sub_steps() as f64,
            TaskEnv::Jaco(e) => {
                e.data().model().opt().timestep * mmrl_actor::jaco::N_SUB_STEPS as f64
            }
        }
    }

    fn episode_steps(&self) -> usize {
        match self {
            TaskEnv::Dmc(e) => e.episode_steps() as usize,
            TaskEnv::Jaco(e) => e.episode_steps() as usize,
        }
    }

    /// The scripted expert of a Jaco task.
    fn expert(&self, task: &str) -> Result<ScriptedExpert> {
        match self {
            TaskEnv::Jaco(e) => Ok(ScriptedExpert::new(e.task().task)),
            TaskEnv::Dmc(_) => {
                bail!("--policy scripted needs a jaco/<task>; {task} has no scripted expert")
            }
        }
    }

    /// The expert's action at the current state.
    fn expert_action(&self, expert: &mut ScriptedExpert) -> Vec<f32> {
        match self {
            TaskEnv::Jaco(e) => expert.act(e).to_vec(),
            TaskEnv::Dmc(e) => vec![0.0; e.spec().action_size as usize],
        }
    }
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Rollout {
            task,
            seed,
            steps,
            policy,
            init_state,
            actions,
            frames,
        } => rollout(&task, seed, steps, policy, init_state, actions, frames),
        Command::Render {
            task,
            seconds,
            out,
            seed,
            size,
            fps,
            policy,
        } => render(&task, seconds, &out, seed, size, fps, policy),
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
        Command::Evaluate(args) => {
            let report = mmrl_actor::evaluate::evaluate(&args).context("actor evaluate")?;
            println!(
                "policy version {} ({} updates, {} env steps): {} episodes, mean return {:.2} (sd {:.2}), success rate {:.2}",
                report.policy_version,
                report.learner_step,
                report.env_steps,
                report.returns.len(),
                report.mean_return,
                report.sd_return,
                report.success_rate
            );
            for video in &report.videos {
                println!("video {}", video.display());
            }
            Ok(())
        }
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &PathBuf, what: &str) -> Result<T> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {what} file {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{what} file {} is malformed", path.display()))
}

fn rollout(
    task: &str,
    seed: u64,
    steps: Option<usize>,
    policy: Policy,
    init_state: Option<PathBuf>,
    actions: Option<PathBuf>,
    frames: Option<PathBuf>,
) -> Result<()> {
    let mut env = TaskEnv::new(task, RenderConfig::default(), frames.is_some())?;
    let mut expert = match policy {
        Policy::Scripted => {
            if actions.is_some() {
                bail!("--actions and --policy scripted exclude each other");
            }
            Some(env.expert(task)?)
        }
        Policy::Zeros => None,
    };
    let steps = steps.unwrap_or(if expert.is_some() {
        env.episode_steps()
    } else {
        10
    });
    let n_act = env.env().spec().action_size as usize;
    let actions: Vec<Vec<f32>> = match &actions {
        Some(path) => {
            let list: Vec<Vec<f32>> = read_json(path, "actions")?;
            if list.len() < steps {
                bail!(
                    "actions file {} has {} actions, --steps asks for {steps}",
                    path.display(),
                    list.len()
                );
            }
            list
        }
        None => vec![vec![0.0; n_act]; steps],
    };
    if let Some(dir) = &frames {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    env.env()
        .reset(seed)
        .with_context(|| format!("resetting {task} with seed {seed}"))?;
    if let Some(path) = &init_state {
        let state: PhysicsState = read_json(path, "state")?;
        match &mut env {
            TaskEnv::Dmc(e) => e
                .set_physics_state(&state)
                .with_context(|| format!("state file {}", path.display()))?,
            TaskEnv::Jaco(_) => bail!("--init-state is for the dmc/ tasks"),
        }
    }
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let (mut episode_return, mut success) = (0.0, false);
    for (i, action) in actions.iter().take(steps).enumerate() {
        let action = match expert.as_mut() {
            Some(x) => env.expert_action(x),
            None => action.clone(),
        };
        let t = env
            .env()
            .step(&action)
            .with_context(|| format!("step {} (action {action:?})", i + 1))?;
        episode_return += t.reward;
        success |= t.success;
        let (qpos, qvel) = env.qpos_qvel();
        let line = serde_json::json!({
            "t": i + 1,
            "reward": t.reward,
            "discount": t.discount,
            "success": t.success,
            "proprio": t.proprio,
            "state": t.state,
            "qpos": qpos,
            "qvel": qvel,
        });
        writeln!(out, "{line}")?;
        if let Some(dir) = &frames {
            let (h, w) = (env.env().spec().image_height, env.env().spec().image_width);
            let path = dir.join(format!("frame_{:04}.png", i + 1));
            write_png(&path, &chw_to_hwc(&t.frame, h as usize, w as usize), w, h)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        if t.last() {
            tracing::info!("the episode ended after {} steps", i + 1);
            break;
        }
    }
    eprintln!("return {episode_return:.3} success {success}");
    Ok(())
}

fn render(
    task: &str,
    seconds: f64,
    out: &PathBuf,
    seed: u64,
    size: u32,
    fps: f64,
    policy: RenderPolicy,
) -> Result<()> {
    if !(seconds > 0.0 && seconds.is_finite() && fps > 0.0 && fps.is_finite()) || size == 0 {
        bail!("--seconds and --fps must be positive and --size at least 1");
    }
    let mut env = TaskEnv::new(
        task,
        RenderConfig {
            height: size,
            width: size,
            ..RenderConfig::default()
        },
        true,
    )?;
    let mut expert = match policy {
        RenderPolicy::Scripted => Some(env.expert(task)?),
        RenderPolicy::Random => None,
    };
    let control_dt = env.control_dt();
    let steps = (seconds / control_dt).round() as usize;
    let every = ((1.0 / fps) / control_dt).round().max(1.0) as usize;
    let delay_cs = (every as f64 * control_dt * 100.0).round() as u16;
    let spec = *env.env().spec();
    let mut rng = RandomState::new(u32::try_from(seed).context("--seed must fit in 32 bits")?);
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut encoder =
        gif::Encoder::new(std::io::BufWriter::new(file), size as u16, size as u16, &[])
            .context("starting the GIF")?;
    encoder
        .set_repeat(gif::Repeat::Infinite)
        .context("GIF repeat")?;
    let mut t = env.env().reset(seed)?;
    let mut written = 0;
    for i in 0..steps {
        if i % every == 0 {
            let rgb = chw_to_hwc(&t.frame, size as usize, size as usize);
            let mut frame = gif::Frame::from_rgb_speed(size as u16, size as u16, &rgb, 10);
            frame.delay = delay_cs.max(2);
            encoder.write_frame(&frame).context("writing a GIF frame")?;
            written += 1;
        }
        let action: Vec<f32> = match expert.as_mut() {
            Some(x) => env.expert_action(x),
            None => spec
                .low()
                .iter()
                .zip(spec.high())
                .map(|(&lo, &hi)| rng.uniform(lo as f64, hi as f64) as f32)
                .collect(),
        };
        t = env.env().step(&action)?;
        if t.last() {
            break;
        }
    }
    eprintln!(
        "wrote {written} frames ({size}x{size}, every {every} control steps) to {}",
        out.display()
    );
    Ok(())
}
