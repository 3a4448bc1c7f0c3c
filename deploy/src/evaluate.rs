//! `mmrl eval RUN_DIR`: evaluates a run's saved policy without training, as Sample
//! Factory's `enjoy` or SB3's `evaluate_policy` do. The learner binary writes the
//! checkpoint's actor weights as a policy file (`mmrl-learner export-policy`); the actor
//! binary runs K episodes of it in fresh environments (`mmrl-actor evaluate`) on the run's
//! evaluation split, or with other perturbations or config keys, and films them from a
//! camera and at a size of the user's choice. Everything goes to
//! `RUN_DIR/evals/<checkpoint>-<unix time>/`: `policy.bin`, `config.toml` (what was
//! evaluated), `episodes.csv`, `summary.json`, `episode-<i>.gif`, `evaluate.log`.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, bail};

use crate::config::apply_override;
use crate::supervise::Binaries;

/// Which perturbations the evaluation's environments get.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Perturbation {
    /// The run's own (`env.perturb` of its config).
    Run,
    /// None at all.
    None,
    /// Moving occluders (default settings), no background video.
    Occlusions,
    /// A procedural background video (default settings), no occluders.
    Background,
    /// Both.
    Both,
}

/// `mmrl eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// The run directory (`runs/<id>`).
    pub run_dir: PathBuf,
    /// `latest`, `previous` (the one before it), N (the checkpoint kept at N updates:
    /// `learner.run.keep_checkpoint_every`) or a checkpoint folder.
    #[arg(long, default_value = "latest")]
    pub checkpoint: String,
    /// Perturbations of the evaluation's frames (default: the run's own).
    #[arg(long, value_enum, default_value_t = Perturbation::Run)]
    pub perturbation: Perturbation,
    /// Episodes, seeds, videos, recording (handed to `mmrl-actor evaluate`).
    #[command(flatten)]
    pub episodes: mmrl_shared::evaluation::EpisodeArgs,
    /// Override a key of the run's config for the evaluation (`key=value`), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Output folder (default `RUN_DIR/evals/<checkpoint>-<unix time>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The checkpoint folder `name` stands for.
fn checkpoint_dir(run_dir: &Path, name: &str) -> PathBuf {
    match name {
        "latest" => run_dir.join("checkpoints").join("latest"),
        "previous" => run_dir.join("checkpoints").join("latest.previous"),
        updates if !updates.is_empty() && updates.bytes().all(|b| b.is_ascii_digit()) => run_dir
            .join("checkpoints")
            .join(format!("updates-{updates}")),
        other => PathBuf::from(other),
    }
}

/// The run's config for the evaluation: its perturbations set as asked, then the overrides.
pub fn eval_config(
    run_config: &str,
    perturbation: Perturbation,
    overrides: &[String],
) -> Result<toml::Table> {
    let mut table: toml::Table =
        toml::from_str(run_config).context("reading the run's config.toml")?;
    let sets: &[&str] = match perturbation {
        Perturbation::Run => &[],
        Perturbation::None => &["env.perturb={}"],
        Perturbation::Occlusions => &["env.perturb={ occlusions = {} }"],
        Perturbation::Background => &["env.perturb={ background = {} }"],
        Perturbation::Both => &["env.perturb={ occlusions = {}, background = {} }"],
    };
    for set in sets
        .iter()
        .map(|s| s.to_string())
        .chain(overrides.iter().cloned())
    {
        apply_override(&mut table, &set).with_context(|| format!("--set {set}"))?;
    }
    Ok(table)
}

/// Runs `mmrl eval`; returns the output folder.
pub fn run(args: &EvalArgs, binaries: &Binaries) -> Result<PathBuf> {
    let run_dir = &args.run_dir;
    for file in ["config.toml", "spec.toml", "learner.toml"] {
        if !run_dir.join(file).is_file() {
            bail!(
                "{} is not an mmrl run directory: it has no {file}",
                run_dir.display()
            );
        }
    }
    let checkpoint = checkpoint_dir(run_dir, &args.checkpoint);
    if !checkpoint.join("agent.safetensors").is_file() {
        let mut kept: Vec<String> = std::fs::read_dir(run_dir.join("checkpoints"))
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                e.file_name()
                    .to_str()?
                    .strip_prefix("updates-")
                    .map(str::to_string)
            })
            .collect();
        kept.sort_by_key(|n| n.parse::<u64>().unwrap_or(0));
        bail!(
            "no checkpoint at {} (--checkpoint latest, previous, N or a checkpoint folder; kept ones: {})",
            checkpoint.display(),
            if kept.is_empty() {
                "none (learner.run.keep_checkpoint_every)".to_string()
            } else {
                kept.join(", ")
            }
        );
    }
    let out = args.out.clone().unwrap_or_else(|| {
        let secs = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        let name = checkpoint.file_name().map_or("checkpoint".into(), |n| {
            n.to_string_lossy().replace('.', "-")
        });
        run_dir.join("evals").join(format!("{name}-{secs}"))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    // The config first: a bad --set fails before anything runs.
    let text =
        std::fs::read_to_string(run_dir.join("config.toml")).context("reading config.toml")?;
    let table = eval_config(&text, args.perturbation, &args.overrides)?;
    let config = out.join("config.toml");
    std::fs::write(&config, toml::to_string(&table)?)
        .context("writing the evaluation's config.toml")?;

    let policy = out.join("policy.bin");
    let export = Command::new(&binaries.learner)
        .arg("export-policy")
        .arg("--config")
        .arg(run_dir.join("learner.toml"))
        .arg("--spec")
        .arg(run_dir.join("spec.toml"))
        .arg("--checkpoint")
        .arg(&checkpoint)
        .arg("--out")
        .arg(&policy)
        .env("RUST_LOG", "warn")
        .output()
        .context("starting mmrl-learner export-policy")?;
    if !export.status.success() {
        bail!(
            "exporting the policy of {}: {}",
            checkpoint.display(),
            String::from_utf8_lossy(&export.stderr).trim()
        );
    }
    println!(
        "mmrl: {} → {}",
        checkpoint.display(),
        String::from_utf8_lossy(&export.stdout).trim()
    );

    let log = std::fs::File::create(out.join("evaluate.log")).context("creating evaluate.log")?;
    let mut command = Command::new(&binaries.actor);
    command
        .arg("evaluate")
        .arg("--config")
        .arg(&config)
        .arg("--policy")
        .arg(&policy)
        .arg("--out")
        .arg(&out);
    command.args(args.episodes.to_args());
    let status = command
        .env("NO_COLOR", "1")
        .env("RUST_LOG", "info")
        .stderr(log)
        .status()
        .context("starting mmrl-actor evaluate")?;
    if !status.success() {
        let log = std::fs::read_to_string(out.join("evaluate.log")).unwrap_or_default();
        let last = log
            .lines()
            .rev()
            .take(5)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect::<Vec<_>>()
            .join("\n");
        bail!(
            "the evaluation failed ({status}); {}:\n{last}",
            out.join("evaluate.log").display()
        );
    }
    println!("mmrl: evaluation written to {}", out.display());
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const RUN: &str = "[env]\ntask = \"dmc/cartpole-swingup\"\n[env.perturb.background]\nwaves = 2\n[eval]\nepisodes = 5\n";

    #[test]
    fn the_evaluation_config_sets_the_perturbations_then_the_overrides() {
        let keep = eval_config(RUN, Perturbation::Run, &[]).unwrap();
        assert_eq!(
            keep["env"]["perturb"]["background"]["waves"].as_integer(),
            Some(2)
        );
        let none = eval_config(RUN, Perturbation::None, &[]).unwrap();
        assert!(none["env"]["perturb"].as_table().unwrap().is_empty());
        let occluded =
            eval_config(RUN, Perturbation::Occlusions, &["eval.episodes=2".into()]).unwrap();
        let perturb = occluded["env"]["perturb"].as_table().unwrap();
        assert!(perturb.contains_key("occlusions") && !perturb.contains_key("background"));
        assert_eq!(occluded["eval"]["episodes"].as_integer(), Some(2));
        let err = eval_config(RUN, Perturbation::Run, &["no_equals_sign".into()]).unwrap_err();
        assert!(format!("{err:#}").contains("no_equals_sign"), "{err:#}");
    }

    #[test]
    fn checkpoints_are_named_latest_previous_or_a_folder() {
        let run = Path::new("/runs/x");
        assert_eq!(
            checkpoint_dir(run, "latest"),
            Path::new("/runs/x/checkpoints/latest")
        );
        assert_eq!(
            checkpoint_dir(run, "previous"),
            Path::new("/runs/x/checkpoints/latest.previous")
        );
        assert_eq!(checkpoint_dir(run, "/tmp/ck"), Path::new("/tmp/ck"));
        assert_eq!(
            checkpoint_dir(run, "2000"),
            Path::new("/runs/x/checkpoints/updates-2000")
        );
    }
}
