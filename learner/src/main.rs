//! `mmrl-learner`: the learner process. Reads a [`LearnerConfig`] (a preset from
//! `learner/configs/` or the run's resolved config), builds the agent, and trains it on
//! batches from the run's replay server (`--run-id`, `--spec`) or, with `--synthetic`,
//! from the in-process drawn-target task. Publishes actor weights on the run's `weights`
//! service, writes `metrics.csv` and checkpoints into `--run-dir`, checkpoints and exits
//! on SIGTERM / SIGINT, and continues exactly from the last checkpoint with `--resume` (the
//! one before it when the last fails its checksums; afresh when there is none).

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Parser;
use mmrl_learner::agent::Agent;
use mmrl_learner::agents::coral::CoralAgent;
use mmrl_learner::agents::merl::MerlAgent;
use mmrl_learner::agents::sac::SacAgent;
use mmrl_learner::config::{AgentConfig, LearnerConfig};
use mmrl_learner::data::replay_client::{self, BatchSource, ReplaySource, Request};
use mmrl_learner::data::sequences::MovingTargetTask;
use mmrl_learner::data::source::SampleKind;
use mmrl_learner::data::synthetic::{DrawnTargetTask, SequenceSource, SyntheticSource};
use mmrl_learner::device::DeviceReport;
use mmrl_learner::run::{RunEnv, WeightsOut, checkpoint_dir, train};
use mmrl_shared::ipc::{RunIpc, RunLimits};
use mmrl_shared::nets::ObsDims;
use mmrl_shared::wire::EnvSpec;

/// Command line.
#[derive(Debug, Parser)]
#[command(
    name = "mmrl-learner",
    about = "mmrl learner: MERL, DrQ-v2, DDPG-state, SAC-state, CoRAL",
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true
)]
struct Cli {
    /// `probe`: print what this host's libtorch can use, and exit.
    #[command(subcommand)]
    command: Option<Command>,
    /// Learner config (TOML, a `LearnerConfig`).
    #[arg(long, required = true)]
    config: Option<PathBuf>,
    /// Run directory (metrics.csv, checkpoints/).
    #[arg(long, required = true)]
    run_dir: Option<PathBuf>,
    /// Run id of the replay and actors to join (not with --synthetic).
    #[arg(long)]
    run_id: Option<String>,
    /// The run's environment spec (the replay server's spec TOML).
    #[arg(long)]
    spec: Option<PathBuf>,
    /// Train on the in-process drawn-target task instead of a replay server.
    #[arg(long)]
    synthetic: bool,
    /// Continue from `<run-dir>/checkpoints/latest`.
    #[arg(long)]
    resume: bool,
    /// Override `run.max_updates`.
    #[arg(long)]
    max_updates: Option<u64>,
    /// Actor processes of the run (sizes the services).
    #[arg(long, default_value_t = 4)]
    actors: usize,
    /// Evaluator processes of the run.
    #[arg(long, default_value_t = 0)]
    evaluators: usize,
    /// Check the config (and, with --spec, build the agent for the run's spec) and exit.
    #[arg(long)]
    check: bool,
    /// With --check: write the config with every default filled in (TOML) to this file.
    #[arg(long, requires = "check")]
    resolved: Option<PathBuf>,
}

/// Subcommands.
#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Print `cuda_available=…`, `device_count=…` and `device.N=<name>` lines: what this
    /// host's libtorch can train on (the launcher picks its default config from it).
    Probe,
    /// Write a checkpoint's actor weights as a policy file (`mmrl_shared::policy_file`),
    /// the weights the learner would publish at that checkpoint; `mmrl eval` evaluates it.
    /// Prints `version=… updates=… env_steps=… parameters=…`.
    ExportPolicy {
        /// Learner config of the run (`<run>/learner.toml`).
        #[arg(long)]
        config: PathBuf,
        /// The run's environment spec (`<run>/spec.toml`).
        #[arg(long)]
        spec: PathBuf,
        /// Checkpoint folder (`<run>/checkpoints/latest`).
        #[arg(long)]
        checkpoint: PathBuf,
        /// The policy file to write.
        #[arg(long)]
        out: PathBuf,
    },
}

/// `export-policy`: loads the checkpoint into the run's agent (on the CPU, checksums
/// checked) and writes the actor weights with the header the learner publishes them with.
fn export_policy(config: &Path, spec: &Path, checkpoint: &Path, out: &Path) -> anyhow::Result<()> {
    let config = LearnerConfig::from_file(config).context("reading the learner config")?;
    let spec = read_spec(spec)?;
    let mut agent = build_agent(
        &config.agent,
        &agent_dims(&config.agent, &spec),
        tch::Device::Cpu,
        config.run.seed,
    )?;
    agent
        .load(checkpoint)
        .with_context(|| format!("loading the checkpoint {}", checkpoint.display()))?;
    // The run's env steps at the checkpoint (state.json), for the evaluation's frame axis.
    let state = std::fs::read_to_string(checkpoint.join("state.json")).unwrap_or_default();
    let env_steps = serde_json::from_str::<serde_json::Value>(&state)
        .ok()
        .and_then(|v| v.get("env_steps")?.as_u64())
        .unwrap_or(0);
    let weights = agent.actor_weights()?;
    let header = mmrl_shared::wire::WeightsHeader {
        schema_version: mmrl_shared::wire::SCHEMA_VERSION,
        // Which start took them is not in the checkpoint: the file is loaded alone.
        learner_start: 0,
        version: mmrl_learner::run::policy_version(agent.updates(), config.run.publish_every),
        learner_step: agent.updates(),
        parameter_count: weights.len() as u64,
        layout_hash: agent.actor_layout_hash(),
        env_layout_hash: spec.layout_hash,
        env_steps,
    };
    mmrl_shared::policy_file::write(out, &header, &weights).context("writing the policy file")?;
    println!(
        "version={} updates={} env_steps={} parameters={}",
        header.version, header.learner_step, header.env_steps, header.parameter_count
    );
    Ok(())
}

fn read_spec(path: &Path) -> anyhow::Result<EnvSpec> {
    mmrl_shared::spec_file::SpecFile::read(path).context("reading the run's spec file")
}

/// The observation sizes the configured agent trains on: MERL and SAC on frame stacks,
/// CoRAL's RSSM on single frames (the replay's sequences carry no stacks).
fn agent_dims(config: &AgentConfig, spec: &EnvSpec) -> ObsDims {
    match config {
        AgentConfig::Coral(_) => ObsDims::one_frame(spec),
        AgentConfig::Merl(_) | AgentConfig::SacState(_) => ObsDims::from_spec(spec),
    }
}

/// Builds the configured agent for `dims` ([`agent_dims`] of the run's spec).
fn build_agent(
    config: &AgentConfig,
    dims: &ObsDims,
    device: tch::Device,
    seed: u64,
) -> anyhow::Result<Box<dyn Agent>> {
    Ok(match config {
        AgentConfig::Merl(merl) => {
            Box::new(MerlAgent::new(merl, dims, device, seed).context("building the MERL agent")?)
        }
        AgentConfig::SacState(sac) => {
            Box::new(SacAgent::new(sac, dims, device, seed).context("building the SAC agent")?)
        }
        AgentConfig::Coral(coral) => Box::new(
            CoralAgent::new(coral, dims, device, seed).context("building the CoRAL agent")?,
        ),
    })
}

/// Loads the newest checkpoint that passes its checksums: `dir`, else the one before it
/// (a torn or corrupted one is refused with the reason logged). No checkpoint at all (the
/// learner died before its first) starts afresh; checkpoints that all fail are an error.
fn resume(agent: &mut dyn Agent, dir: &Path) -> anyhow::Result<()> {
    let mut refused = Vec::new();
    for candidate in mmrl_learner::agent::checkpoint_candidates(dir) {
        if !candidate.exists() {
            continue;
        }
        match agent.load(&candidate) {
            Ok(()) => {
                tracing::info!(updates = agent.updates(), from = %candidate.display(), refused = refused.len(), "resumed");
                return Ok(());
            }
            Err(err) => {
                tracing::error!(%err, "learner/checkpoint_refused: trying the one before it");
                refused.push(err.to_string());
            }
        }
    }
    if refused.is_empty() {
        tracing::warn!(dir = %dir.display(), "no learner checkpoint to resume from; starting afresh");
        return Ok(());
    }
    bail!(
        "no usable learner checkpoint in {}: {}",
        dir.display(),
        refused.join("; ")
    )
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match &cli.command {
        Some(Command::Probe) => {
            print!("{}", DeviceReport::probe().to_lines());
            return Ok(());
        }
        Some(Command::ExportPolicy {
            config,
            spec,
            checkpoint,
            out,
        }) => return export_policy(config, spec, checkpoint, out),
        None => {}
    }
    let (Some(config_path), Some(run_dir)) = (&cli.config, &cli.run_dir) else {
        bail!("give --config and --run-dir (or the probe subcommand)");
    };
    let mut config = LearnerConfig::from_file(config_path).context("reading the learner config")?;
    if let Some(max_updates) = cli.max_updates {
        config.run.max_updates = max_updates;
    }
    if config.run.threads > 0 {
        tch::set_num_threads(config.run.threads);
    }
    let report = DeviceReport::probe();
    let device = mmrl_learner::device::resolve(&config.run, &report)?;
    if cli.check {
        if let Some(spec_path) = &cli.spec {
            let spec = read_spec(spec_path)?;
            build_agent(
                &config.agent,
                &agent_dims(&config.agent, &spec),
                tch::Device::Cpu,
                config.run.seed,
            )?;
        }
        if let Some(path) = &cli.resolved {
            std::fs::write(path, toml::to_string(&config)?)
                .with_context(|| format!("writing {}", path.display()))?;
        }
        // The launcher prints these lines on the console and in summary.txt.
        println!("learner device: {}", report.describe(device));
        if device == tch::Device::Cpu
            && config.run.device == "auto"
            && mmrl_learner::device::gpu_sized(&config.agent)
        {
            println!(
                "warning: learner.run.device = \"auto\" resolved to the CPU, but this agent has the papers' \
                 GPU sizes: one update will take seconds (use a CPU preset, or a host where \
                 `mmrl-learner probe` reports CUDA)"
            );
        }
        return Ok(());
    }
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let resolved = toml::to_string(&config).context("serialising the resolved config")?;
    std::fs::write(run_dir.join("learner-config.toml"), resolved)
        .context("writing learner-config.toml")?;
    mmrl_shared::signals::install().context("installing the signal handlers")?;
    // Weights go out through replay_client::publish_weights only.
    let synthetic_env = RunEnv {
        layout_hash: 0,
        action_repeat: 1,
    };
    let (mut source, mut agent, env, publisher): (Box<dyn BatchSource>, Box<dyn Agent>, RunEnv, _) =
        if cli.synthetic && matches!(config.agent, AgentConfig::Coral(_)) {
            let task = MovingTargetTask::default();
            let agent = build_agent(&config.agent, &task.dims(), device, config.run.seed)?;
            let sampling = agent.sampling();
            let SampleKind::Sequences { len } = sampling.kind else {
                bail!("CoRAL samples sub-sequences");
            };
            (
                Box::new(SequenceSource::new(
                    task,
                    256,
                    64,
                    sampling.batch as i64,
                    len as i64,
                    config.run.seed,
                )),
                agent,
                synthetic_env,
                None,
            )
        } else if cli.synthetic {
            let task = DrawnTargetTask::default();
            let agent = build_agent(&config.agent, &task.dims(), device, config.run.seed)?;
            let batch = agent.sampling().batch as i64;
            (
                Box::new(SyntheticSource::new(
                    task,
                    8192,
                    batch,
                    config.run.seed as i64,
                )),
                agent,
                synthetic_env,
                None,
            )
        } else {
            let (Some(run_id), Some(spec_path)) = (&cli.run_id, &cli.spec) else {
                bail!("give --run-id and --spec to train from a replay server, or --synthetic");
            };
            let (spec, action_repeat) =
                mmrl_shared::spec_file::SpecFile::read_with_repeat(spec_path)
                    .context("reading the run's spec file")?;
            let agent = build_agent(
                &config.agent,
                &agent_dims(&config.agent, &spec),
                device,
                config.run.seed,
            )?;
            let limits = RunLimits {
                actors: cli.actors,
                evaluators: cli.evaluators,
            };
            let ipc = RunIpc::join(run_id, "learner", limits).context("joining the run")?;
            let parameters = agent.actor_weights()?.len();
            let publisher =
                (ipc.weights_publisher(parameters)).context("opening the weights publisher")?;
            let request = Request::for_sampling(&agent.sampling(), &spec);
            let timeout = Duration::from_millis(u64::from(config.run.sample_timeout_ms));
            let mut source =
                ReplaySource::connect(ipc, &spec, request, timeout, config.run.prefetch)
                    .context("connecting to the replay server")?
                    .with_stop(mmrl_shared::signals::flag())
                    .with_pinned_memory(device.is_cuda());
            // The first requests go out now, while the weights are published and the
            // checkpoint (if any) is read.
            source.prefetch().context("starting the sampler")?;
            let env = RunEnv {
                layout_hash: spec.layout_hash,
                action_repeat,
            };
            (Box::new(source), agent, env, Some(publisher))
        };
    if cli.resume {
        resume(agent.as_mut(), &checkpoint_dir(run_dir))?;
    }
    let mut publish = |out: WeightsOut<'_>| match (&publisher, out) {
        (Some(publisher), WeightsOut::Publish(weights, version)) => {
            replay_client::publish_weights(publisher, weights, version)
        }
        (Some(publisher), WeightsOut::Connect) => Ok(publisher.deliver_history()?),
        (None, _) => Ok(()),
    };
    tracing::info!(device = %report.describe(device), prefetch = config.run.prefetch, parameters = agent.actor_weights()?.len(), "learner starting");
    let summary = train(
        agent.as_mut(),
        source.as_mut(),
        &mut publish,
        &config.run,
        env,
        run_dir,
        mmrl_shared::signals::flag(),
    )
    .context("training")?;
    tracing::info!(
        updates = summary.updates,
        published = summary.published,
        update_s = summary.update_s,
        batch_wait_s = summary.batch_wait_s,
        "learner stopped; checkpoint written"
    );
    Ok(())
}
