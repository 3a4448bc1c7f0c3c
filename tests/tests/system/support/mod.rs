//! What the bad-input and isolation tests share: unique run ids whose files are checked
//! gone, the workspace's binaries, a real `mmrl-replay` process with its log, its
//! `replay_stats`, and batches sampled from it through the real `sample` service.

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mmrl_shared::ipc::{RunIpc, RunLimits};
use mmrl_shared::spec_file::SpecFile;
use mmrl_shared::wire::{
    ARRAY_NAME_LEN, BatchHeader, EnvSpec, ReplayStats, SCHEMA_VERSION, SampleRequest, batch_status,
    dtype, sample_kind,
};

pub const PEER: &str = env!("CARGO_BIN_EXE_ipc-peer");

/// A unique run id whose iceoryx2 files are removed when the test ends (and checked gone).
pub struct TestRun(pub String);

impl TestRun {
    pub fn new(test: &str) -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        TestRun(format!("t-{test}-{}-{nanos}", std::process::id()))
    }
}

impl std::ops::Deref for TestRun {
    type Target = str;
    fn deref(&self) -> &str {
        &self.0
    }
}

impl Drop for TestRun {
    fn drop(&mut self) {
        mmrl_shared::ipc::remove_run_leftovers(&self.0).ok();
        let left = mmrl_shared::ipc::run_files(&self.0);
        if !std::thread::panicking() {
            assert!(left.is_empty(), "files of the run left behind: {left:?}");
        }
    }
}

/// A fresh scratch folder, removed on drop.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(tag: &str) -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0);
        let dir = std::env::temp_dir().join(format!("mmrl-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("scratch folder");
        Scratch(dir)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.0).ok();
    }
}

/// A binary of the workspace's build (`target/<profile>/<name>`), built by
/// `cargo nextest run --workspace` for the integration tests.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test exe");
    let profile_dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("target/<profile>");
    let path = profile_dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: run the tests of the whole workspace (cargo nextest run --workspace; deploy/test.sh does)",
        path.display()
    );
    path
}

/// Waits for a child to exit (at most `timeout`), then returns its output.
pub fn finish(child: Child, timeout: Duration) -> std::process::Output {
    let (in_time, out) = finish_within(child, timeout);
    assert!(
        in_time,
        "process did not finish within {timeout:?}\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Waits for a child to exit, killing it after `timeout`: whether it exited in time, and
/// its output either way.
pub fn finish_within(mut child: Child, timeout: Duration) -> (bool, std::process::Output) {
    let start = Instant::now();
    while start.elapsed() < timeout {
        if child.try_wait().expect("try_wait").is_some() {
            return (true, child.wait_with_output().expect("output"));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().ok();
    (false, child.wait_with_output().expect("output"))
}

/// A real replay server process of run `run`, with its spec, config and log in `dir`.
pub struct ReplayServer {
    pub child: Option<Child>,
    pub log: PathBuf,
}

/// The replay config of these tests: small, stats every 0.2 s, sampling from 8 steps.
pub const REPLAY_CONFIG: &str = "capacity = 4000\nn_step = 1\nworkers = 1\nstats_period_s = 0.2\n\
     [rate_limiter]\nmin_size_to_sample = 8\n";

impl ReplayServer {
    pub fn start(run: &str, spec: &EnvSpec, limits: RunLimits, dir: &Path) -> Self {
        let spec_path = dir.join(format!("{run}-spec.toml"));
        SpecFile::write(spec, 1, &spec_path).expect("spec file");
        let config = dir.join(format!("{run}-replay.toml"));
        std::fs::write(&config, REPLAY_CONFIG).expect("replay config");
        let log = dir.join(format!("{run}-replay.log"));
        let log_file = std::fs::File::create(&log).expect("log file");
        let child = Command::new(binary("mmrl-replay"))
            .args(["--run-id", run, "--spec"])
            .arg(&spec_path)
            .arg("--config")
            .arg(&config)
            .args(["--actors", &limits.actors.to_string()])
            .args(["--evaluators", &limits.evaluators.to_string()])
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(log_file.try_clone().expect("log"))
            .stderr(log_file)
            .spawn()
            .expect("spawn mmrl-replay");
        ReplayServer {
            child: Some(child),
            log,
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// SIGTERM, wait, and return (exit success, log text).
    pub fn stop(&mut self) -> (bool, String) {
        let Some(child) = self.child.take() else {
            return (false, self.log_text());
        };
        // SAFETY: kill(2) on our own child's pid.
        unsafe {
            libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
        }
        let out = finish(child, Duration::from_secs(30));
        (out.status.success(), self.log_text())
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for ReplayServer {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            child.kill().ok();
            child.wait().ok();
        }
    }
}

/// The test's seat in a run: the replay's stats and a sample client.
pub struct Observer {
    pub ipc: RunIpc,
    pub spec: EnvSpec,
    stats: mmrl_shared::ipc::ReplayStatsSubscriber,
    pub latest: Option<ReplayStats>,
}

impl Observer {
    pub fn join(run: &str, spec: EnvSpec, limits: RunLimits) -> Self {
        let ipc = RunIpc::join(run, "observer", limits).expect("join the run");
        let stats = ipc
            .replay_stats()
            .expect("replay_stats")
            .subscriber_builder()
            .create()
            .expect("stats subscriber");
        Observer {
            ipc,
            spec,
            stats,
            latest: None,
        }
    }

    /// Waits until `count` more stats samples have come (each from a turn of the replay
    /// server's loop, which looked at every service first); false after `timeout`.
    pub fn wait_turns(&mut self, count: usize, timeout: Duration) -> bool {
        let start = Instant::now();
        let mut seen = 0;
        while seen < count {
            while let Ok(Some(sample)) = self.stats.receive() {
                self.latest = Some(*sample);
                seen += 1;
            }
            if start.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        true
    }

    /// Waits until the newest stats satisfy `done` (at most `timeout`).
    pub fn wait_stats(&mut self, timeout: Duration, done: impl Fn(&ReplayStats) -> bool) -> bool {
        let start = Instant::now();
        loop {
            while let Ok(Some(sample)) = self.stats.receive() {
                self.latest = Some(*sample);
            }
            if self.latest.as_ref().is_some_and(&done) {
                return true;
            }
            if start.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Samples one transitions batch (n-step 1) and returns its arrays by name.
    pub fn sample(&self, batch: u32) -> Sampled {
        let client = self.ipc.sample_client(&self.spec).expect("sample client");
        let request = SampleRequest {
            schema_version: SCHEMA_VERSION,
            kind: sample_kind::TRANSITIONS,
            batch,
            n_step: 1,
            gamma: 0.99,
            timeout_ms: 10_000,
            request_id: 7,
            layout_hash: self.spec.layout_hash,
            ..Default::default()
        };
        let start = Instant::now();
        let pending = loop {
            let pending = client.send_copy(request).expect("send request");
            if pending.number_of_server_connections() > 0 {
                break pending;
            }
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "no replay server"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        loop {
            if let Some(response) = pending.receive().expect("receive response") {
                let header = *response.user_header();
                return Sampled {
                    header,
                    bytes: response.payload().to_vec(),
                };
            }
            assert!(start.elapsed() < Duration::from_secs(30), "no response");
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

/// A batch response, copied out of shared memory.
pub struct Sampled {
    pub header: BatchHeader,
    pub bytes: Vec<u8>,
}

impl Sampled {
    pub fn ok(&self) -> bool {
        self.header.status == batch_status::OK
    }

    /// The f32 array `name`: shape and values.
    pub fn f32s(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let count = (self.header.array_count as usize).min(self.header.arrays.len());
        let desc = self.header.arrays[..count]
            .iter()
            .find(|d| {
                let end = d
                    .name
                    .iter()
                    .position(|&b| b == 0)
                    .unwrap_or(ARRAY_NAME_LEN);
                &d.name[..end] == name.as_bytes()
            })
            .unwrap_or_else(|| panic!("no array {name} in the batch"));
        assert_eq!(desc.dtype, dtype::F32, "{name} is not f32");
        let shape: Vec<usize> = desc.shape[..desc.ndim as usize]
            .iter()
            .map(|&d| d as usize)
            .collect();
        let len: usize = shape.iter().product();
        let start = desc.offset as usize;
        let values = self.bytes[start..start + 4 * len]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        (shape, values)
    }
}

/// `text` without ANSI colour sequences (tracing colours its output, files included).
pub fn strip_ansi(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Text of a file with the ANSI colour codes of the tracing logs removed.
pub fn read_plain(path: &Path) -> String {
    strip_ansi(&std::fs::read_to_string(path).unwrap_or_default())
}

/// Polls `done` every 100 ms until it holds or `timeout` passes; panics with `what`.
pub fn wait_for(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(
            start.elapsed() < timeout,
            "timed out after {timeout:?} waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Polls `conditions` (each named) every 100 ms until all hold or `timeout` passes, and
/// then panics naming the ones that did not hold, followed by `context()` (the logs to
/// read). `conditions` returns an error, and the wait stops at once, when none of them can
/// hold any more (the run under test ended).
pub fn wait_for_all(
    timeout: Duration,
    mut conditions: impl FnMut() -> Result<Vec<(&'static str, bool)>, String>,
    context: impl FnOnce() -> String,
) {
    let start = Instant::now();
    loop {
        let states = match conditions() {
            Ok(states) => states,
            Err(why) => panic!("{why}\n{}", context()),
        };
        if states.iter().all(|(_, held)| *held) {
            return;
        }
        if start.elapsed() >= timeout {
            let missing: Vec<&str> = states
                .iter()
                .filter(|(_, held)| !held)
                .map(|(name, _)| *name)
                .collect();
            panic!(
                "timed out after {timeout:?}; not reached: {}\n{}",
                missing.join(", "),
                context()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The last value of `column` in a CSV file.
pub fn last_csv_value(path: &Path, column: &str) -> Option<f64> {
    let text = std::fs::read_to_string(path).ok()?;
    let mut lines = text.lines();
    let index = lines.next()?.split(',').position(|c| c == column)?;
    text.lines()
        .rev()
        .find_map(|line| line.split(',').nth(index)?.parse::<f64>().ok())
}

/// Every value of `column` in a CSV file, in order.
pub fn csv_column(path: &Path, column: &str) -> Vec<f64> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut lines = text.lines();
    let Some(index) = lines
        .next()
        .and_then(|h| h.split(',').position(|c| c == column))
    else {
        return Vec::new();
    };
    lines
        .filter_map(|line| line.split(',').nth(index)?.parse::<f64>().ok())
        .collect()
}

/// `mmrl-replay --verify` on a run directory's replay checkpoint: whether it passed, and
/// its report.
pub fn verify_replay(dir: &Path) -> (bool, String) {
    let out = Command::new(binary("mmrl-replay"))
        .args(["--verify", "--run-id", "verify"])
        .arg("--spec")
        .arg(dir.join("spec.toml"))
        .arg("--config")
        .arg(dir.join("replay.toml"))
        .env("NO_COLOR", "1")
        .output()
        .expect("mmrl-replay --verify");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), strip_ansi(&text))
}

/// [`verify_replay`], asserting that it found no problem.
pub fn assert_replay_consistent(dir: &Path) -> String {
    let (ok, text) = verify_replay(dir);
    assert!(
        ok && text.contains(" 0 problems"),
        "replay checkpoint inconsistent:\n{text}"
    );
    text
}
