//! Starting, watching and stopping the processes of one run, the progress display, the
//! run directory's launcher-written files (`episodes.csv`, `eval.csv`, `summary.txt`) and
//! the test mode's checks.
//!
//! The launcher is one thread (a current-thread tokio runtime): it polls its children,
//! its iceoryx2 subscribers (episodes, replay stats) and the learner's `metrics.csv` every
//! 100 ms, and reacts to SIGINT/SIGTERM.
//!
//! Faults: a child that exits is restarted per the run's policies (actors with exponential
//! backoff); a child that uses no CPU time for `run.hang_timeout_s` (SIGSTOPped, deadlocked)
//! is SIGKILLed and handled as a crash; every child gets SIGTERM from the kernel when the
//! launcher dies (`PR_SET_PDEATHSIG`), so a killed launcher leaves no process behind; and
//! at start the launcher removes the iceoryx2 files of earlier runs none of whose nodes is
//! alive (a crashed run's leftovers), besides its own run's.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use mmrl_shared::ipc::{RunIpc, RunLimits};
use mmrl_shared::wire::{EpisodeStats, ReplayStats, control_event};
use tokio::process::{Child, Command};

use crate::config::{CrashPolicy, RunFile};
use crate::resume::{self, EvalPoint};

/// Longest delay before restarting a crashed actor, seconds (the doubling backoff stops here).
const MAX_RESTART_BACKOFF_S: f64 = 60.0;

/// Paths of the process binaries.
#[derive(Debug, Clone)]
pub struct Binaries {
    /// `mmrl-actor`.
    pub actor: PathBuf,
    /// `mmrl-replay`.
    pub replay: PathBuf,
    /// `mmrl-learner`.
    pub learner: PathBuf,
}

/// What the processes' checks said of a config.
#[derive(Debug, Clone)]
pub struct Checked {
    /// The actor's spec line (task, image, proprio, action sizes).
    pub spec_line: String,
    /// `cuda:0 (<name>)` or `cpu`: the device the learner resolved.
    pub learner_device: String,
    /// The learner's console lines: `learner device: …` and warnings.
    pub learner_lines: Vec<String>,
}

/// A prepared run: config checked, run directory made.
#[derive(Debug)]
pub struct Run {
    /// Run id.
    pub id: String,
    /// Run directory.
    pub dir: PathBuf,
    /// The config.
    pub file: RunFile,
    /// The binaries to start.
    pub binaries: Binaries,
    /// `[replay]` as its own file.
    pub replay_config: PathBuf,
    /// `[learner]` as its own file.
    pub learner_config: PathBuf,
    /// `--test`: check every stage and print PASS/FAIL.
    pub test_mode: bool,
    /// Whether `dir` was made for this run (then a refused config removes it again).
    pub fresh_dir: bool,
    /// `--resume`: the run continues in its directory from its checkpoints.
    pub resumed: bool,
    /// Which launch of the run this is (1: the first; each `--resume` one more; the file
    /// `launches` of the run directory).
    pub launch: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Kind {
    Replay,
    Learner,
    Actor(u32),
    Eval,
}

impl Kind {
    fn name(self) -> String {
        match self {
            Kind::Replay => "replay".into(),
            Kind::Learner => "learner".into(),
            Kind::Actor(i) => format!("actor-{i}"),
            Kind::Eval => "eval".into(),
        }
    }
}

struct Proc {
    kind: Kind,
    child: Option<Child>,
    restarts: u32,
    restart_at: Option<Instant>,
    last_exit: Option<String>,
    failed: bool,
    /// CPU time (ns) last seen and when it last changed.
    progress: Option<(u64, Instant)>,
    /// Times it was killed as hung.
    hangs: u32,
    /// When it was found gone (for the restart line).
    down_since: Option<Instant>,
}

/// The state letter of a process (`/proc/<pid>/stat`) and the CPU time its threads have
/// used, in nanoseconds (the sum of `/proc/<pid>/task/*/schedstat`, exact to the
/// nanosecond, so a process that polls rarely still shows progress).
fn cpu_time(pid: u32) -> Option<(char, u64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name may hold spaces and parentheses: the fields start after the last ')'.
    let state = text[text.rfind(')')? + 1..]
        .split_whitespace()
        .next()?
        .chars()
        .next()?;
    let mut nanos = 0u64;
    for task in std::fs::read_dir(format!("/proc/{pid}/task"))
        .ok()?
        .flatten()
    {
        let Ok(stat) = std::fs::read_to_string(task.path().join("schedstat")) else {
            continue;
        };
        nanos += stat
            .split_whitespace()
            .next()
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0);
    }
    Some((state, nanos))
}

/// Whether a process has made no progress for `timeout` (updating `progress`); returns its
/// state letter when it is hung. Progress is CPU time used; a runnable process (`R`) that
/// gets no CPU is starved by a busy host, not hung, and counts as progressing.
fn hung(pid: u32, progress: &mut Option<(u64, Instant)>, timeout: Duration) -> Option<char> {
    let (state, used) = cpu_time(pid)?;
    let now = Instant::now();
    match progress {
        Some((seen, since)) if *seen == used && state != 'R' => {
            (now.duration_since(*since) >= timeout).then_some(state)
        }
        _ => {
            *progress = Some((used, now));
            None
        }
    }
}

/// The iceoryx2 run prefixes (`mmrl_<8 hex>_`) that files under `/dev/shm` carry.
fn shm_run_prefixes() -> std::collections::BTreeSet<String> {
    let mut prefixes = std::collections::BTreeSet::new();
    let Ok(entries) = std::fs::read_dir(mmrl_shared::ipc::SHM_DIR) else {
        return prefixes;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        if let Some(hex) = name.strip_prefix("mmrl_").and_then(|rest| rest.get(..9))
            && hex.ends_with('_')
            && hex[..8].bytes().all(|b| b.is_ascii_hexdigit())
        {
            prefixes.insert(format!("mmrl_{hex}"));
        }
    }
    prefixes
}

/// Files under `/dev/shm` and iceoryx2's root folder whose names start with `prefix`.
fn prefix_files(prefix: &str, root: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut dirs = vec![PathBuf::from(mmrl_shared::ipc::SHM_DIR), root.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries.flatten() {
            if entry.file_type().is_ok_and(|t| t.is_dir()) {
                dirs.push(entry.path());
            } else if entry.file_name().to_string_lossy().starts_with(prefix) {
                found.push(entry.path());
            }
        }
    }
    found
}

/// Fails when processes of a run with this id are alive on this host: the id namespaces
/// every shared-memory service, so a second run with it would join the first one's.
fn refuse_live_run(run_id: &str) -> Result<()> {
    use iceoryx2::prelude::{CallbackProgression, Node, NodeState};
    let config = mmrl_shared::ipc::run_config(run_id)?;
    let mut live = 0;
    Node::<mmrl_shared::ipc::Service>::list(&config, |state| {
        if !matches!(state, NodeState::Dead(_)) {
            live += 1;
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("listing the nodes of run {run_id}: {e:?}"))?;
    if live > 0 {
        bail!(
            "a run with id {run_id} is already running on this host ({live} live processes): choose another run.id"
        );
    }
    Ok(())
}

/// Removes the iceoryx2 files of earlier runs (any run id) that have no live node: what a
/// crashed or killed run left. A run whose files changed in the last 5 s is left alone
/// (it may be starting). Returns (runs cleaned, files removed).
pub fn remove_dead_runs_leftovers() -> (usize, usize) {
    use iceoryx2::prelude::{CallbackProgression, FileName, Node, NodeState, SemanticString};
    let (mut runs, mut files) = (0, 0);
    for prefix in shm_run_prefixes() {
        let mut config = iceoryx2::config::Config::default();
        let Ok(name) = FileName::new(prefix.as_bytes()) else {
            continue;
        };
        config.global.prefix = name;
        let mut live = 0;
        let listed = Node::<mmrl_shared::ipc::Service>::list(&config, |state| {
            if !matches!(state, NodeState::Dead(_)) {
                live += 1;
            }
            CallbackProgression::Continue
        });
        if listed.is_err() || live > 0 {
            continue;
        }
        let root = PathBuf::from(config.global.root_path().to_string());
        let paths = prefix_files(&prefix, &root);
        let recent = paths.iter().any(|path| {
            std::fs::metadata(path)
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_none_or(|age| age < Duration::from_secs(5))
        });
        if recent || paths.is_empty() {
            continue;
        }
        runs += 1;
        files += paths
            .iter()
            .filter(|path| std::fs::remove_file(path).is_ok())
            .count();
    }
    (runs, files)
}

struct Monitor {
    episodes_csv: std::fs::File,
    /// The learning curve, one row per evaluation round as it completes.
    eval_csv: std::fs::File,
    /// One row per replay-stats sample: the run's throughput timeline.
    progress_csv: std::fs::File,
    episodes: u64,
    train_returns_random: Vec<f64>,
    max_train_version: u64,
    eval_rounds: BTreeMap<u64, Vec<EpisodeStats>>,
    eval_points: Vec<EvalPoint>,
    eval_episodes_per_round: u64,
    replay: Option<ReplayStats>,
    /// A resumed run's env steps until its replay reports (0 for a new run): what the rows
    /// written before that report are stamped with.
    env_steps_before: u64,
    updates: u64,
    started: Instant,
}

impl Monitor {
    fn env_steps(&self) -> u64 {
        self.replay.map_or(self.env_steps_before, |s| s.inserts)
    }

    /// Keeps the newest replay stats and appends them to `progress.csv`.
    fn record_replay(&mut self, stats: ReplayStats) -> Result<()> {
        self.replay = Some(stats);
        let unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        // Each row is written whole in one call: the metrics exporter tails these files.
        let mut row = format!(
            "{unix_s:.3},{:.3},{},{},{},{},{},{},{}",
            self.started.elapsed().as_secs_f64(),
            stats.inserts,
            stats.size,
            stats.samples,
            stats.insert_waits,
            stats.sample_waits,
            stats.rejected,
            self.updates
        );
        // Per reason (`dropped_nan_reward`, ...), so a refused step shows in the run's files.
        for count in &stats.rejected_by_reason[..mmrl_shared::validate::REJECTION_KINDS] {
            row.push_str(&format!(",{count}"));
        }
        row.push('\n');
        self.progress_csv.write_all(row.as_bytes())?;
        Ok(())
    }

    fn record(&mut self, stats: &EpisodeStats) -> Result<()> {
        let row = format!(
            "{:.3},{},{},{},{},{},{},{:.6},{},{}\n",
            self.started.elapsed().as_secs_f64(),
            stats.actor,
            stats.env_slot,
            stats.episode,
            stats.eval,
            stats.policy_version,
            stats.length,
            stats.episode_return,
            stats.success,
            self.env_steps()
        );
        self.episodes_csv.write_all(row.as_bytes())?;
        let env_steps = self.env_steps();
        if stats.eval == 1 {
            let round = self.eval_rounds.entry(stats.policy_version).or_default();
            round.push(*stats);
            if round.len() as u64 == self.eval_episodes_per_round {
                let n = round.len() as f64;
                let point = EvalPoint {
                    version: stats.policy_version,
                    env_steps,
                    mean_return: round.iter().map(|e| e.episode_return).sum::<f64>() / n,
                    success_rate: round.iter().map(|e| f64::from(e.success)).sum::<f64>() / n,
                };
                let row = format!(
                    "{},{},{:.6},{:.4}\n",
                    point.version, point.env_steps, point.mean_return, point.success_rate
                );
                self.eval_csv.write_all(row.as_bytes())?;
                self.eval_points.push(point);
            }
        } else {
            self.episodes += 1;
            self.max_train_version = self.max_train_version.max(stats.policy_version);
            if stats.policy_version == 0 {
                self.train_returns_random.push(stats.episode_return);
            }
        }
        Ok(())
    }
}

/// Whether `dir` holds a non-empty TensorBoard event file.
fn has_events(dir: &Path) -> bool {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .any(|entry| {
            entry
                .file_name()
                .to_string_lossy()
                .starts_with("events.out.tfevents.")
                && entry.metadata().is_ok_and(|m| m.len() > 0)
        })
}

/// Reads the `update` column of the last row of `metrics.csv`.
fn learner_updates(run_dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(run_dir.join("metrics.csv")).ok()?;
    let mut lines = text.lines();
    let header = lines.next()?;
    let column = header.split(',').position(|c| c == "update")?;
    let last = text.lines().last()?;
    last.split(',')
        .nth(column)?
        .parse::<f64>()
        .ok()
        .map(|v| v as u64)
}

impl Run {
    fn limits(&self) -> RunLimits {
        RunLimits {
            actors: self.file.run.actors,
            evaluators: self.file.run.evaluators,
        }
    }

    fn spec_path(&self) -> PathBuf {
        self.dir.join("spec.toml")
    }

    fn command(&self, kind: Kind, resume: bool, incarnation: u64) -> Result<Command> {
        let limits = self.limits();
        let (actors, evaluators) = (limits.actors.to_string(), limits.evaluators.to_string());
        let config = self.dir.join("config.toml");
        let mut command = match kind {
            Kind::Replay => {
                let mut c = Command::new(&self.binaries.replay);
                c.arg("--run-id")
                    .arg(&self.id)
                    .arg("--spec")
                    .arg(self.spec_path());
                c.arg("--config").arg(&self.replay_config);
                c
            }
            Kind::Learner => {
                let mut c = Command::new(&self.binaries.learner);
                c.arg("--config")
                    .arg(&self.learner_config)
                    .arg("--run-dir")
                    .arg(&self.dir);
                c.arg("--run-id")
                    .arg(&self.id)
                    .arg("--spec")
                    .arg(self.spec_path());
                if resume {
                    c.arg("--resume");
                }
                c
            }
            Kind::Actor(index) => {
                let mut c = Command::new(&self.binaries.actor);
                c.arg("run")
                    .arg("--config")
                    .arg(&config)
                    .arg("--run-id")
                    .arg(&self.id);
                c.arg("--index")
                    .arg(index.to_string())
                    .arg("--incarnation")
                    .arg(incarnation.to_string());
                c
            }
            Kind::Eval => {
                let mut c = Command::new(&self.binaries.actor);
                c.arg("run")
                    .arg("--config")
                    .arg(&config)
                    .arg("--run-id")
                    .arg(&self.id);
                c.arg("--eval")
                    .arg("--run-dir")
                    .arg(&self.dir)
                    .arg("--incarnation")
                    .arg(incarnation.to_string());
                if self.resumed {
                    c.arg("--resumed");
                }
                c
            }
        };
        command
            .arg("--actors")
            .arg(&actors)
            .arg("--evaluators")
            .arg(&evaluators);
        let log_path = self.dir.join("logs").join(format!("{}.log", kind.name()));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?;
        let err = log.try_clone()?;
        // The logs are files: plain text, no colour codes (tracing-subscriber honours NO_COLOR).
        command
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(err)
            .env("NO_COLOR", "1")
            .kill_on_drop(true);
        // SAFETY: `dies_with_launcher` calls only async-signal-safe functions (prctl,
        // getppid) and allocates nothing between fork and exec.
        unsafe {
            command.pre_exec(dies_with_launcher(std::process::id()));
        }
        command.env(
            "RUST_LOG",
            std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()),
        );
        Ok(command)
    }

    /// Every process checks its own sections of the config, starting nothing that runs:
    /// `mmrl-actor spec` (which also writes `spec.toml`), `mmrl-replay --check`,
    /// `mmrl-learner --check`. Returns the spec line, or the first refusal with its
    /// owner's message (which names the key).
    pub fn check(&self) -> Result<Checked> {
        let config = self.dir.join("config.toml");
        let spec = self.spec_path();
        // Each process also writes its sections with every default filled in: config.toml
        // becomes the fully resolved config (what the processes then read).
        let resolved = self.dir.join(".resolved");
        std::fs::create_dir_all(&resolved)
            .with_context(|| format!("creating {}", resolved.display()))?;
        let (actor_sections, replay_section, learner_section) = (
            resolved.join("actor.toml"),
            resolved.join("replay.toml"),
            resolved.join("learner.toml"),
        );
        let spec_line = self.preflight(
            "mmrl-actor",
            &self.binaries.actor,
            &[
                "spec".as_ref(),
                "--config".as_ref(),
                config.as_os_str(),
                "--out".as_ref(),
                spec.as_os_str(),
                "--resolved".as_ref(),
                actor_sections.as_os_str(),
            ],
        )?;
        self.preflight(
            "mmrl-replay",
            &self.binaries.replay,
            &[
                "--check".as_ref(),
                "--run-id".as_ref(),
                self.id.as_ref(),
                "--spec".as_ref(),
                spec.as_os_str(),
                "--config".as_ref(),
                self.replay_config.as_os_str(),
                "--resolved".as_ref(),
                replay_section.as_os_str(),
            ],
        )?;
        let learner = self.preflight(
            "mmrl-learner",
            &self.binaries.learner,
            &[
                "--check".as_ref(),
                "--config".as_ref(),
                self.learner_config.as_os_str(),
                "--run-dir".as_ref(),
                self.dir.as_os_str(),
                "--spec".as_ref(),
                spec.as_os_str(),
                "--resolved".as_ref(),
                learner_section.as_os_str(),
            ],
        )?;
        self.write_resolved(&actor_sections, &replay_section, &learner_section)?;
        std::fs::remove_dir_all(&resolved).ok();
        // `learner device: …` and any `warning: …` (a GPU-sized agent on the CPU).
        let learner_lines: Vec<String> = learner
            .lines()
            .map(str::trim)
            .filter(|l| l.starts_with("learner device:") || l.starts_with("warning:"))
            .map(String::from)
            .collect();
        let learner_device = learner_lines
            .iter()
            .find_map(|l| l.strip_prefix("learner device:"))
            .map_or_else(|| "unknown".to_string(), |d| d.trim().to_string());
        Ok(Checked {
            spec_line,
            learner_device,
            learner_lines,
        })
    }

    /// Writes `config.toml` (and `replay.toml`, `learner.toml`) as the fully resolved
    /// config: `[run]` as the launcher read it, every other section as its process
    /// resolved it (every default filled in).
    fn write_resolved(&self, actor: &Path, replay: &Path, learner: &Path) -> Result<()> {
        let read = |path: &Path| -> Result<toml::Table> {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))
        };
        let mut table = toml::Table::new();
        table.insert(
            "run".into(),
            toml::Value::try_from(&self.file.run).context("serialising [run]")?,
        );
        table.extend(read(actor)?);
        let (replay, learner) = (read(replay)?, read(learner)?);
        std::fs::write(&self.replay_config, toml::to_string(&replay)?)
            .context("writing replay.toml")?;
        std::fs::write(&self.learner_config, toml::to_string(&learner)?)
            .context("writing learner.toml")?;
        table.insert("replay".into(), toml::Value::Table(replay));
        table.insert("learner".into(), toml::Value::Table(learner));
        std::fs::write(self.dir.join("config.toml"), toml::to_string(&table)?)
            .context("writing config.toml")?;
        Ok(())
    }

    /// Runs a checking command before the run starts; fails with its output.
    fn preflight(&self, what: &str, program: &Path, args: &[&std::ffi::OsStr]) -> Result<String> {
        let out = std::process::Command::new(program)
            .args(args)
            .output()
            .with_context(|| format!("running {}", program.display()))?;
        if !out.status.success() {
            bail!(
                "{what} refused the config:\n{}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
    }
}

/// The `pre_exec` hook of every child of the launcher: the child gets SIGTERM when the
/// launcher dies (even by SIGKILL); if it died before the hook ran, the start fails
/// instead of leaving an orphan. Only async-signal-safe calls (prctl, getppid).
pub(crate) fn dies_with_launcher(
    launcher: u32,
) -> impl FnMut() -> std::io::Result<()> + Send + Sync + 'static {
    move || {
        // SAFETY: prctl(PR_SET_PDEATHSIG) is async-signal-safe and touches no memory of
        // ours (its argument is a signal number, not a pointer).
        if unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) } != 0
            // SAFETY: getppid is async-signal-safe, takes no arguments and cannot fail.
            || unsafe { libc::getppid() } as u32 != launcher
        {
            return Err(std::io::Error::other("the launcher is gone"));
        }
        Ok(())
    }
}

fn spawn(run: &Run, proc: &mut Proc, resume: bool) -> Result<()> {
    // Each launch of a run counts 1000 incarnations, each restart within it one more.
    let incarnation = run.launch.saturating_sub(1) * 1000 + u64::from(proc.restarts);
    let child = run
        .command(proc.kind, resume, incarnation)?
        .spawn()
        .with_context(|| format!("starting {}", proc.kind.name()))?;
    proc.child = Some(child);
    Ok(())
}

fn signal(child: &Child, sig: libc::c_int) {
    if let Some(pid) = child.id() {
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(pid as libc::pid_t, sig);
        }
    }
}

/// Runs the run to its end; returns whether everything succeeded (and, in test mode,
/// every check passed).
pub async fn run(run: Run) -> Result<bool> {
    // A resumed run's clock goes on from the wall time its progress.csv reached.
    let before = if run.resumed {
        resume::wall_seconds(&run.dir)
    } else {
        0.0
    };
    let started = Instant::now()
        .checked_sub(Duration::from_secs_f64(before))
        .unwrap_or_else(Instant::now);
    let settings = run.file.run.clone();
    // Every process checks its own sections before anything starts.
    let checked = match run
        .check()
        .and_then(|checked| refuse_live_run(&run.id).map(|()| checked))
    {
        Ok(checked) => checked,
        Err(err) => {
            // Nothing started: leave nothing behind either.
            if run.fresh_dir {
                std::fs::remove_dir_all(&run.dir).ok();
            }
            return Err(err);
        }
    };
    for line in &checked.learner_lines {
        println!("mmrl: {line}");
    }
    println!("mmrl: run {} in {}", run.id, run.dir.display());
    println!("mmrl: {}", checked.spec_line);
    mmrl_shared::ipc::remove_run_leftovers(&run.id)?;
    let (dead_runs, dead_files) = remove_dead_runs_leftovers();
    if dead_runs > 0 {
        println!(
            "mmrl: removed {dead_files} shared-memory files of {dead_runs} dead earlier run(s)"
        );
    }

    let ipc = RunIpc::join(&run.id, "launcher", run.limits())?;
    let episodes_service = ipc.episodes()?;
    let episodes = episodes_service
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("episodes subscriber: {e:?}"))?;
    let stats_service = ipc.replay_stats()?;
    let stats = stats_service
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("replay stats subscriber: {e:?}"))?;
    let control = ipc.control()?;
    let notifier = control
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("control notifier: {e:?}"))?;

    // Appended to (a resumed run's rows go on after the earlier ones); the header once.
    let csv = resume::append_csv(&run.dir.join("episodes.csv"), resume::EPISODES_HEADER)?;
    let mut progress_header = String::from(
        "unix_s,wall_s,env_steps,replay_size,samples,insert_waits,sample_waits,rejected,updates",
    );
    for code in 0..mmrl_shared::validate::REJECTION_KINDS {
        progress_header.push_str(&format!(
            ",{}",
            mmrl_shared::validate::Rejection::name_of(code)
        ));
    }
    let progress_csv = resume::append_csv(&run.dir.join("progress.csv"), &progress_header)?;
    let eval_csv = resume::append_csv(&run.dir.join("eval.csv"), resume::EVAL_HEADER)?;
    let earlier = if run.resumed {
        resume::Earlier::read(&run.dir)
    } else {
        resume::Earlier::default()
    };
    if run.resumed {
        println!(
            "mmrl: resuming (launch {}) after {:.0} s, {} episodes and {} evaluation rounds; the learner and the replay restore their newest checkpoints",
            run.launch,
            before,
            earlier.train_episodes,
            earlier.eval_points.len()
        );
    }
    let eval_episodes = run
        .file
        .eval
        .get("episodes")
        .and_then(toml::Value::as_integer)
        .unwrap_or(5)
        .max(1) as u64;
    let mut monitor = Monitor {
        episodes_csv: csv,
        eval_csv,
        progress_csv,
        episodes: earlier.train_episodes,
        train_returns_random: earlier.train_returns_random,
        max_train_version: earlier.max_train_version,
        eval_rounds: BTreeMap::new(),
        eval_points: earlier.eval_points,
        eval_episodes_per_round: eval_episodes,
        replay: None,
        env_steps_before: if run.resumed {
            resume::env_steps(&run.dir)
        } else {
            0
        },
        updates: 0,
        started,
    };

    let mut kinds = vec![Kind::Replay, Kind::Learner];
    kinds.extend((0..settings.actors as u32).map(Kind::Actor));
    if settings.evaluators == 1 {
        kinds.push(Kind::Eval);
    }
    let mut procs: Vec<Proc> = kinds
        .into_iter()
        .map(|kind| Proc {
            kind,
            child: None,
            restarts: 0,
            restart_at: None,
            last_exit: None,
            failed: false,
            progress: None,
            hangs: 0,
            down_since: None,
        })
        .collect();
    for proc in &mut procs {
        // A resumed run's learner loads its newest checkpoint.
        spawn(&run, proc, run.resumed && proc.kind == Kind::Learner)?;
    }
    let mut exporter = if settings.tensorboard || settings.wandb_project.is_some() {
        crate::exporter::MetricsExporter::start(&run.dir, settings.wandb_project.as_deref())
    } else {
        None
    };

    let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut last_progress = Instant::now();
    let mut last_metrics = Instant::now();
    let mut stop_reason: Option<String> = None;
    let mut failure = false;
    let mut last_steps = (Instant::now(), 0u64, 0u64);

    while stop_reason.is_none() {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => stop_reason = Some("SIGINT".into()),
            _ = sigterm.recv() => stop_reason = Some("SIGTERM".into()),
            _ = tick.tick() => {}
        }
        while let Ok(Some(sample)) = episodes.receive() {
            monitor.record(&sample)?;
        }
        while let Ok(Some(sample)) = stats.receive() {
            monitor.record_replay(*sample)?;
        }
        if last_metrics.elapsed() >= Duration::from_secs(1) {
            if let Some(updates) = learner_updates(&run.dir) {
                monitor.updates = updates;
            }
            if let Some(exporter) = exporter.as_mut() {
                exporter.poll();
            }
            last_metrics = Instant::now();
        }
        for proc in &mut procs {
            if let Some(at) = proc.restart_at {
                if Instant::now() >= at {
                    proc.restart_at = None;
                    let resume = proc.kind == Kind::Learner;
                    spawn(&run, proc, resume)?;
                    proc.progress = None;
                    let down = proc
                        .down_since
                        .take()
                        .map_or(0.0, |t| t.elapsed().as_secs_f64());
                    println!(
                        "mmrl: restarted {} (restart {}, {down:.1} s after it went down)",
                        proc.kind.name(),
                        proc.restarts
                    );
                }
                continue;
            }
            let Some(child) = proc.child.as_mut() else {
                continue;
            };
            if settings.hang_timeout_s > 0.0
                && let Some(pid) = child.id()
                && let Some(state) = hung(
                    pid,
                    &mut proc.progress,
                    Duration::from_secs_f64(settings.hang_timeout_s),
                )
            {
                eprintln!(
                    "mmrl: {} used no CPU time for {} s (process state {state}); killing it as hung",
                    proc.kind.name(),
                    settings.hang_timeout_s
                );
                signal(child, libc::SIGKILL);
                proc.hangs += 1;
                proc.progress = None;
            }
            let Some(status) = child.try_wait()? else {
                continue;
            };
            proc.child = None;
            proc.down_since = Some(Instant::now());
            proc.last_exit = Some(status.to_string());
            let name = proc.kind.name();
            match proc.kind {
                Kind::Learner if status.success() => {
                    stop_reason.get_or_insert_with(|| "the learner finished its updates".into());
                }
                Kind::Learner | Kind::Replay => {
                    let policy = if proc.kind == Kind::Learner {
                        settings.on_learner_crash
                    } else {
                        settings.on_replay_crash
                    };
                    eprintln!(
                        "mmrl: {name} exited ({status}); see {}",
                        run.dir.join("logs").join(format!("{name}.log")).display()
                    );
                    if policy == CrashPolicy::Restart && proc.restarts < settings.actor_max_restarts
                    {
                        proc.restarts += 1;
                        proc.restart_at = Some(
                            Instant::now() + Duration::from_secs_f64(settings.restart_backoff_s),
                        );
                    } else {
                        proc.failed = true;
                        failure = true;
                        stop_reason.get_or_insert_with(|| format!("{name} exited ({status})"));
                    }
                }
                Kind::Actor(_) | Kind::Eval => {
                    eprintln!(
                        "mmrl: {name} exited ({status}); see {}",
                        run.dir.join("logs").join(format!("{name}.log")).display()
                    );
                    if proc.restarts < settings.actor_max_restarts {
                        // Doubling, capped (a large `actor_max_restarts` must not overflow).
                        let backoff = (settings.restart_backoff_s
                            * 2f64.powi(proc.restarts.min(30) as i32))
                        .min(MAX_RESTART_BACKOFF_S.max(settings.restart_backoff_s));
                        proc.restarts += 1;
                        proc.restart_at = Some(Instant::now() + Duration::from_secs_f64(backoff));
                    } else {
                        proc.failed = true;
                        failure = true;
                        stop_reason
                            .get_or_insert_with(|| format!("{name} kept crashing ({status})"));
                    }
                }
            }
        }
        if monitor.env_steps() >= settings.max_env_steps {
            stop_reason
                .get_or_insert_with(|| format!("{} env steps reached", settings.max_env_steps));
        }
        if started.elapsed().as_secs_f64() >= settings.max_seconds {
            stop_reason
                .get_or_insert_with(|| format!("{} s wall time reached", settings.max_seconds));
        }
        if last_progress.elapsed().as_secs_f64() >= settings.progress_every_s {
            let (then, steps_then, updates_then) = last_steps;
            let dt = then.elapsed().as_secs_f64().max(1e-9);
            let steps = monitor.env_steps();
            let eval = monitor.eval_points.last().map_or("-".to_string(), |p| {
                format!(
                    "{:.1} (success {:.2}, v{})",
                    p.mean_return, p.success_rate, p.version
                )
            });
            let steps_per_s = (steps - steps_then.min(steps)) as f64 / dt;
            let budget = crate::progress::BudgetProgress::of(
                steps,
                settings.max_env_steps,
                started.elapsed(),
                settings.max_seconds,
                steps_per_s,
            );
            println!(
                "[{:>6.0}s] env steps {} ({:.0}/s) | updates {} ({:.1}/s) | episodes {} | eval return {} | replay size {} | {}",
                started.elapsed().as_secs_f64(),
                steps,
                steps_per_s,
                monitor.updates,
                (monitor.updates - updates_then.min(monitor.updates)) as f64 / dt,
                monitor.episodes,
                eval,
                monitor.replay.map_or(0, |s| s.size),
                budget.describe(),
            );
            last_steps = (Instant::now(), steps, monitor.updates);
            last_progress = Instant::now();
        }
    }
    let reason = stop_reason.unwrap_or_default();
    println!("mmrl: stopping: {reason}");

    // Shutdown: the control event and SIGTERM; processes flush checkpoints and exit.
    notifier
        .notify_with_custom_event_id(iceoryx2::prelude::EventId::new(control_event::SHUTDOWN))
        .ok();
    for proc in &mut procs {
        proc.restart_at = None;
        if let Some(child) = &proc.child {
            signal(child, libc::SIGTERM);
        }
    }
    let deadline = Instant::now() + Duration::from_secs_f64(settings.shutdown_grace_s);
    let mut killed = Vec::new();
    loop {
        let mut alive = 0;
        for proc in &mut procs {
            if let Some(child) = proc.child.as_mut() {
                match child.try_wait()? {
                    Some(status) => {
                        proc.last_exit = Some(status.to_string());
                        if !status.success() {
                            proc.failed = true;
                        }
                        proc.child = None;
                    }
                    None => alive += 1,
                }
            }
        }
        while let Ok(Some(sample)) = episodes.receive() {
            monitor.record(&sample)?;
        }
        while let Ok(Some(sample)) = stats.receive() {
            monitor.record_replay(*sample)?;
        }
        if alive == 0 {
            break;
        }
        if Instant::now() >= deadline {
            for proc in &mut procs {
                if let Some(child) = proc.child.as_mut() {
                    child.start_kill().ok();
                    child.wait().await.ok();
                    proc.last_exit = Some("killed after the grace period".into());
                    proc.failed = true;
                    killed.push(proc.kind.name());
                    proc.child = None;
                }
            }
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    if let Some(updates) = learner_updates(&run.dir) {
        monitor.updates = updates;
    }
    drop((
        episodes,
        stats,
        notifier,
        episodes_service,
        stats_service,
        control,
        ipc,
    ));
    mmrl_shared::ipc::remove_run_leftovers(&run.id)?;
    let leftovers = mmrl_shared::ipc::run_files(&run.id);

    // Every CSV row is written: the exporter's last pass, then the final plot.
    if let Some(exporter) = exporter {
        exporter.finish(Duration::from_secs(15));
    }
    crate::exporter::plot_learning_curve(&run.dir);

    let any_failed = failure || procs.iter().any(|p| p.failed);
    let mut summary = String::new();
    summary.push_str(&format!(
        "run {} — stopped: {reason}\nlearner device: {}\n\n",
        run.id, checked.learner_device
    ));
    summary.push_str("| process | restarts | killed as hung | last exit |\n|---|---:|---:|---|\n");
    for proc in &procs {
        summary.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            proc.kind.name(),
            proc.restarts,
            proc.hangs,
            proc.last_exit.as_deref().unwrap_or("-")
        ));
    }
    // The evaluator's round 0 is the uniform random policy; without an evaluator, the
    // training episodes played before the first weights arrived stand in.
    let random = match monitor.eval_points.iter().find(|p| p.version == 0) {
        Some(p) => format!(
            "{:.2} (success rate {:.2}, evaluator)",
            p.mean_return, p.success_rate
        ),
        None if !monitor.train_returns_random.is_empty() => format!(
            "{:.2} (training episodes before the first weights)",
            monitor.train_returns_random.iter().sum::<f64>()
                / monitor.train_returns_random.len() as f64
        ),
        None => "-".to_string(),
    };
    let final_eval = monitor
        .eval_points
        .iter()
        .rev()
        .find(|p| p.version > 0)
        .map_or("-".to_string(), |p| {
            format!(
                "{:.2} (success rate {:.2}, policy version {})",
                p.mean_return, p.success_rate, p.version
            )
        });
    summary.push_str(&format!(
        "\nenv steps {} | updates {} | episodes {} | wall {:.0} s\nfinal eval return {final_eval}\nrandom policy return {random}\n",
        monitor.env_steps(),
        monitor.updates,
        monitor.episodes,
        started.elapsed().as_secs_f64()
    ));
    print!("\n{summary}");
    std::fs::write(run.dir.join("summary.txt"), &summary)?;

    if !run.test_mode {
        return Ok(!any_failed);
    }
    let replay = monitor.replay.unwrap_or_default();
    let nonempty = |dir: &Path| {
        std::fs::read_dir(dir)
            .map(|mut d| d.next().is_some())
            .unwrap_or(false)
    };
    let metrics_rows =
        std::fs::read_to_string(run.dir.join("metrics.csv")).map_or(0, |t| t.lines().count());
    // A task without an image modality renders nothing, so it has no video to write.
    let has_image = mmrl_shared::spec_file::SpecFile::read(&run.spec_path())
        .map(|spec| spec.has_image())
        .unwrap_or(true);
    let video = run.dir.join("videos").join("eval.gif").is_file();
    let checks = [
        (
            "all processes started and stayed up (no restart)",
            procs.iter().all(|p| p.restarts == 0),
        ),
        (
            "steps stored in the replay",
            replay.inserts > 0 && replay.size > 0,
        ),
        (
            "batches sampled by the learner",
            replay.samples > 0 && monitor.updates > 0,
        ),
        ("learner metrics written", metrics_rows >= 2),
        (
            "weight versions reached the actors",
            monitor.max_train_version >= 1,
        ),
        (
            "random-policy baseline evaluated",
            monitor.eval_points.iter().any(|p| p.version == 0),
        ),
        (
            "evaluation of learned weights reported",
            monitor.eval_points.iter().any(|p| p.version > 0),
        ),
        (
            if has_image {
                "eval video written"
            } else {
                "no eval video (the task has no image)"
            },
            video == has_image,
        ),
        (
            "learning curve plotted",
            run.dir.join("plots").join("learning_curve.png").is_file(),
        ),
        (
            "live TensorBoard metrics written (tb/)",
            !settings.tensorboard || has_events(&run.dir.join("tb")),
        ),
        (
            "learner checkpoint written",
            nonempty(&run.dir.join("checkpoints")),
        ),
        (
            "replay checkpoint written",
            nonempty(&run.dir.join("replay")),
        ),
        (
            "clean shutdown (every process exited 0, none killed)",
            killed.is_empty() && !any_failed,
        ),
        ("no shared-memory files left", leftovers.is_empty()),
    ];
    println!();
    for (name, ok) in &checks {
        println!("{} {name}", if *ok { "PASS" } else { "FAIL" });
    }
    let passed = checks.iter().filter(|(_, ok)| *ok).count();
    println!("{passed} passed, {} failed", checks.len() - passed);
    Ok(checks.iter().all(|(_, ok)| *ok))
}
