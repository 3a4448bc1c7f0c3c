//! Faults injected for real into real runs: the real launcher (`mmrl`) starts the real
//! replay server, learner and actor with a tiny config (`deploy/configs/test.toml`, no
//! evaluator), and the tests send signals to its processes, tear and corrupt real
//! checkpoint files, fill a real (tmpfs) disk, kill the launcher itself and flood a real
//! replay server with real processes over shared memory. Each test checks what
//! `docs/reliability.md` promises: the run goes on, the restarted process takes up where
//! the promise says, nothing invalid is ever stored or sampled (`mmrl-replay --verify`
//! checks every stored window of the final checkpoint), and no shared-memory file is left.
//!
//! It uses the binaries of the workspace's test build, like `launcher.rs`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support;
use support::{
    assert_replay_consistent, binary, csv_column, last_csv_value, read_plain, strip_ansi,
    verify_replay, wait_for,
};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("repo root")
        .to_path_buf()
}

fn send_signal(pid: u32, signal: libc::c_int) {
    // SAFETY: kill(2) on a pid this test found as a child of its own launcher.
    let rc = unsafe { libc::kill(pid as libc::pid_t, signal) };
    assert_eq!(rc, 0, "kill({pid}, {signal}) failed");
}

/// Whether a process is gone (or a zombie nobody reaped).
fn gone(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            s.rsplit_once(')')
                .is_some_and(|(_, rest)| rest.trim_start().starts_with(['Z', 'X']))
        })
        .unwrap_or(true)
}

/// The pids of the processes whose parent is `parent` and whose command line holds every
/// word of `words`.
fn children_matching(parent: u32, words: &[&str]) -> Vec<u32> {
    let mut found = Vec::new();
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return found;
    };
    for entry in entries.flatten() {
        let Some(pid) = entry
            .file_name()
            .to_str()
            .and_then(|n| n.parse::<u32>().ok())
        else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        let ppid = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok());
        if ppid != Some(parent) {
            continue;
        }
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).to_string())
            .collect();
        if words
            .iter()
            .all(|w| args.iter().any(|a| a == w || a.ends_with(&format!("/{w}"))))
            && !gone(pid)
        {
            found.push(pid);
        }
    }
    found
}

/// One run of the real launcher with the test config and fault-friendly settings.
struct Launch {
    child: Child,
    run_id: String,
    root: PathBuf,
    dir: PathBuf,
}

/// A finished run's folder, removed when the test passes.
struct Finished {
    root: PathBuf,
}

impl Drop for Finished {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            std::fs::remove_dir_all(&self.root).ok();
        }
    }
}

/// The overrides every fault run uses: no evaluator, a long learner, short checkpoint
/// periods, quick restarts, both crash policies on restart, a 4 s hang deadline.
fn fault_settings(seconds: u32) -> Vec<String> {
    [
        "run.evaluators=0".to_string(),
        format!("run.max_seconds={seconds}"),
        "run.max_env_steps=100000000".into(),
        "run.restart_backoff_s=0.2".into(),
        "run.on_learner_crash=\"restart\"".into(),
        "run.on_replay_crash=\"restart\"".into(),
        "run.hang_timeout_s=4".into(),
        "run.shutdown_grace_s=20".into(),
        "replay.checkpoint.period_s=1.0".into(),
        "learner.run.max_updates=100000000".into(),
        "learner.run.checkpoint_every=20".into(),
        "learner.run.sample_timeout_ms=3000".into(),
    ]
    .to_vec()
}

impl Launch {
    fn unique(test: &str) -> (String, PathBuf) {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let run_id = format!("f-{test}-{}-{nanos}", std::process::id());
        let root = std::env::temp_dir().join(format!("mmrl-faults-{run_id}"));
        std::fs::create_dir_all(&root).expect("test folder");
        (run_id, root)
    }

    fn command(run_id: &str, root: &Path, extra: &[String]) -> Command {
        let mut command = Command::new(binary("mmrl"));
        command.arg(repo().join("deploy/configs/test.toml"));
        command
            .arg("--set")
            .arg(format!("run.dir={:?}", root.display().to_string()));
        command.arg("--set").arg(format!("run.id={run_id:?}"));
        for set in extra {
            command.arg("--set").arg(set);
        }
        command
    }

    fn start(test: &str, seconds: u32, extra: &[&str]) -> Launch {
        let (run_id, root) = Self::unique(test);
        let mut sets = fault_settings(seconds);
        sets.extend(extra.iter().map(|s| s.to_string()));
        let mut command = Self::command(&run_id, &root, &sets);
        Self::spawn(&mut command, run_id, root)
    }

    fn spawn(command: &mut Command, run_id: String, root: PathBuf) -> Launch {
        let out = std::fs::File::create(root.join("launcher.out")).expect("launcher.out");
        let err = std::fs::File::create(root.join("launcher.err")).expect("launcher.err");
        let child = command
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .expect("start mmrl");
        let dir = root.join(&run_id);
        Launch {
            child,
            run_id,
            root,
            dir,
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn stdout(&self) -> String {
        read_plain(&self.root.join("launcher.out"))
    }

    fn stderr(&self) -> String {
        read_plain(&self.root.join("launcher.err"))
    }

    fn log(&self, process: &str) -> String {
        read_plain(&self.dir.join("logs").join(format!("{process}.log")))
    }

    fn updates(&self) -> f64 {
        last_csv_value(&self.dir.join("metrics.csv"), "train/update").unwrap_or(0.0)
    }

    /// The one live child of the launcher whose command line holds `words`.
    fn process(&self, words: &[&str]) -> u32 {
        let mut pids = Vec::new();
        wait_for(
            &format!("a process {words:?}"),
            Duration::from_secs(60),
            || {
                pids = children_matching(self.pid(), words);
                pids.len() == 1
            },
        );
        pids[0]
    }

    fn actor(&self) -> u32 {
        self.process(&["mmrl-actor", "--index"])
    }

    fn learner(&self) -> u32 {
        self.process(&["mmrl-learner"])
    }

    fn replay(&self) -> u32 {
        self.process(&["mmrl-replay"])
    }

    /// Waits until the learner has done `updates` updates (the whole pipeline is up).
    fn wait_updates(&self, updates: f64, timeout: Duration) {
        wait_for(
            &format!("{updates} learner updates\n{}", self.stdout()),
            timeout,
            || self.updates() >= updates,
        );
    }

    /// Stops the run as a user would (SIGTERM to the launcher: a clean shutdown), then
    /// [`Launch::finish`].
    fn stop(self) -> (String, PathBuf, Finished) {
        send_signal(self.pid(), libc::SIGTERM);
        self.finish()
    }

    /// Waits for the launcher to end its run; returns its stdout and the run directory
    /// (kept until the returned guard goes) after checking that it exited 0 and left no
    /// shared-memory file of the run.
    fn finish(mut self) -> (String, PathBuf, Finished) {
        let deadline = Instant::now() + Duration::from_secs(120);
        let status = loop {
            if let Some(status) = self.child.try_wait().expect("wait mmrl") {
                break status;
            }
            assert!(
                Instant::now() < deadline,
                "the run did not end\n{}",
                self.stdout()
            );
            std::thread::sleep(Duration::from_millis(200));
        };
        let stdout = self.stdout();
        assert!(
            status.success(),
            "mmrl failed ({status})\n{stdout}\n{}",
            self.stderr()
        );
        let left = mmrl_shared::ipc::run_files(&self.run_id);
        assert!(
            left.is_empty(),
            "shared-memory files of the run left: {left:?}"
        );
        let root = std::mem::take(&mut self.root);
        (stdout, self.dir.clone(), Finished { root })
    }
}

impl Drop for Launch {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            // A failed test: stop the run (its processes follow the launcher by their
            // parent-death signal) and clean up.
            let _ = self.child.kill();
            let _ = self.child.wait();
            std::thread::sleep(Duration::from_secs(1));
            mmrl_shared::ipc::remove_run_leftovers(&self.run_id).ok();
        }
        if !std::thread::panicking() && !self.root.as_os_str().is_empty() {
            std::fs::remove_dir_all(&self.root).ok();
        }
    }
}

/// The row of the summary table of `process`: (restarts, killed as hung).
fn summary_row(stdout: &str, process: &str) -> (u32, u32) {
    let row = stdout
        .lines()
        .find(|l| l.starts_with(&format!("| {process} |")))
        .unwrap_or_else(|| panic!("no summary row for {process}\n{stdout}"));
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    (
        cells[2].parse().expect("restarts"),
        cells[3].parse().expect("hangs"),
    )
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for entry in std::fs::read_dir(from).expect("read_dir").flatten() {
        std::fs::copy(entry.path(), to.join(entry.file_name())).expect("copy");
    }
}

/// Runs `mmrl-replay --verify` on a finished run's replay checkpoints; returns its output.

#[test]
fn a_killed_actor_is_restarted_its_episode_truncated_and_nothing_partial_stored() {
    // The learner publishes once, at its start (version 1): the restarted actor can only
    // get weights from the service's history, which the learner hands to new subscribers
    // after every update.
    let run = Launch::start("actor-kill", 150, &["learner.run.publish_every=100000000"]);
    run.wait_updates(20.0, Duration::from_secs(180));
    let loads = |log: &str| log.matches("loaded policy weights version=1").count();
    wait_for("the first actor's weights", Duration::from_secs(60), || {
        loads(&run.log("actor-0")) == 1
    });
    let actor = run.actor();
    send_signal(actor, libc::SIGKILL);
    wait_for("the actor restart", Duration::from_secs(60), || {
        run.stdout().contains("restarted actor-0")
    });
    // The replay closes the dead actor's open episode as truncated: by its liveness check
    // (every second), or by the restarted actor's first step when the new `actor-0` node is
    // up before that check runs. Either way it says so in its log.
    wait_for("the truncated episode", Duration::from_secs(60), || {
        let log = run.log("replay");
        log.contains("actor is gone; its open episodes end as truncated")
            || log.contains("the open episode ends as truncated")
    });
    let new_actor = run.actor();
    assert_ne!(new_actor, actor);
    wait_for(
        "the restarted actor's weights (no new publish)",
        Duration::from_secs(60),
        || loads(&run.log("actor-0")) == 2,
    );
    assert!(
        run.log("actor-0").contains("actor/first_step"),
        "the start is logged"
    );
    let updates_then = run.updates();
    wait_for("updates after the restart", Duration::from_secs(90), || {
        run.updates() > updates_then + 20.0
    });
    let (stdout, dir, _finished) = run.stop();
    assert_eq!(summary_row(&stdout, "actor-0").0, 1, "{stdout}");
    assert_eq!(summary_row(&stdout, "learner").0, 0, "{stdout}");
    assert_eq!(summary_row(&stdout, "replay").0, 0, "{stdout}");
    // Nothing malformed arrived and every stored window is valid.
    assert_eq!(
        last_csv_value(&dir.join("metrics.csv"), "replay/rejected"),
        Some(0.0)
    );
    assert_replay_consistent(&dir);
}

#[test]
fn a_stopped_actor_is_found_hung_by_the_deadline_killed_and_restarted() {
    let run = Launch::start("actor-stop", 150, &[]);
    run.wait_updates(20.0, Duration::from_secs(180));
    let actor = run.actor();
    let stopped = Instant::now();
    send_signal(actor, libc::SIGSTOP);
    wait_for("the hang verdict", Duration::from_secs(60), || {
        run.stderr().contains("actor-0 used no CPU time")
    });
    let detected = stopped.elapsed();
    assert!(
        detected >= Duration::from_secs(4),
        "killed before the deadline ({detected:?})"
    );
    wait_for("the stopped actor gone", Duration::from_secs(10), || {
        gone(actor)
    });
    wait_for("the actor restart", Duration::from_secs(60), || {
        run.stdout().contains("restarted actor-0")
    });
    assert_ne!(run.actor(), actor);
    let updates_then = run.updates();
    wait_for("updates after the restart", Duration::from_secs(90), || {
        run.updates() > updates_then + 20.0
    });
    let (stdout, dir, _finished) = run.stop();
    assert_eq!(summary_row(&stdout, "actor-0"), (1, 1), "{stdout}");
    assert_eq!(summary_row(&stdout, "learner"), (0, 0), "{stdout}");
    assert_replay_consistent(&dir);
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_with_versions_increasing() {
    let run = Launch::start("learner-kill", 150, &[]);
    run.wait_updates(70.0, Duration::from_secs(180));
    let learner = run.learner();
    let before = run.updates();
    send_signal(learner, libc::SIGKILL);
    wait_for("the learner restart", Duration::from_secs(60), || {
        run.stdout().contains("restarted learner")
    });
    wait_for("the resume", Duration::from_secs(90), || {
        run.log("learner").contains("resumed")
    });
    let log = run.log("learner");
    let resumed_line = log
        .lines()
        .find(|l| l.contains("resumed"))
        .unwrap_or_default()
        .to_string();
    let resumed_at: u64 = resumed_line
        .split("updates=")
        .nth(1)
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no update count in {resumed_line:?}"));
    assert!(
        resumed_at >= 20 && resumed_at as f64 <= before + 20.0,
        "resumed at {resumed_at}, killed near {before}"
    );
    assert_eq!(
        resumed_at % 20,
        0,
        "not a checkpoint boundary: {resumed_at}"
    );
    wait_for("updates past the kill", Duration::from_secs(90), || {
        run.updates() > before + 20.0
    });
    let (stdout, dir, _finished) = run.stop();
    assert_eq!(summary_row(&stdout, "learner").0, 1, "{stdout}");
    assert_eq!(
        summary_row(&stdout, "replay").0,
        0,
        "the replay server kept serving\n{stdout}"
    );
    assert_eq!(summary_row(&stdout, "actor-0").0, 0, "{stdout}");
    // The actors' weight versions never went back, and went past the one before the kill.
    let versions = csv_column(&dir.join("episodes.csv"), "policy_version");
    assert!(
        versions.windows(2).all(|w| w[1] >= w[0]),
        "versions went back: {versions:?}"
    );
    let published = csv_column(&dir.join("metrics.csv"), "train/policy_version");
    let max_before = before / 10.0 + 1.0;
    assert!(
        published.iter().copied().fold(0.0, f64::max) > max_before,
        "{published:?}"
    );
    assert_replay_consistent(&dir);
}

#[test]
fn a_killed_replay_server_restores_its_checkpoint_and_everyone_reconnects() {
    let run = Launch::start("replay-kill", 150, &[]);
    run.wait_updates(40.0, Duration::from_secs(180));
    wait_for("two replay checkpoints", Duration::from_secs(60), || {
        run.log("replay")
            .matches("replay checkpoint written")
            .count()
            >= 2
    });
    let replay = run.replay();
    let updates_before = run.updates();
    send_signal(replay, libc::SIGKILL);
    wait_for("the replay restart", Duration::from_secs(60), || {
        run.stdout().contains("restarted replay")
    });
    wait_for("the restore", Duration::from_secs(90), || {
        run.log("replay").contains("restored replay checkpoint")
    });
    // The steps stored after that checkpoint (if any arrived before the kill) come back
    // from the insert journal, read after it.
    wait_for("the journal's replay", Duration::from_secs(30), || {
        run.log("replay").contains("replayed the replay journal")
    });
    // Actors and learner reconnect by themselves: new steps are stored and batches served.
    let after_restore = |log: &str| {
        log.split("restored replay checkpoint")
            .nth(1)
            .unwrap_or("")
            .to_string()
    };
    wait_for(
        "inserts and samples after the restore",
        Duration::from_secs(120),
        || {
            let tail = after_restore(&run.log("replay"));
            tail.lines()
                .filter(|l| l.contains("replay stats"))
                .any(|l| {
                    let value = |key: &str| {
                        l.split(&format!("{key}="))
                            .nth(1)
                            .and_then(|v| v.split_whitespace().next())
                            .and_then(|v| v.parse::<f64>().ok())
                            .unwrap_or(0.0)
                    };
                    value("inserts_per_s") > 0.0 && value("samples_per_s") > 0.0
                })
        },
    );
    wait_for(
        "learner updates after the restart",
        Duration::from_secs(90),
        || run.updates() > updates_before + 20.0,
    );
    let (stdout, dir, _finished) = run.stop();
    assert_eq!(summary_row(&stdout, "replay").0, 1, "{stdout}");
    assert_eq!(
        summary_row(&stdout, "learner").0,
        0,
        "the learner reconnected without a restart\n{stdout}"
    );
    assert_eq!(
        summary_row(&stdout, "actor-0").0,
        0,
        "the actor reconnected without a restart\n{stdout}"
    );
    assert_replay_consistent(&dir);
}

#[test]
fn torn_and_corrupted_checkpoints_are_refused_and_the_previous_ones_used() {
    let run = Launch::start("corrupt", 150, &[]);
    run.wait_updates(45.0, Duration::from_secs(180));
    wait_for("three replay checkpoints", Duration::from_secs(60), || {
        run.log("replay")
            .matches("replay checkpoint written")
            .count()
            >= 3
    });
    let (_, dir, _finished) = run.stop();
    // Replay: the newest file truncated, then (a fresh copy) with bytes flipped.
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir.join("replay"))
        .expect("replay folder")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "ckpt"))
        .collect();
    files.sort();
    assert!(files.len() >= 2, "{files:?}");
    let newest = files.last().expect("newest").clone();
    let seq = |p: &Path| {
        p.file_stem()
            .and_then(|s| s.to_str())
            .and_then(|s| s.strip_prefix("ckpt-")?.parse::<u64>().ok())
    };
    let (newest_seq, previous_seq) = (
        seq(&newest).expect("seq"),
        seq(&files[files.len() - 2]).expect("seq"),
    );
    let good = std::fs::read(&newest).expect("read");
    let (ok, text) = verify_replay(&dir);
    assert!(
        ok && text.contains(&format!("checkpoint {newest_seq} ")),
        "{text}"
    );
    std::fs::write(&newest, &good[..good.len() - 100]).expect("truncate");
    let (ok, text) = verify_replay(&dir);
    assert!(
        ok && text.contains(&format!("checkpoint {previous_seq} "))
            && text.contains("skipping torn replay checkpoint"),
        "{text}"
    );
    let mut flipped = good.clone();
    let at = flipped.len() / 2;
    flipped[at] ^= 0x5a;
    std::fs::write(&newest, &flipped).expect("flip");
    let (ok, text) = verify_replay(&dir);
    assert!(
        ok && text.contains(&format!("checkpoint {previous_seq} ")) && text.contains("checksum"),
        "{text}"
    );
    assert!(text.contains(" 0 problems"), "{text}");

    // Learner: the latest checkpoint with bytes flipped, then truncated; it resumes from
    // the previous one and says why.
    let latest = dir.join("checkpoints").join("latest");
    let previous = dir.join("checkpoints").join("latest.previous");
    let previous_updates =
        std::fs::read_to_string(previous.join("state.json")).expect("previous state");
    let previous_updates: u64 = previous_updates
        .split("\"updates\":")
        .nth(1)
        .and_then(|v| v.split(',').next())
        .and_then(|v| v.trim().parse().ok())
        .expect("updates in state.json");
    let tensors = latest.join("agent.safetensors");
    let good = std::fs::read(&tensors).expect("read");
    for (what, bytes) in [
        ("checksum", {
            let mut b = good.clone();
            let at = b.len() - 10;
            b[at] ^= 0x01;
            b
        }),
        ("torn", good[..good.len() / 2].to_vec()),
    ] {
        std::fs::write(&tensors, &bytes).expect("corrupt");
        let out = Command::new(binary("mmrl-learner"))
            .arg("--config")
            .arg(dir.join("learner.toml"))
            .arg("--run-dir")
            .arg(&dir)
            .args(["--run-id", &format!("{}-resume", std::process::id())])
            .arg("--spec")
            .arg(dir.join("spec.toml"))
            .args(["--resume", "--max-updates", "1", "--actors", "1"])
            .env("NO_COLOR", "1")
            .output()
            .expect("mmrl-learner --resume");
        let log = strip_ansi(&format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ));
        assert!(out.status.success(), "{log}");
        assert!(
            log.contains("learner/checkpoint_refused")
                && log.contains("agent.safetensors")
                && log.contains(what),
            "{log}"
        );
        assert!(
            log.contains(&format!("updates={previous_updates}")) && log.contains("latest.previous"),
            "{log}"
        );
        mmrl_shared::ipc::remove_run_leftovers(&format!("{}-resume", std::process::id())).ok();
        // The resume wrote a good checkpoint (the refused one became `previous`): make it
        // the previous one again, and the next corruption goes into `latest`.
        std::fs::remove_dir_all(&previous).expect("remove refused");
        copy_dir(&latest, &previous);
    }
}

#[test]
fn a_full_disk_while_checkpointing_is_reported_the_run_goes_on_and_the_last_good_checkpoints_stay()
{
    // Both checkpoint folders on their own small tmpfs, in a private mount namespace of
    // the run (`unshare --mount`: the mounts vanish with its last process). The replay's
    // 4 MiB fill within seconds (its first checkpoint, of the steps of the first second,
    // must fit: 1 MiB was too small once the learner's prefetching let the actors insert
    // more in that second); the learner's hold two of its 1.5 MB checkpoints (latest and
    // previous) but not a third.
    let (run_id, root) = Launch::unique("disk-full");
    let dir = root.join(&run_id);
    for sub in ["replay", "checkpoints"] {
        std::fs::create_dir_all(dir.join(sub)).expect("mkdir");
    }
    let script = r#"set -e
mount -t tmpfs -o size=4m mmrl-test-full "$RUN/replay"
mount -t tmpfs -o size=3800k mmrl-test-full "$RUN/checkpoints"
set +e
"$@"
rc=$?
cp -r "$RUN/replay" "$RUN/../replay-copy"
mkdir -p "$RUN/../learner-copy"
cp -r "$RUN/checkpoints" "$RUN/../learner-copy/checkpoints"
df -k "$RUN/replay" "$RUN/checkpoints"
exit $rc"#;
    let sets = fault_settings(600);
    let launcher = Launch::command(&run_id, &root, &sets);
    let mut command = Command::new("unshare");
    command.args([
        "--mount",
        "--propagation",
        "private",
        "sh",
        "-c",
        script,
        "sh",
    ]);
    command
        .arg(launcher.get_program())
        .args(launcher.get_args())
        .env("RUN", &dir);
    let mut run = Launch::spawn(&mut command, run_id.clone(), root.clone());
    // Both disks fill; the run goes on training for two more metric windows; then it is
    // stopped like any run (SIGTERM to the launcher, a child of the namespace's shell).
    wait_for(
        &format!(
            "both checkpoint failures and training after them\n{}",
            run.stderr()
        ),
        Duration::from_secs(240),
        || {
            let learner_log = run.log("learner");
            let after = learner_log
                .split("learner/checkpoint_failed")
                .nth(1)
                .unwrap_or("");
            run.log("replay").contains("replay checkpoint failed")
                && after.matches("metrics window").count() >= 2
        },
    );
    let launcher_pid = children_matching(run.pid(), &["mmrl"]);
    assert_eq!(
        launcher_pid.len(),
        1,
        "the launcher inside the namespace: {launcher_pid:?}"
    );
    send_signal(launcher_pid[0], libc::SIGTERM);
    let status = run.child.wait().expect("wait");
    let (stdout, stderr) = (run.stdout(), run.stderr());
    assert!(
        !stderr.contains("mount:") && !stderr.contains("unshare:"),
        "cannot mount a tmpfs here (needs root / CAP_SYS_ADMIN):\n{stderr}"
    );
    let (replay_log, learner_log) = (run.log("replay"), run.log("learner"));
    // Reported, with the cause.
    assert!(
        replay_log.contains("replay checkpoint failed")
            && replay_log.contains("No space left on device"),
        "{replay_log}"
    );
    assert!(
        learner_log.contains("learner/checkpoint_failed")
            && learner_log.contains("No space left on device"),
        "{learner_log}"
    );
    // The run went on with no restart; only the learner's final checkpoint, which could
    // not be written either, makes the run end as failed.
    assert!(stdout.contains("stopping: SIGTERM"), "{stdout}");
    for process in ["replay", "learner", "actor-0"] {
        assert_eq!(summary_row(&stdout, process).0, 0, "{stdout}");
    }
    assert!(
        stdout.contains("| replay | 0 | 0 | exit status: 0 |"),
        "{stdout}"
    );
    assert!(
        !status.success() && stdout.contains("| learner | 0 | 0 | exit status: 1 |"),
        "{status}\n{stdout}"
    );
    // The checkpoints left on the full disks are valid: the replay restores and checks.
    let replay_toml = std::fs::read_to_string(dir.join("replay.toml")).expect("replay.toml");
    let copy = root.join("replay-copy");
    let moved = replay_toml.replace(
        &dir.join("replay").display().to_string(),
        &copy.display().to_string(),
    );
    assert_ne!(moved, replay_toml);
    std::fs::write(dir.join("replay.toml"), moved).expect("write");
    let report = assert_replay_consistent(&dir);
    assert!(
        report.contains("replay consistency of checkpoint"),
        "{report}"
    );
    // The learner resumes from the copy of its full disk without refusing anything.
    let out = Command::new(binary("mmrl-learner"))
        .arg("--config")
        .arg(dir.join("learner.toml"))
        .arg("--run-dir")
        .arg(root.join("learner-copy"))
        .args(["--run-id", &format!("{run_id}-r"), "--spec"])
        .arg(dir.join("spec.toml"))
        .args(["--resume", "--max-updates", "1", "--actors", "1"])
        .env("NO_COLOR", "1")
        .output()
        .expect("mmrl-learner --resume");
    let log = strip_ansi(&format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    ));
    mmrl_shared::ipc::remove_run_leftovers(&format!("{run_id}-r")).ok();
    assert!(
        out.status.success() && log.contains("resumed") && !log.contains("checkpoint_refused"),
        "{log}"
    );
    assert!(mmrl_shared::ipc::run_files(&run_id).is_empty());
}

#[test]
fn a_killed_launcher_takes_its_processes_along_and_the_next_start_removes_the_leftovers() {
    let first = Launch::start("launcher-kill", 60, &[]);
    first.wait_updates(10.0, Duration::from_secs(180));
    let pids = [first.actor(), first.learner(), first.replay()];
    let mut first = first;
    send_signal(first.pid(), libc::SIGKILL);
    first.child.wait().expect("reap the launcher");
    // Its processes get SIGTERM from the kernel (parent-death signal) and exit.
    wait_for("the run's processes gone", Duration::from_secs(60), || {
        pids.iter().all(|&pid| gone(pid))
    });
    let left = mmrl_shared::ipc::run_files(&first.run_id);
    assert!(
        !left.is_empty(),
        "the killed launcher left nothing to clean (the test injects no fault)"
    );
    // Leftovers younger than 5 s may be a run that is starting: wait that out.
    std::thread::sleep(Duration::from_secs(6));
    let second = Launch::start("after-kill", 150, &[]);
    second.wait_updates(5.0, Duration::from_secs(180));
    let (stdout, _, _finished) = second.stop();
    // This start, or that of a run of another test beside it, removed them.
    println!(
        "{}",
        stdout
            .lines()
            .find(|l| l.contains("dead earlier run"))
            .unwrap_or("(removed by another run's start)")
    );
    let left = mmrl_shared::ipc::run_files(&first.run_id);
    assert!(
        left.is_empty(),
        "leftovers of the killed run remain: {left:?}"
    );
}

/// Peak resident memory of a process in bytes (`VmHWM`).
fn peak_rss(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

#[test]
fn the_replay_byte_budget_holds_under_a_flood_of_inserts() {
    const BUDGET: u64 = 24 << 20;
    let (run_id, root) = Launch::unique("flood");
    let spec = mmrl_tests::real_size_spec(42).expect("spec");
    let spec_path = root.join("spec.toml");
    mmrl_shared::spec_file::SpecFile::write(&spec, 1, &spec_path).expect("spec file");
    let config = root.join("replay.toml");
    std::fs::write(
        &config,
        format!(
            "capacity = 1000000\nbyte_budget = {BUDGET}\nn_step = 3\nworkers = 1\nstats_period_s = 0.5\n\
             [rate_limiter]\nmin_size_to_sample = 64\n"
        ),
    )
    .expect("config");
    let log = std::fs::File::create(root.join("replay.log")).expect("log");
    let mut replay = Command::new(binary("mmrl-replay"))
        .args(["--run-id", &run_id, "--actors", "2"])
        .arg("--spec")
        .arg(&spec_path)
        .arg("--config")
        .arg(&config)
        .env("NO_COLOR", "1")
        .stdout(log.try_clone().expect("log"))
        .stderr(log)
        .spawn()
        .expect("start mmrl-replay");
    let log_text = || read_plain(&root.join("replay.log"));
    wait_for("the replay server", Duration::from_secs(90), || {
        log_text().contains("replay server serving")
    });
    let ready_rss = peak_rss(replay.id());
    // Two publishers, 12 000 steps of 21 KB each: 500 MB through a 24 MiB table. They join
    // as `actor-<index>`, the names the replay's liveness check looks for: under load the
    // flood outlasts its first look, which would otherwise close their episodes and drop
    // the rest of their steps as stale.
    let peers: Vec<Child> = (0..2)
        .map(|actor| {
            Command::new(env!("CARGO_BIN_EXE_ipc-peer"))
                .args([
                    "publish",
                    "--run",
                    &run_id,
                    "--actor",
                    &actor.to_string(),
                    "--node",
                    &format!("actor-{actor}"),
                    "--count",
                    "12000",
                ])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .expect("ipc-peer")
        })
        .collect();
    for mut peer in peers {
        assert!(peer.wait().expect("peer").success(), "a publisher failed");
    }
    std::thread::sleep(Duration::from_millis(1200));
    let peak = peak_rss(replay.id());
    send_signal(replay.id(), libc::SIGTERM);
    assert!(replay.wait().expect("replay").success(), "{}", log_text());
    let text = log_text();
    let last_stats = text
        .lines()
        .rev()
        .find(|l| l.contains("replay stats"))
        .expect("stats")
        .to_string();
    let value = |key: &str| -> f64 {
        last_stats
            .split(&format!("{key}="))
            .nth(1)
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or(-1.0)
    };
    let capacity_line = text
        .lines()
        .find(|l| l.contains("replay table ready"))
        .expect("ready line")
        .to_string();
    let capacity: f64 = capacity_line
        .split("capacity=")
        .nth(1)
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("capacity");
    println!(
        "budget {BUDGET} B, capacity {capacity} steps, {last_stats}, peak RSS {peak} B (at ready {ready_rss} B)"
    );
    // The budget capped the table, the flood went through it (eviction), and the table's
    // bytes and the process's peak memory stayed within the budget plus fixed overhead
    // (binary, libraries, the publishers' shared-memory queues).
    assert!(
        capacity * 21_000.0 < BUDGET as f64 && capacity < 1_000_000.0,
        "{capacity_line}"
    );
    assert!(
        text.contains("the byte budget caps the replay capacity"),
        "{text}"
    );
    assert_eq!(value("size"), capacity, "{last_stats}");
    assert!(
        value("inserts") > 4.0 * capacity,
        "the flood did not go through the table: {last_stats}"
    );
    assert!(value("mb") * 1e6 <= BUDGET as f64, "{last_stats}");
    assert!(
        peak < ready_rss + BUDGET + (16 << 20),
        "peak RSS {peak} B, {ready_rss} B at ready, budget {BUDGET} B"
    );
    assert!(mmrl_shared::ipc::remove_run_leftovers(&run_id).is_ok());
    std::fs::remove_dir_all(&root).ok();
}

/// The agent steps an actor's log says it made when it stopped.
fn actor_steps(run_log: &str) -> u64 {
    run_log
        .lines()
        .rev()
        .find_map(|l| {
            l.split("stopped after ")
                .nth(1)?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no final step count in\n{run_log}"))
}

#[test]
fn two_actors_held_back_by_the_rate_limiter_get_equal_shares() {
    // The limiter admits about one step per batch of 32 samples, far fewer than two free
    // actors make: both sit in backpressure, and the replay's intake must take from both
    // (iceoryx2's receive alone always favours the first publisher: the soak once saw
    // 196 episodes of actor-0 against 18 of actor-1).
    let run = Launch::start(
        "fair",
        150,
        &[
            "run.actors=2",
            "replay.rate_limiter.samples_per_insert=32.0",
            "replay.rate_limiter.error_buffer=64.0",
        ],
    );
    run.wait_updates(300.0, Duration::from_secs(180));
    let waits = last_csv_value(&run.dir.join("progress.csv"), "replay/insert_waits").unwrap_or(0.0);
    let (stdout, dir, _finished) = run.stop();
    assert!(
        waits > 0.0,
        "the limiter never held the actors back\n{stdout}"
    );
    let logs = dir.join("logs");
    let steps = [0, 1].map(|i| actor_steps(&read_plain(&logs.join(format!("actor-{i}.log")))));
    let (low, high) = (steps[0].min(steps[1]) as f64, steps[0].max(steps[1]) as f64);
    eprintln!("agent steps per actor: {steps:?}, insert waits {waits}");
    assert!(high >= 100.0, "too few steps to compare: {steps:?}");
    assert!(
        low >= 0.7 * high,
        "one actor starved: agent steps {steps:?}"
    );
    assert_replay_consistent(&dir);
}

#[test]
fn a_killed_launcher_s_run_resumes_where_it_stopped() {
    // The first launch is killed (SIGKILL) mid-run, after learned weights were evaluated;
    // its processes exit on the parent-death signal, the replay and the learner writing
    // their final checkpoints.
    let mut first = Launch::start(
        "resume",
        400,
        &["run.evaluators=1", "eval.every_versions=2"],
    );
    first.wait_updates(60.0, Duration::from_secs(180));
    let (dir, eval_csv) = (first.dir.clone(), first.dir.join("eval.csv"));
    wait_for(
        "an evaluation of learned weights",
        Duration::from_secs(180),
        || {
            csv_column(&eval_csv, "eval/policy_version")
                .iter()
                .any(|&v| v > 0.0)
        },
    );
    let pids = [first.actor(), first.learner(), first.replay()];
    send_signal(first.pid(), libc::SIGKILL);
    first.child.wait().expect("reap the launcher");
    wait_for(
        "the first launch's processes gone",
        Duration::from_secs(60),
        || pids.iter().all(|&pid| gone(pid)),
    );
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();
    let before: Vec<String> = ["eval.csv", "episodes.csv", "progress.csv", "metrics.csv"]
        .iter()
        .map(|f| read(f))
        .collect();
    let steps_before =
        last_csv_value(&dir.join("progress.csv"), "agent_step").expect("progress rows");
    let wall_before =
        last_csv_value(&dir.join("progress.csv"), "perf/wall_s").expect("progress rows");
    let updates_before =
        last_csv_value(&dir.join("metrics.csv"), "train/update").expect("metrics rows");
    let versions_before = csv_column(&eval_csv, "eval/policy_version");
    let (run_id, root) = (first.run_id.clone(), std::mem::take(&mut first.root));
    drop(first);

    // The second launch: --resume, for 200 more updates.
    let target = updates_before as u64 + 200;
    let mut command = Command::new(binary("mmrl"));
    command
        .arg("--resume")
        .arg(&dir)
        .arg("--set")
        .arg(format!("learner.run.max_updates={target}"));
    let second = Launch::spawn(&mut command, run_id, root);
    let (stdout, _, _finished) = second.finish();
    assert!(stdout.contains("mmrl: resuming (launch 2)"), "{stdout}");

    // Nothing already written is rewritten: every CSV starts with the first launch's rows.
    for (name, old) in ["eval.csv", "episodes.csv", "progress.csv", "metrics.csv"]
        .iter()
        .zip(&before)
    {
        let now = read(name);
        let whole = &old[..old.rfind('\n').map_or(0, |at| at + 1)];
        assert!(
            now.starts_with(whole) && now.len() > whole.len(),
            "{name} was not appended to:\n{now}"
        );
        let header = now.lines().next().unwrap_or_default();
        assert_eq!(
            now.lines().filter(|l| *l == header).count(),
            1,
            "{name} got a second header"
        );
    }
    // The counters go on: env steps from where the replay's checkpoint stood, the wall
    // time, the updates, the evaluated versions; no second random-policy round.
    let steps = csv_column(&dir.join("progress.csv"), "agent_step");
    let walls = csv_column(&dir.join("progress.csv"), "perf/wall_s");
    let first_new = before[2].lines().count() - 1;
    assert!(
        steps[first_new..].iter().all(|&s| s >= steps_before),
        "env steps restarted: {:?} after {steps_before}",
        &steps[first_new..]
    );
    assert!(
        walls[first_new] >= wall_before,
        "wall time restarted: {} after {wall_before}",
        walls[first_new]
    );
    let replay_log = read_plain(&dir.join("logs").join("replay.log"));
    let restored = replay_log
        .lines()
        .rev()
        .find(|l| l.contains("replay table ready"))
        .expect("replay log");
    let cut: f64 = restored
        .split_whitespace()
        .find_map(|w| w.strip_prefix("restored_cut=")?.parse().ok())
        .unwrap_or_else(|| panic!("the replay did not restore: {restored}"));
    assert!(
        cut >= steps_before,
        "the replay restored {cut} steps, {steps_before} had been reported"
    );
    let updates = csv_column(&dir.join("metrics.csv"), "train/update");
    let new_updates = &updates[before[3].lines().count() - 1..];
    assert!(
        new_updates.iter().all(|&u| u >= updates_before - 20.0),
        "updates restarted: {new_updates:?} after {updates_before}"
    );
    assert_eq!(*updates.last().unwrap() as u64, target);
    let eval_steps = csv_column(&eval_csv, "agent_step");
    let first_eval = before[0].lines().count() - 1;
    assert!(
        eval_steps[first_eval..].iter().all(|&s| s >= steps_before),
        "a resumed round was stamped before the resume: {eval_steps:?}"
    );
    let versions = csv_column(&eval_csv, "eval/policy_version");
    assert_eq!(
        versions.iter().filter(|&&v| v == 0.0).count(),
        1,
        "a second random round: {versions:?}"
    );
    let newest_before = versions_before.iter().cloned().fold(0.0, f64::max);
    assert!(
        versions.iter().cloned().fold(0.0, f64::max) > newest_before,
        "no newer version evaluated: {versions:?}"
    );
    assert_eq!(read("launches").trim(), "2");
    let event_files = std::fs::read_dir(dir.join("tb"))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("events."))
        .count();
    assert!(
        event_files >= 2,
        "one TensorBoard event file per launch, {event_files} found"
    );
}
