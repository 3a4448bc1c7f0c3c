//! `mmrl-actor evaluate`: a saved policy (`mmrl_shared::policy_file`, written by
//! `mmrl-learner export-policy` from a checkpoint) in fresh environments, without a learner,
//! a replay or any IPC: K episodes of the deterministic policy on the run's evaluation split
//! (its perturbations, or others the caller's config sets), their returns and success, and
//! videos. `mmrl eval RUN_DIR` runs it.
//!
//! A video can show another camera or size than the policy's observations: a second env of
//! the same task, rendering only that view, steps in lockstep with the first (same seed,
//! same actions: MuJoCo is deterministic, and the two envs' proprio are compared at every
//! step to prove it).

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::env::Env;
use crate::perturb::Split;
use crate::process::{
    ActorRunConfig, Observation, Policy, ProcessError, episode_seed, make_env_for, write_gif,
};

/// `mmrl-actor evaluate`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvaluateArgs {
    /// The run config to evaluate in ([env], [eval], [learner.agent]: the run's own, as
    /// `mmrl eval` writes it with the caller's overrides).
    #[arg(long)]
    pub config: PathBuf,
    /// The policy file (`mmrl-learner export-policy`).
    #[arg(long)]
    pub policy: PathBuf,
    /// Folder for `episodes.csv`, `summary.json` and the videos.
    #[arg(long)]
    pub out: PathBuf,
    /// Episodes, seeds, videos, recording.
    #[command(flatten)]
    pub episodes: mmrl_shared::evaluation::EpisodeArgs,
}

/// One recorded step: what the policy saw and what it did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RecordedStep {
    /// The frame stack, `[frame_stack · channels, height, width]` u8, flattened (empty
    /// without an image).
    pub stack: Vec<u8>,
    /// The stack's shape: `[frame_stack · channels, height, width]`.
    pub stack_shape: [u32; 3],
    /// The proprioceptive vector.
    pub proprio: Vec<f32>,
    /// The privileged state vector.
    pub state: Vec<f32>,
    /// The deterministic action in [-1, 1].
    pub action: Vec<f32>,
}

/// What an evaluation found.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalReport {
    /// The policy's version.
    pub policy_version: u64,
    /// Learner updates done when the policy was saved.
    pub learner_step: u64,
    /// The run's env steps when the policy was saved.
    pub env_steps: u64,
    /// Per episode: the return.
    pub returns: Vec<f64>,
    /// Per episode: the length in agent steps.
    pub lengths: Vec<u32>,
    /// Per episode: whether it succeeded.
    pub successes: Vec<bool>,
    /// Mean of the returns.
    pub mean_return: f64,
    /// Sample SD of the returns (ddof 1; 0 for one episode).
    pub sd_return: f64,
    /// Fraction of the episodes that succeeded.
    pub success_rate: f64,
    /// The video files written.
    pub videos: Vec<PathBuf>,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> ProcessError + '_ {
    move |e| ProcessError::Config {
        path: path.display().to_string(),
        detail: e.to_string(),
    }
}

/// Runs the evaluation and writes its files.
pub fn evaluate(cli: &EvaluateArgs) -> Result<EvalReport, ProcessError> {
    let args = &cli.episodes;
    let config = ActorRunConfig::from_file(&cli.config)?;
    let (header, weights) =
        mmrl_shared::policy_file::read(&cli.policy).map_err(|e| ProcessError::Config {
            path: cli.policy.display().to_string(),
            detail: e.to_string(),
        })?;
    let mut env = make_env_for(&config.env, Split::Eval)?;
    let spec = *env.spec();
    let mut policy = Policy::new(&config.policy, &spec)?;
    if !policy.maybe_load(&header, &weights, spec.layout_hash)? {
        return Err(ProcessError::Transport(format!(
            "the policy file holds version {}, no trained weights",
            header.version
        )));
    }
    // The video's own view, if it differs from the observation's.
    let mut video_env = if args.video_size.is_some() || args.camera.is_some() {
        let mut view = config.env.clone();
        view.dmc.pixels = true;
        if let Some(size) = args.video_size {
            view.dmc.render.height = size;
            view.dmc.render.width = size;
        }
        if args.camera.is_some() {
            view.dmc.render.camera = args.camera;
        }
        Some(make_env_for(&view, Split::Eval)?)
    } else {
        if !spec.has_image() && args.videos > 0 {
            tracing::warn!("the task has no image: give --video-size for a video");
        }
        None
    };
    std::fs::create_dir_all(&cli.out).map_err(io(&cli.out))?;
    let episodes = args.episodes.unwrap_or(config.eval.episodes);
    let mut report = EvalReport {
        policy_version: header.version,
        learner_step: header.learner_step,
        env_steps: header.env_steps,
        returns: vec![],
        lengths: vec![],
        successes: vec![],
        mean_return: 0.0,
        sd_return: 0.0,
        success_rate: 0.0,
        videos: vec![],
    };
    let csv_path = cli.out.join("episodes.csv");
    let mut csv = std::fs::File::create(&csv_path).map_err(io(&csv_path))?;
    // Every row is the policy at its training agent step and frame (the run's namespace,
    // `mmrl_shared::metrics`).
    let (agent_step, frame) = (
        header.env_steps,
        mmrl_shared::metrics::frames(header.env_steps, config.env.wrappers.action_repeat),
    );
    writeln!(
        csv,
        "{},{},episode,seed,return,length,success",
        mmrl_shared::metrics::AGENT_STEP,
        mmrl_shared::metrics::FRAME
    )
    .map_err(io(&csv_path))?;
    for episode in 0..episodes {
        let seed = episode_seed(args.seed ^ 0xe5a1, 0, episode as usize, u64::MAX);
        let mut t = env.reset(seed)?;
        let filmed = episode < args.videos;
        let mut view = match video_env.as_mut().filter(|_| filmed) {
            Some(video) => Some((video.reset(seed)?, video)),
            None => None,
        };
        let mut frames = Vec::new();
        let (mut total, mut success, mut length) = (0.0, false, 0u32);
        let mut prev_action = vec![0.0f32; spec.action_size as usize];
        let mut recorded = Vec::new();
        loop {
            if filmed {
                match &view {
                    Some((step, _)) => frames.push(step.frame.clone()),
                    None if spec.has_image() => frames.push(t.frame.clone()),
                    None => {}
                }
            }
            if t.last() {
                break;
            }
            let stack = env.stacked();
            let action = policy
                .act(&[Observation {
                    stack: &stack,
                    step: &t,
                    prev_action: &prev_action,
                }])?
                .remove(0);
            if episode == 0 && (recorded.len() as u32) < args.record {
                recorded.push(RecordedStep {
                    stack_shape: [
                        spec.frame_stack * spec.image_channels,
                        spec.image_height,
                        spec.image_width,
                    ],
                    stack,
                    proprio: t.proprio.clone(),
                    state: t.state.clone(),
                    action: action.clone(),
                });
            }
            t = env.step(&action)?;
            if let Some((step, video)) = view.as_mut() {
                *step = video.step(&action)?;
                if step.proprio != t.proprio {
                    return Err(ProcessError::Transport(format!(
                        "the video env left the evaluated env's trajectory at step {length} of episode {episode}"
                    )));
                }
            }
            prev_action = action;
            total += t.reward;
            success |= t.success;
            length += 1;
        }
        writeln!(
            csv,
            "{agent_step},{frame},{episode},{seed},{total:.6},{length},{}",
            u8::from(success)
        )
        .map_err(io(&csv_path))?;
        if !recorded.is_empty() {
            let path = cli.out.join("record.json");
            let text = serde_json::to_string(&recorded)
                .map_err(|e| ProcessError::Transport(e.to_string()))?;
            std::fs::write(&path, text).map_err(io(&path))?;
        }
        tracing::info!(
            episode,
            episode_return = total,
            length,
            success,
            "eval/episode"
        );
        if !frames.is_empty() {
            let (w, h) = match &view {
                Some((_, video)) => (video.spec().image_width, video.spec().image_height),
                None => (spec.image_width, spec.image_height),
            };
            let path = cli.out.join(format!("episode-{episode}.gif"));
            write_gif(&path, &frames, w, h, 4)?;
            report.videos.push(path);
        }
        report.returns.push(total);
        report.lengths.push(length);
        report.successes.push(success);
    }
    let n = report.returns.len() as f64;
    if n > 0.0 {
        report.mean_return = report.returns.iter().sum::<f64>() / n;
        report.success_rate = report.successes.iter().filter(|&&s| s).count() as f64 / n;
        if n > 1.0 {
            let var = report
                .returns
                .iter()
                .map(|r| (r - report.mean_return).powi(2))
                .sum::<f64>()
                / (n - 1.0);
            report.sd_return = var.sqrt();
        }
    }
    let summary_path = cli.out.join("summary.json");
    let text = serde_json::to_string_pretty(&report)
        .map_err(|e| ProcessError::Transport(e.to_string()))?;
    std::fs::write(&summary_path, text + "\n").map_err(io(&summary_path))?;
    Ok(report)
}
