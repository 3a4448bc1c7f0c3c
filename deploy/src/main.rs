//! `mmrl`: the launcher. It will read one run config, start the replay server, the
//! learner, N actors and the evaluator, supervise them and write the run directory
//! (issue "Runs"). Until then it parses its command line and says plainly what is missing.

use std::process::ExitCode;

use clap::Parser;

/// Launch an mmrl run.
#[derive(Parser, Debug)]
#[command(name = "mmrl", version, about)]
struct Args {
    /// Run config (TOML). Default: MERL on jaco/reach-duplo.
    config: Option<std::path::PathBuf>,
    /// Number of actor processes.
    #[arg(long)]
    actors: Option<usize>,
    /// Override one config key (`key=value`), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Single-host test mode: a short run of every process with tiny sizes.
    #[arg(long)]
    test: bool,
}

/// The parts a run needs that do not exist yet.
const MISSING: &[&str] = &[
    "the actor process (`mmrl-actor run`: envs, policy forward pass, step publishing)",
    "the supervising launcher (start, restart and stop the processes; the run directory)",
    "the jaco/* tasks (the default task, jaco/reach-duplo)",
];

fn main() -> ExitCode {
    let args = Args::parse();
    tracing::debug!(?args, "mmrl launcher");
    eprintln!("mmrl: a run cannot start yet; missing:");
    for part in MISSING {
        eprintln!("  - {part}");
    }
    eprintln!("see README.md (\"Status\") for what works today: deploy/test.sh and deploy/bench.sh");
    ExitCode::from(2)
}
