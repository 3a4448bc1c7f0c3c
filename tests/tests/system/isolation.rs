//! Isolation of a run, with real processes: two runs on one host at the same time never
//! exchange data; another local user can neither attach to nor write a run's shared
//! memory (a real peer process run as uid 65534 tries every way in); and a run opens no
//! network socket: the launcher's test mode is run while every process of the run is
//! watched for inet sockets, with a misbehaving actor injected whose refused steps must
//! show in the run's metrics (`metrics.csv`, `progress.csv`) and the replay's log.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use crate::support;

use std::collections::{BTreeMap, BTreeSet};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mmrl_shared::ipc::{RunLimits, run_files, run_prefix};
use mmrl_tests::real_size_spec;
use support::{Observer, PEER, ReplayServer, Scratch, TestRun, binary, finish};

const LIMITS: RunLimits = RunLimits {
    actors: 2,
    evaluators: 0,
};

/// A well-behaved publisher that lingers 3 s after its last step (iceoryx2 drops what a
/// publisher leaves undelivered, and these tests may share the cores with a whole run).
fn publish(run: &str, actor: u32, count: u64) -> std::process::Child {
    Command::new(PEER)
        .args([
            "publish",
            "--run",
            run,
            "--actor",
            &actor.to_string(),
            "--count",
            &count.to_string(),
            "--linger-ms",
            "3000",
            "--node",
            &format!("actor-{actor}"),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The actors whose steps a sampled batch holds (proprio value 0 is `actor × 1000 + …`).
fn actors_in(sampled: &support::Sampled) -> BTreeSet<u32> {
    let (shape, proprio) = sampled.f32s("proprio");
    let width = proprio.len() / shape[0];
    proprio
        .chunks(width)
        .map(|row| (row[0] / 1000.0) as u32)
        .collect()
}

#[test]
fn two_runs_at_the_same_time_never_exchange_data() {
    let (run_a, run_b) = (TestRun::new("twin-a"), TestRun::new("twin-b"));
    assert_ne!(run_prefix(&run_a), run_prefix(&run_b));
    let scratch = Scratch::new("twins");
    let spec = real_size_spec(42).unwrap();
    let _replay_a = ReplayServer::start(&run_a, &spec, LIMITS, &scratch.0);
    let _replay_b = ReplayServer::start(&run_b, &spec, LIMITS, &scratch.0);
    let mut in_a = Observer::join(&run_a, spec, LIMITS);
    let mut in_b = Observer::join(&run_b, spec, LIMITS);
    assert!(in_a.wait_stats(Duration::from_secs(30), |_| true));
    assert!(in_b.wait_stats(Duration::from_secs(30), |_| true));
    // Both runs' actors publish at once, with the same spec, node names and actor ids.
    let peers = [
        publish(&run_a, 0, 300),
        publish(&run_b, 1, 500),
        publish(&run_a, 1, 0),
    ];
    for peer in peers {
        let out = finish(peer, Duration::from_secs(60));
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    assert!(
        in_a.wait_stats(Duration::from_secs(30), |s| s.inserts == 300),
        "{:?}",
        in_a.latest
    );
    assert!(
        in_b.wait_stats(Duration::from_secs(30), |s| s.inserts == 500),
        "{:?}",
        in_b.latest
    );
    // A little longer: nothing more arrives on either side.
    std::thread::sleep(Duration::from_millis(500));
    in_a.wait_stats(Duration::ZERO, |_| true);
    in_b.wait_stats(Duration::ZERO, |_| true);
    let (a, b) = (in_a.latest.unwrap(), in_b.latest.unwrap());
    assert_eq!((a.inserts, a.size, a.rejected), (300, 300, 0), "run A");
    assert_eq!((b.inserts, b.size, b.rejected), (500, 500, 0), "run B");
    let (batch_a, batch_b) = (in_a.sample(128), in_b.sample(128));
    assert!(batch_a.ok() && batch_b.ok());
    assert_eq!(
        actors_in(&batch_a),
        BTreeSet::from([0]),
        "run A holds only its own actor's steps"
    );
    assert_eq!(
        actors_in(&batch_b),
        BTreeSet::from([1]),
        "run B holds only its own actor's steps"
    );
    // No file is shared: every file of each run carries its own prefix.
    let (files_a, files_b): (BTreeSet<PathBuf>, BTreeSet<PathBuf>) = (
        run_files(&run_a).into_iter().collect(),
        run_files(&run_b).into_iter().collect(),
    );
    assert!(!files_a.is_empty() && !files_b.is_empty());
    assert!(files_a.is_disjoint(&files_b));
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// Runs `ipc-peer try-attach` (as `uid`, or as this user) and returns its lines.
fn try_attach(run: &str, files: &[PathBuf], uid: Option<u32>) -> Vec<String> {
    let mut command = match uid {
        Some(uid) => {
            let mut c = Command::new("setpriv");
            c.arg(format!("--reuid={uid}"))
                .arg(format!("--regid={uid}"))
                .arg("--clear-groups")
                .arg(PEER);
            c
        }
        None => Command::new(PEER),
    };
    let out = command
        .args(["try-attach", "--run", run])
        .args(files)
        .current_dir("/")
        .env("RUST_LOG", "off")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "try-attach failed to run: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout.lines().map(str::to_string).collect()
}

#[test]
fn another_local_user_can_neither_attach_to_nor_write_a_runs_shared_memory() {
    let run = TestRun::new("intruder");
    let scratch = Scratch::new("intruder");
    let spec = real_size_spec(42).unwrap();
    let mut replay = ReplayServer::start(&run, &spec, LIMITS, &scratch.0);
    let mut observer = Observer::join(&run, spec, LIMITS);
    assert!(
        observer.wait_stats(Duration::from_secs(30), |_| true),
        "{}",
        replay.log_text()
    );
    let out = finish(publish(&run, 0, 50), Duration::from_secs(60));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(observer.wait_stats(Duration::from_secs(30), |s| s.inserts == 50));
    // The gone publisher's connection goes when the idle replay next looks at its steps
    // (at its stats deadline): list the run's files after three more of its turns (the
    // first may be queued already, the second may have begun before the exit).
    assert!(observer.wait_turns(3, Duration::from_secs(10)));

    // Every file of the run: shared memory owner-only, iceoryx2's descriptions not
    // writable by others.
    let files = run_files(&run);
    let shm: Vec<&PathBuf> = files.iter().filter(|p| p.starts_with("/dev/shm")).collect();
    assert!(
        shm.len() >= 3,
        "too few shared-memory files of the run: {files:?}"
    );
    for file in &files {
        let mode = std::fs::metadata(file).unwrap().permissions().mode();
        let forbidden = if file.starts_with("/dev/shm") {
            0o077
        } else {
            0o022
        };
        assert_eq!(mode & forbidden, 0, "{} has mode {mode:o}", file.display());
    }

    if !is_root() {
        eprintln!("not root: cannot run a peer as another user here; checked the file modes only");
        return;
    }
    // The owner can do everything the intruder will try: the tool works.
    let owner = try_attach(&run, &files, None);
    assert!(
        owner.iter().all(|line| line.ends_with(": ok")),
        "the owner was refused: {owner:#?}"
    );
    let after_owner = {
        observer.wait_stats(Duration::from_secs(5), |s| s.rejected >= 1);
        observer.latest.unwrap()
    };

    // Another user (nobody, 65534) gets nowhere: no node, no port, no file open. The
    // files are listed again: the owner's join removed those of the dead publisher.
    let files = run_files(&run);
    let intruder = try_attach(&run, &files, Some(65534));
    // Every file was tried (a socket the intruder cannot even stat is tried as a file).
    for file in &files {
        let tried = format!(" {}:", file.display());
        assert!(
            intruder.iter().any(|l| l.contains(&tried)),
            "{} not tried",
            file.display()
        );
    }
    for line in &intruder {
        assert!(
            line.contains(": refused ("),
            "the intruder got in: {line}\nall: {intruder:#?}"
        );
    }
    // Each file refuses by its permissions (not by chance: the owner opened them all),
    // unless it is gone (iceoryx2 removes a dead node's files when another node joins).
    for line in intruder.iter().skip(3) {
        let file = line
            .split_once(' ')
            .and_then(|(_, rest)| rest.split_once(": "))
            .map(|(path, _)| Path::new(path));
        let gone = line.contains("(os error 2)") && file.is_some_and(|f| !f.exists());
        assert!(line.contains("Permission denied") || gone, "{line}");
    }
    // Nothing of it reached the run: no insert, no rejection, no node of the intruder.
    std::thread::sleep(Duration::from_millis(500));
    observer.wait_stats(Duration::ZERO, |_| true);
    let stats = observer.latest.unwrap();
    assert_eq!(
        (stats.inserts, stats.rejected),
        (after_owner.inserts, after_owner.rejected)
    );
    let names: Vec<_> = observer
        .ipc
        .live_nodes()
        .unwrap()
        .into_iter()
        .filter_map(|node| node.name)
        .collect();
    assert!(
        !names.iter().any(|n| n == "intruder"),
        "the intruder's node is alive: {names:?}"
    );
    let (clean, log) = replay.stop();
    assert!(clean, "{log}");
}

/// Every process below `root` (its children, their children, …), and `root`.
fn process_tree(root: u32) -> BTreeSet<u32> {
    let mut parent_of = BTreeMap::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else {
            continue;
        };
        // `pid (comm) state ppid …`: comm may hold spaces, so split after the last ')'.
        let Some(rest) = stat.rsplit_once(')').map(|(_, rest)| rest) else {
            continue;
        };
        if let Some(ppid) = rest
            .split_whitespace()
            .nth(1)
            .and_then(|p| p.parse::<u32>().ok())
        {
            parent_of.insert(pid, ppid);
        }
    }
    let mut tree = BTreeSet::from([root]);
    loop {
        let before = tree.len();
        for (&pid, ppid) in &parent_of {
            if tree.contains(ppid) {
                tree.insert(pid);
            }
        }
        if tree.len() == before {
            return tree;
        }
    }
}

/// Socket inodes held open by `pid`.
fn socket_inodes(pid: u32) -> BTreeSet<u64> {
    let mut inodes = BTreeSet::new();
    for fd in std::fs::read_dir(format!("/proc/{pid}/fd"))
        .into_iter()
        .flatten()
        .flatten()
    {
        if let Ok(target) = std::fs::read_link(fd.path()) {
            let target = target.to_string_lossy().into_owned();
            if let Some(inode) = target
                .strip_prefix("socket:[")
                .and_then(|t| t.strip_suffix(']'))
            {
                inodes.extend(inode.parse::<u64>().ok());
            }
        }
    }
    inodes
}

/// Inet sockets of this host: inode → (table, local address).
fn inet_sockets() -> BTreeMap<u64, (String, String)> {
    let mut sockets = BTreeMap::new();
    for table in ["tcp", "tcp6", "udp", "udp6", "raw", "raw6"] {
        let Ok(text) = std::fs::read_to_string(format!("/proc/net/{table}")) else {
            continue;
        };
        for line in text.lines().skip(1) {
            let fields: Vec<&str> = line.split_whitespace().collect();
            if let (Some(local), Some(inode)) = (
                fields.get(1),
                fields.get(9).and_then(|i| i.parse::<u64>().ok()),
            ) {
                sockets.insert(inode, (table.to_string(), (*local).to_string()));
            }
        }
    }
    sockets
}

/// Whether a `/proc/net` local address is on the loopback interface.
fn is_loopback(local: &str) -> bool {
    let host = local.split(':').next().unwrap_or("");
    host == "0100007F" || host == "00000000000000000000000001000000"
}

fn wait_for_file(path: &Path, text: &str, timeout: Duration) -> bool {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if std::fs::read_to_string(path).is_ok_and(|t| t.contains(text)) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

/// The last value of `column` in a CSV file.
fn last_value(path: &Path, column: &str) -> Option<f64> {
    let text = std::fs::read_to_string(path).ok()?;
    let index = text.lines().next()?.split(',').position(|c| c == column)?;
    text.lines().last()?.split(',').nth(index)?.parse().ok()
}

#[test]
fn a_test_mode_run_opens_no_network_socket_and_reports_refused_steps_in_its_metrics() {
    // The watcher sees sockets: a loopback TCP listener and a UDP socket on every
    // address, opened by this process, are found through its fds.
    let tcp = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let udp = std::net::UdpSocket::bind("0.0.0.0:0").unwrap();
    let inet = inet_sockets();
    let mine: Vec<&(String, String)> = socket_inodes(std::process::id())
        .iter()
        .filter_map(|inode| inet.get(inode))
        .collect();
    assert!(
        mine.iter()
            .any(|(table, local)| table == "tcp" && is_loopback(local)),
        "{mine:?}"
    );
    assert!(
        mine.iter()
            .any(|(table, local)| table == "udp" && !is_loopback(local)),
        "{mine:?}"
    );
    drop((tcp, udp));

    let scratch = Scratch::new("netcheck");
    let run_id = format!("netcheck-{}", std::process::id());
    let _cleanup = TestRun(run_id.clone());
    let mut launcher = Command::new(binary("mmrl"))
        .arg("--test")
        .arg("--set")
        .arg(format!("run.dir={:?}", scratch.0.display().to_string()))
        .arg("--set")
        .arg(format!("run.id={run_id:?}"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let launcher_pid = launcher.id();
    let dir = scratch.0.join(&run_id);

    // Inject a misbehaving actor (actor index 7: not one of the launcher's) once the replay
    // server serves; it reads the run's spec.
    let serving = wait_for_file(
        &dir.join("logs").join("replay.log"),
        "replay server serving",
        Duration::from_secs(120),
    );
    let mut injected = None;
    if serving {
        let spec = dir.join("spec.toml");
        let child = Command::new(PEER)
            .args([
                "misbehave",
                "--run",
                &run_id,
                "--actor",
                "7",
                "--good",
                "20",
                "--per-kind",
                "25",
            ])
            .arg("--spec")
            .arg(&spec)
            .args(["--actors", "1", "--evaluators", "1"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        injected = Some(child);
    }

    // Watch every process of the run for inet sockets until the launcher exits.
    let mut seen_processes = BTreeSet::new();
    let mut listeners: Vec<String> = Vec::new();
    let mut polls = 0;
    let status = loop {
        if let Some(status) = launcher.try_wait().unwrap() {
            break status;
        }
        let inet = inet_sockets();
        for pid in process_tree(launcher_pid) {
            seen_processes.insert(pid);
            for inode in socket_inodes(pid) {
                if let Some((table, local)) = inet.get(&inode)
                    && !is_loopback(local)
                {
                    listeners.push(format!("pid {pid}: {table} {local}"));
                }
            }
        }
        polls += 1;
        std::thread::sleep(Duration::from_millis(200));
    };
    let out = launcher.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        status.success(),
        "mmrl --test failed\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(serving, "the replay server never served");
    let peer = finish(injected.unwrap(), Duration::from_secs(30));
    let peer_out = String::from_utf8_lossy(&peer.stdout);
    assert!(
        peer.status.success(),
        "{peer_out}\n{}",
        String::from_utf8_lossy(&peer.stderr)
    );
    assert!(peer_out.contains("good 41 bad 125"), "{peer_out}");

    // The launcher, replay, learner, actor and evaluator (and their checks) were watched.
    assert!(
        seen_processes.len() >= 5 && polls >= 10,
        "watched {} processes in {polls} polls",
        seen_processes.len()
    );
    assert!(
        listeners.is_empty(),
        "inet sockets of the run (only 127.0.0.1 would be allowed): {listeners:#?}"
    );

    // The refusals are in the replay's log under their names and in both metrics files.
    let log =
        support::strip_ansi(&std::fs::read_to_string(dir.join("logs").join("replay.log")).unwrap());
    let last = log.lines().rfind(|l| l.contains("replay stats")).unwrap();
    for name in [
        "dropped_nan_reward=25",
        "dropped_nan_proprio=25",
        "dropped_action_bounds=25",
        "dropped_layout_hash=25",
        "dropped_episode_order=25",
    ] {
        assert!(
            last.contains(name),
            "{name} missing from the replay's last stats line: {last}"
        );
    }
    assert_eq!(
        last_value(&dir.join("progress.csv"), "replay/rejected"),
        Some(125.0),
        "progress.csv"
    );
    for reason in [
        "dropped_nan_reward",
        "dropped_nan_proprio",
        "dropped_action_bounds",
        "dropped_layout_hash",
        "dropped_episode_order",
    ] {
        assert_eq!(
            last_value(&dir.join("progress.csv"), &format!("replay/{reason}")),
            Some(25.0),
            "progress.csv column {reason}"
        );
    }
    assert_eq!(
        last_value(&dir.join("metrics.csv"), "replay/rejected"),
        Some(125.0),
        "metrics.csv"
    );
}
