//! The run's child processes: how each is started (its command line, its log file, and
//! dying with the launcher), watched (exit, hang) and stopped. What to do about an exit or
//! a hang is [`super::policy`]'s decision; this module carries it out and prints it.

use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tokio::process::{Child as Process, Command};

use super::Run;
use super::policy::{self, CpuProgress, Decision, Kind, Restarts};
use mmrl_shared::config::cluster::Role;

/// One child of the launcher and its history.
#[derive(Debug)]
pub struct Child {
    /// Which process it is.
    pub kind: Kind,
    process: Option<Process>,
    /// When the current process was started.
    started_at: Instant,
    /// Restarts so far, all and in a row.
    pub restarts: Restarts,
    restart_at: Option<Instant>,
    /// How it last exited (`exit status: 0`, `signal: 9 (SIGKILL)`, …).
    pub last_exit: Option<String>,
    /// It failed for good (its restarts ran out, its policy is `stop`, or it exited non-zero
    /// at shutdown).
    pub failed: bool,
    progress: Option<CpuProgress>,
    /// Times it was killed as hung.
    pub hangs: u32,
    /// When it was found gone, and the backoff chosen then (for the restart line).
    down: Option<(Instant, Duration)>,
}

/// Why the supervisor stops the run.
#[derive(Debug, Clone, PartialEq)]
pub struct Stop {
    /// What happened, for the console and the summary.
    pub reason: String,
    /// Whether it is a failure.
    pub failed: bool,
}

impl Stop {
    /// A stop that is no failure (a signal, a budget, the learner done).
    pub fn finished(reason: impl Into<String>) -> Stop {
        Stop {
            reason: reason.into(),
            failed: false,
        }
    }
}

/// Every child of a run.
#[derive(Debug)]
pub struct Children {
    /// In start order: replay, learner, actors, evaluator.
    pub all: Vec<Child>,
}

impl Children {
    /// Starts every process of `run` (a resumed run's learner loads its newest checkpoint).
    pub fn start(run: &Run) -> Result<Children> {
        let settings = &run.file.run;
        let first = run.file.cluster.own_first_actor();
        let actors = (first..first + settings.actors).map(|i| Kind::Actor(i as u32));
        let mut kinds = Vec::new();
        if run.role() != Role::Actors {
            kinds.extend([Kind::Replay, Kind::Learner]);
        }
        kinds.extend(actors);
        match run.role() {
            Role::Single => {}
            Role::Hub => kinds.push(Kind::HubBridge),
            Role::Actors => kinds.push(Kind::HostBridge),
        }
        if settings.evaluators == 1 && run.role() != Role::Actors {
            kinds.push(Kind::Eval);
        }
        let mut all = Vec::new();
        for kind in kinds {
            let mut child = Child {
                kind,
                process: None,
                started_at: Instant::now(),
                restarts: Restarts::default(),
                restart_at: None,
                last_exit: None,
                failed: false,
                progress: None,
                hangs: 0,
                down: None,
            };
            child.spawn(run, run.resumed && kind == Kind::Learner)?;
            all.push(child);
        }
        Ok(Children { all })
    }

    /// One look at every child: starts those whose backoff is over, kills the hung ones,
    /// and handles those that exited per [`policy::on_exit`]. Returns why the run must
    /// stop, if it must.
    pub fn poll(&mut self, run: &Run) -> Result<Option<Stop>> {
        let settings = &run.file.run;
        let mut stop = None;
        for child in &mut self.all {
            if let Some(at) = child.restart_at {
                if Instant::now() >= at {
                    child.restart_at = None;
                    // The learner resumes from its newest checkpoint.
                    child.spawn(run, child.kind == Kind::Learner)?;
                    child.progress = None;
                    let (down_s, backoff_s) = child.down.take().map_or((0.0, 0.0), |(t, b)| {
                        (t.elapsed().as_secs_f64(), b.as_secs_f64())
                    });
                    println!(
                        "mmrl: restarted {} (restart {}, {down_s:.1} s after it went down, backoff {backoff_s:.2} s)",
                        child.kind.name(),
                        child.restarts.total
                    );
                }
                continue;
            }
            let Some(process) = child.process.as_mut() else {
                continue;
            };
            if settings.hang_timeout_s > 0.0
                && let Some(pid) = process.id()
                && let Some((state, used_ns)) = cpu_time(pid)
                && let Some(state) = policy::hung(
                    &mut child.progress,
                    state,
                    used_ns,
                    Instant::now(),
                    Duration::from_secs_f64(settings.hang_timeout_s),
                )
            {
                eprintln!(
                    "mmrl: {} used no CPU time for {} s (process state {state}); killing it as hung",
                    child.kind.name(),
                    settings.hang_timeout_s
                );
                signal(process, libc::SIGKILL);
                child.hangs += 1;
                child.progress = None;
            }
            let Some(status) = process.try_wait()? else {
                continue;
            };
            child.process = None;
            child.last_exit = Some(status.to_string());
            let name = child.kind.name();
            child.restarts = child.restarts.after_run(child.started_at.elapsed());
            let decision = policy::on_exit(
                child.kind,
                status.success(),
                &status.to_string(),
                child.restarts,
                settings,
            );
            if !matches!(decision, Decision::Finish(_)) {
                eprintln!(
                    "mmrl: {name} exited ({status}); see {}",
                    log_path(&run.dir, child.kind).display()
                );
            }
            match decision {
                Decision::Finish(reason) => {
                    stop.get_or_insert(Stop::finished(reason));
                }
                Decision::Restart { after } => {
                    child.restarts = child.restarts.one_more();
                    child.restart_at = Some(Instant::now() + after);
                    child.down = Some((Instant::now(), after));
                }
                Decision::Fail(reason) => {
                    child.failed = true;
                    stop.get_or_insert(Stop {
                        reason,
                        failed: true,
                    });
                }
            }
        }
        Ok(stop)
    }

    /// SIGTERM to every child (the control event went out before), then waits up to
    /// `grace` for them to exit, calling `meanwhile` between looks; SIGKILLs what is left.
    /// Returns the names of the children killed after the grace period.
    pub async fn shutdown(
        &mut self,
        grace: Duration,
        mut meanwhile: impl FnMut() -> Result<()>,
    ) -> Result<Vec<String>> {
        for child in &mut self.all {
            child.restart_at = None;
            if let Some(process) = &child.process {
                signal(process, libc::SIGTERM);
            }
        }
        let deadline = Instant::now() + grace;
        let mut killed = Vec::new();
        loop {
            let mut alive = 0;
            for child in &mut self.all {
                if let Some(process) = child.process.as_mut() {
                    match process.try_wait()? {
                        Some(status) => {
                            child.last_exit = Some(status.to_string());
                            child.failed |= !status.success();
                            child.process = None;
                        }
                        None => alive += 1,
                    }
                }
            }
            meanwhile()?;
            if alive == 0 {
                break;
            }
            if Instant::now() >= deadline {
                for child in &mut self.all {
                    if let Some(mut process) = child.process.take() {
                        process.start_kill().ok();
                        process.wait().await.ok();
                        child.last_exit = Some("killed after the grace period".into());
                        child.failed = true;
                        killed.push(child.kind.name());
                    }
                }
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        Ok(killed)
    }
}

impl Child {
    fn spawn(&mut self, run: &Run, resume: bool) -> Result<()> {
        // Each launch of a run counts 1000 incarnations, each restart within it one more.
        let incarnation = run.launch.saturating_sub(1) * 1000 + u64::from(self.restarts.total);
        let process = command(run, self.kind, resume, incarnation)?
            .spawn()
            .with_context(|| format!("starting {}", self.kind.name()))?;
        self.process = Some(process);
        self.started_at = Instant::now();
        Ok(())
    }
}

/// A child's log file (`logs/<name>.log`; stdout and stderr, appended to across restarts).
pub fn log_path(run_dir: &Path, kind: Kind) -> std::path::PathBuf {
    run_dir.join("logs").join(format!("{}.log", kind.name()))
}

/// The command line of child `kind`.
fn command(run: &Run, kind: Kind, resume: bool, incarnation: u64) -> Result<Command> {
    let limits = run.limits();
    let config = run.dir.join("config.toml");
    let mut command = match kind {
        Kind::Replay => {
            let mut c = Command::new(&run.binaries.replay);
            c.arg("--run-id").arg(&run.id).arg("--spec");
            c.arg(run.spec_path())
                .arg("--config")
                .arg(&run.replay_config);
            c
        }
        Kind::Learner => {
            let mut c = Command::new(&run.binaries.learner);
            c.arg("--config").arg(&run.learner_config);
            c.arg("--run-dir")
                .arg(&run.dir)
                .arg("--run-id")
                .arg(&run.id);
            c.arg("--spec").arg(run.spec_path());
            if resume {
                c.arg("--resume");
            }
            c
        }
        Kind::Actor(_) | Kind::Eval => {
            let mut c = Command::new(&run.binaries.actor);
            c.arg("run").arg("--config").arg(&config);
            c.arg("--run-id").arg(&run.id);
            c.arg("--incarnation").arg(incarnation.to_string());
            if let Kind::Actor(index) = kind {
                c.arg("--index").arg(index.to_string());
            } else {
                c.arg("--eval").arg("--run-dir").arg(&run.dir);
                if run.resumed {
                    c.arg("--resumed");
                }
            }
            c
        }
        Kind::HubBridge | Kind::HostBridge => bridge_command(run, kind)?,
    };
    command.arg("--actors").arg(limits.actors.to_string());
    command
        .arg("--evaluators")
        .arg(limits.evaluators.to_string());
    let log_path = log_path(&run.dir, kind);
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
    // SAFETY: `dies_with_launcher` calls only async-signal-safe functions (prctl, getppid)
    // and allocates nothing between fork and exec.
    unsafe {
        command.pre_exec(dies_with_launcher(std::process::id()));
    }
    command.env(
        "RUST_LOG",
        std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()),
    );
    Ok(command)
}

/// The bridge's command line: `mmrl-bridge hub` listening on `cluster.listen`, or
/// `mmrl-bridge host` connecting to `cluster.connect`, over TLS when the cluster has its
/// files.
fn bridge_command(run: &Run, kind: Kind) -> Result<Command> {
    let cluster = &run.file.cluster;
    let mut c = Command::new(&run.binaries.bridge);
    c.arg(if kind == Kind::HubBridge {
        "hub"
    } else {
        "host"
    });
    c.arg("--run-id").arg(&run.id);
    c.arg("--link-name").arg(&cluster.name);
    c.arg("--spec").arg(run.spec_path());
    if kind == Kind::HubBridge {
        for endpoint in &cluster.listen {
            c.arg("--listen").arg(endpoint);
        }
        c.arg("--host-timeout-s")
            .arg(cluster.host_timeout_s.to_string());
        c.arg("--hosts-file").arg(run.hosts_path());
    } else {
        for endpoint in &cluster.connect {
            c.arg("--connect").arg(endpoint);
        }
        c.arg("--host").arg(host_name(&cluster.host)?);
        c.arg("--launched");
    }
    if let Some([ca, cert, key]) = cluster.tls().map_err(anyhow::Error::msg)? {
        c.arg("--tls-ca").arg(ca);
        c.arg("--tls-cert").arg(cert);
        c.arg("--tls-key").arg(key);
    }
    Ok(c)
}

/// An actor host's name on the link: `configured`, or the machine's host name made a valid
/// name (`[A-Za-z0-9_-]`).
fn host_name(configured: &str) -> Result<String> {
    if !configured.is_empty() {
        return Ok(configured.to_string());
    }
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .context("reading this machine's host name (or set cluster.host)")?;
    let name: String = name
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if name.is_empty() {
        anyhow::bail!("this machine has no host name: set cluster.host");
    }
    Ok(name)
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

fn signal(process: &Process, sig: libc::c_int) {
    if let Some(pid) = process.id() {
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(pid as libc::pid_t, sig);
        }
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_time_reads_this_process_and_grows_with_work() {
        let pid = std::process::id();
        let (state, before) = cpu_time(pid).expect("own /proc entry");
        // The state is the main thread's (the test runs on another): running or sleeping.
        assert!("RS".contains(state), "state {state}");
        let mut x = 0u64;
        for i in 0..20_000_000u64 {
            x = x.wrapping_mul(31).wrapping_add(i);
        }
        std::hint::black_box(x);
        let (_, after) = cpu_time(pid).expect("own /proc entry");
        assert!(after > before, "CPU time {before} -> {after} ns");
        assert_eq!(cpu_time(u32::MAX), None, "no such process");
    }
}
