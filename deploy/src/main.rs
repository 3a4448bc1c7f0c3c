//! `mmrl`: the launcher. It reads one run config, checks it (every process checks its own
//! sections before anything starts), creates the run directory, starts the replay server,
//! the learner, N actors and the evaluator, supervises them (restarts a crashed actor with
//! backoff; stops or restarts the learner and the replay server per config), shows
//! progress, shuts the run down cleanly on SIGINT/SIGTERM or when a budget is spent, and
//! ends with a summary table (non-zero exit if anything failed). `--test` is the
//! single-host test mode: a tiny run whose every stage is checked, PASS or FAIL.

mod config;
mod evaluate;
mod exporter;
mod progress;
mod reference;
mod resume;
mod supervise;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::Parser;

use config::RunFile;
use mmrl_shared::config::cluster::Role;

/// Launch an mmrl run.
#[derive(Parser, Debug)]
#[command(name = "mmrl", version, about, args_conflicts_with_subcommands = true)]
struct Args {
    /// `eval RUN_DIR`: evaluate a run's saved policy without training.
    #[command(subcommand)]
    command: Option<Sub>,
    /// Run config (TOML). Default: MERL on jaco/reach-duplo where the learner has a CUDA
    /// device, MERL on dmc/cartpole-swingup (the 30-minute CPU run) otherwise.
    #[arg(conflicts_with = "resume")]
    config: Option<PathBuf>,
    /// Continue a stopped or killed run: its own config (`RUN_DIR/config.toml`; `--set`
    /// still applies, e.g. a larger `run.max_env_steps`), the learner's newest checkpoint
    /// and the replay's; every CSV and event file is appended to, and the env-step count,
    /// the versions and the wall time continue where they stopped.
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["test", "check"])]
    resume: Option<PathBuf>,
    /// Number of actor processes (overrides run.actors).
    #[arg(long)]
    actors: Option<usize>,
    /// This host's part of a run over several hosts (overrides cluster.role): `hub` (the
    /// replay server, the learner, the evaluator, `run.actors` actors and the hub's bridge)
    /// or `actors` (actors and a bridge to the hub at `--connect`).
    #[arg(long, value_enum, conflicts_with = "test")]
    role: Option<Role>,
    /// The hub's Zenoh endpoint for `--role actors` (`tcp/10.0.0.1:7447`, `tls/hub:7447`;
    /// repeatable; overrides cluster.connect).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// Override one config key (`key=value`), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Single-host test mode: a short run of every process with tiny sizes; prints PASS
    /// or FAIL per check and exits 0 only if all pass.
    #[arg(long)]
    test: bool,
    /// Check the config and exit: every process checks its own sections, as before a run,
    /// in a scratch run directory removed afterwards. Starts no process of the run and
    /// leaves no file; prints `mmrl: config ok: <spec>` (exit 0) or the error (exit 2).
    #[arg(long)]
    check: bool,
    /// Print the fully resolved config of CONFIG (and the --set overrides): every key of
    /// every section with its value, defaults filled in, as a run's config.toml holds it;
    /// the config is checked as by --check; nothing starts.
    #[arg(long, conflicts_with_all = ["check", "test", "resume"])]
    print_config: bool,
    /// Print the config reference (every key of every section: type, default, doc; the
    /// page docs/config.md) as Markdown and exit.
    #[arg(long, exclusive = true)]
    config_reference: bool,
}

/// Subcommands.
#[derive(clap::Subcommand, Debug)]
enum Sub {
    /// Evaluate a run's saved policy in fresh actors without a learner: returns, success
    /// rate and videos (camera and size of your choice) into RUN_DIR/evals/.
    Eval(evaluate::EvalArgs),
}

/// The repository's `deploy/configs/` folder (baked in at build time).
fn configs_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs")
}

/// What the learner binary says it can train on (`mmrl-learner probe`): CUDA available
/// and the device count. A learner that cannot be asked counts as CPU only.
fn learner_has_cuda(learner: &Path) -> bool {
    let Ok(out) = std::process::Command::new(learner).arg("probe").output() else {
        return false;
    };
    let text = String::from_utf8_lossy(&out.stdout);
    out.status.success()
        && text.lines().any(|l| l.trim() == "cuda_available=true")
        && text.lines().any(|l| {
            l.strip_prefix("device_count=")
                .and_then(|n| n.trim().parse::<u32>().ok())
                .is_some_and(|n| n > 0)
        })
}

/// The config of a plain `deploy/run.sh`: MERL on jaco/reach-duplo at the paper's sizes
/// where the learner has a CUDA device; on a CPU host MERL on cartpole-swingup, the run
/// that visibly learns within 30 minutes on 2 cores.
fn default_config(test: bool, binaries: &supervise::Binaries) -> PathBuf {
    let name = if test {
        "test.toml"
    } else if learner_has_cuda(&binaries.learner) {
        "merl-reach-duplo.toml"
    } else {
        "merl-cartpole-cpu.toml"
    };
    configs_dir().join(name)
}

/// The mmrl binaries beside this one.
fn binaries() -> Result<supervise::Binaries> {
    let exe = std::env::current_exe().context("locating the mmrl binary")?;
    let dir = exe.parent().context("the mmrl binary has no folder")?;
    let find = |name: &str| -> Result<PathBuf> {
        let path = dir.join(name);
        if path.is_file() {
            Ok(path)
        } else {
            bail!(
                "{} not found beside {} (build the workspace: cargo build --release --workspace --bins)",
                name,
                exe.display()
            )
        }
    };
    Ok(supervise::Binaries {
        actor: find("mmrl-actor")?,
        replay: find("mmrl-replay")?,
        learner: find("mmrl-learner")?,
        // Needed by a cluster's roles only: looked for when one is asked for.
        bridge: dir.join("mmrl-bridge"),
    })
}

fn run_id(file: &RunFile) -> String {
    file.run.id.clone().unwrap_or_else(|| {
        let secs = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        format!("run-{secs}-{}", std::process::id())
    })
}

fn prepare(args: &Args) -> Result<supervise::Run> {
    let binaries = binaries()?;
    let mut overrides = args.overrides.clone();
    if let Some(resume) = &args.resume {
        // The run's own config, under the id and parent folder it has now.
        if !resume.join("config.toml").is_file() {
            bail!(
                "{} is not a run directory to resume: it has no config.toml",
                resume.display()
            );
        }
        let name = resume
            .file_name()
            .and_then(|n| n.to_str())
            .context("the run directory has no name")?;
        let parent = resume
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        overrides.insert(
            0,
            format!("run.id={}", toml::Value::String(name.to_string())),
        );
        overrides.insert(
            1,
            format!(
                "run.dir={}",
                toml::Value::String(parent.display().to_string())
            ),
        );
        let recorded =
            toml::from_str::<toml::Table>(&std::fs::read_to_string(resume.join("config.toml"))?)
                .ok()
                .and_then(|t| {
                    config::get(&t, &["replay", "checkpoint", "dir"])
                        .and_then(toml::Value::as_str)
                        .map(PathBuf::from)
                });
        if recorded.is_some_and(|dir| !dir.is_dir()) {
            // The run folder was moved: its replay checkpoints moved with it.
            overrides.insert(
                2,
                format!(
                    "replay.checkpoint.dir={}",
                    toml::Value::String(resume.join("replay").display().to_string())
                ),
            );
        }
    }
    let config_path = match (&args.resume, &args.config) {
        (Some(dir), _) => dir.join("config.toml"),
        (None, Some(config)) => config.clone(),
        (None, None) => default_config(args.test, &binaries),
    };
    if let Some(actors) = args.actors {
        overrides.push(format!("run.actors={actors}"));
    }
    if let Some(role) = args
        .role
        .and_then(|r| clap::ValueEnum::to_possible_value(&r))
    {
        overrides.push(format!("cluster.role=\"{}\"", role.get_name()));
    }
    if !args.connect.is_empty() {
        let endpoints = toml::Value::Array(
            args.connect
                .iter()
                .map(|e| toml::Value::String(e.clone()))
                .collect(),
        );
        overrides.push(format!("cluster.connect={endpoints}"));
    }
    let (mut file, mut table) = RunFile::load(&config_path, &overrides)
        .with_context(|| format!("config {}", config_path.display()))?;
    if file.cluster.role != Role::Single && !binaries.bridge.is_file() {
        bail!(
            "--role {:?} needs {} (build the workspace: cargo build --release --workspace --bins)",
            file.cluster.role,
            binaries.bridge.display()
        );
    }
    let id = run_id(&file);
    file.run.id = Some(id.clone());
    config::apply_override(&mut table, &format!("run.id=\"{id}\""))?;
    let dir = Path::new(&file.run.dir).join(&id);
    config::derive_settings(&mut table, &dir)?;
    file = toml::Value::Table(table.clone())
        .try_into()
        .context("re-reading the derived config")?;
    if dir.join("config.toml").exists() && args.resume.is_none() {
        bail!(
            "run directory {} exists already: choose another run.id, or continue it with --resume {}",
            dir.display(),
            dir.display()
        );
    }
    let fresh_dir = !dir.exists();
    for sub in ["logs", "checkpoints", "replay", "plots", "videos"] {
        std::fs::create_dir_all(dir.join(sub))
            .with_context(|| format!("creating {}", dir.join(sub).display()))?;
    }
    let resolved = toml::to_string(&table).context("writing the resolved config")?;
    std::fs::write(dir.join("config.toml"), &resolved).context("writing config.toml")?;
    let write_section = |name: &str, section: &toml::Table| -> Result<PathBuf> {
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(&path, toml::to_string(section)?)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(path)
    };
    let launch = resume::next_launch(&dir, args.resume.is_some())
        .context("writing the run's launch count")?;
    let replay_config = write_section("replay", &file.replay)?;
    let learner_config = write_section("learner", &file.learner)?;
    Ok(supervise::Run {
        id,
        dir,
        file,
        binaries,
        replay_config,
        learner_config,
        test_mode: args.test,
        fresh_dir,
        resumed: args.resume.is_some(),
        launch,
    })
}

/// `--check`: prepares the run in a scratch folder, runs every process's check, removes
/// the folder.
fn check_only(mut args: Args) -> ExitCode {
    let scratch = std::env::temp_dir().join(format!("mmrl-check-{}", std::process::id()));
    args.overrides.push(format!(
        "run.dir={}",
        toml::Value::String(scratch.display().to_string())
    ));
    let result = prepare(&args).and_then(|run| {
        let checked = run.check()?;
        let resolved = std::fs::read_to_string(run.dir.join("config.toml"))
            .context("reading the resolved config")?;
        Ok((checked, resolved))
    });
    std::fs::remove_dir_all(&scratch).ok();
    match result {
        Ok((_, resolved)) if args.print_config => {
            print!("{resolved}");
            ExitCode::SUCCESS
        }
        Ok((checked, _)) => {
            for line in &checked.learner_lines {
                println!("mmrl: {line}");
            }
            println!("mmrl: config ok: {}", checked.spec_line);
            ExitCode::SUCCESS
        }
        Err(err) => {
            eprintln!("mmrl: {err:#}");
            ExitCode::from(2)
        }
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    if let Some(Sub::Eval(eval)) = &args.command {
        return match binaries().and_then(|b| evaluate::run(eval, &b)) {
            Ok(_) => ExitCode::SUCCESS,
            Err(err) => {
                eprintln!("mmrl eval: {err:#}");
                ExitCode::from(2)
            }
        };
    }
    if args.config_reference {
        return match reference::schemas() {
            Ok(sections) => {
                print!("{}", reference::render(&sections));
                ExitCode::SUCCESS
            }
            Err(err) => {
                eprintln!("mmrl: {err:#}");
                ExitCode::from(2)
            }
        };
    }
    if args.check || args.print_config {
        return check_only(args);
    }
    let run = match prepare(&args) {
        Ok(run) => run,
        Err(err) => {
            eprintln!("mmrl: {err:#}");
            return ExitCode::from(2);
        }
    };
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(runtime) => runtime,
        Err(err) => {
            eprintln!("mmrl: cannot start the async runtime: {err}");
            return ExitCode::from(2);
        }
    };
    match runtime.block_on(supervise::run(run)) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(err) => {
            eprintln!("mmrl: {err:#}");
            ExitCode::from(1)
        }
    }
}
