//! One run over several "hosts" on this machine: the hub (a real replay server and
//! `mmrl-bridge hub`) in the test's own namespaces, and two actor hosts, each in a network
//! namespace of its own joined to the hub by a veth pair, with its own `/dev/shm` and
//! iceoryx2 root (tmpfs mounts in the namespace's private mount table), so no host can see
//! another's shared memory. On each actor host `mmrl-bridge host` and two real publisher
//! processes (`ipc-peer publish`, as actors `actor-<a>`) and one that waits for weights
//! as an actor does. The link is Zenoh's TLS over TCP with mutual authentication
//! (certificates made by `deploy/make-certs.sh` for the test; [`SECURE`]; the delayed-link
//! and refusal tests also run over QUIC); a peer without a certificate of
//! the run's CA is refused. The test makes the namespaces and links itself, on addresses of its own, and
//! removes them. Needs root (network namespaces), as CI has.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use mmrl_shared::ipc::{RunLimits, ServicePorts as _};
use mmrl_shared::wire::{SCHEMA_VERSION, WeightsHeader};
use mmrl_tests::real_size_spec;

use crate::support::{
    Observer, PEER, ReplayServer, Scratch, TestRun, assert_replay_consistent, binary, finish,
    finish_within, last_csv_value, read_plain, wait_for, wait_for_all,
};

/// Steps each remote actor publishes.
const STEPS_PER_ACTOR: u64 = 300;
/// The authenticated transport of the tests' links, as a cross-host run should use it
/// (`tls/`, on the patched zenoh-link-tls: `bridge/src/link.rs`). The refusal test also
/// tries `quic/`.
const SECURE: &str = "tls";

fn ip(args: &[&str]) {
    let out = Command::new("ip").args(args).output().expect("run ip");
    assert!(
        out.status.success(),
        "ip {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Network namespaces `h0`, `h1`, … of this test, each joined to the test's own namespace
/// by a veth pair on a /30 of its own; removed on drop.
struct Hosts {
    namespaces: Vec<String>,
    links: Vec<String>,
    /// The hub's address on each host's link, and the host's.
    addresses: Vec<(String, String)>,
}

impl Hosts {
    fn new(count: usize) -> Self {
        // SAFETY: geteuid(2) has no preconditions and cannot fail.
        let euid = unsafe { libc::geteuid() };
        assert_eq!(
            euid, 0,
            "the cross-host tests make network namespaces and veth links: run them as root (CI does)"
        );
        let tag = std::process::id() % 100_000;
        // A /24 of this process's own (tests run in parallel processes).
        let pid = std::process::id();
        let subnet = format!("10.{}.{}", 200 + (pid / 256) % 50, pid % 256);
        let mut hosts = Hosts {
            namespaces: Vec::new(),
            links: Vec::new(),
            addresses: Vec::new(),
        };
        for i in 0..count {
            let ns = format!("mmrl-{tag}-h{i}");
            let (outer, inner) = (format!("mv{tag}h{i}a"), format!("mv{tag}h{i}b"));
            let hub = format!("{subnet}.{}", 4 * i + 1);
            let host = format!("{subnet}.{}", 4 * i + 2);
            ip(&["netns", "add", &ns]);
            hosts.namespaces.push(ns.clone());
            ip(&[
                "link", "add", &outer, "type", "veth", "peer", "name", &inner,
            ]);
            hosts.links.push(outer.clone());
            ip(&["link", "set", &inner, "netns", &ns]);
            ip(&["addr", "add", &format!("{hub}/30"), "dev", &outer]);
            ip(&["link", "set", &outer, "up"]);
            ip(&[
                "-n",
                &ns,
                "addr",
                "add",
                &format!("{host}/30"),
                "dev",
                &inner,
            ]);
            ip(&["-n", &ns, "link", "set", &inner, "up"]);
            ip(&["-n", &ns, "link", "set", "lo", "up"]);
            hosts.addresses.push((hub, host));
        }
        hosts
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Whatever a failed test left running in a namespace (a bridge its host script
        // left behind) goes first, so that no process outlives the test or holds its pipes.
        for ns in &self.namespaces {
            if let Ok(out) = Command::new("ip").args(["netns", "pids", ns]).output() {
                for pid in String::from_utf8_lossy(&out.stdout).split_whitespace() {
                    Command::new("kill").args(["-9", pid]).output().ok();
                }
            }
        }
        for link in &self.links {
            Command::new("ip").args(["link", "del", link]).output().ok();
        }
        for ns in &self.namespaces {
            Command::new("ip").args(["netns", "del", ns]).output().ok();
        }
    }
}

/// What one actor host runs, in its namespace, with a private `/dev/shm` and iceoryx2
/// root: its bridge, two publishing actors (which, as actors do, ask the bridge to confirm
/// that it holds their last steps before they end: iceoryx2 drops what a gone publisher
/// left queued), and a process that waits for weights. Exits non-zero if any of them fails.
const HOST_SCRIPT: &str = r#"set -eu
mount -t tmpfs tmpfs /dev/shm
mkdir -p /tmp/iceoryx2
mount -t tmpfs tmpfs /tmp/iceoryx2
# The bridge, restarted when it dies (as the launcher restarts a crashed process).
(
  while :; do
    "$BRIDGE" host --run-id "$RUN" --spec "$SPEC" --connect "$HUB" --host "$HOST" --actors 2 \
      --tls-ca "$CERTS/ca.pem" --tls-cert "$CERTS/$HOST.pem" --tls-key "$CERTS/$HOST.key" 2>> "$LOG" &
    echo $! > "$PIDFILE"
    if wait $!; then break; fi
    echo "the bridge died; restarting it" >> "$LOG"
    sleep 0.2
  done
) &
bridge=$!
"$PEER" publish --run "$RUN" --actor "$A" --count "$STEPS" --sleep-us "$SLEEP_US" $RESEND --node "actor-$A" --flush-timeout-s 15 --linger-ms 3000 &
first=$!
"$PEER" publish --run "$RUN" --actor "$B" --count "$STEPS" --sleep-us "$SLEEP_US" $RESEND --node "actor-$B" --flush-timeout-s 15 --linger-ms 3000 &
second=$!
"$PEER" await-weights --run "$RUN" --version 1 --timeout-s 60 > "$WEIGHTS"
wait $first
wait $second
# The peers are gone: nothing of the run's but the bridge is left in this namespace.
wait $bridge
"#;

/// A run's TLS material in `dir` (`deploy/make-certs.sh`): a CA and a pair for each name.
fn make_certs(dir: &Path, names: &[&str]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/make-certs.sh");
    let out = Command::new(script).arg(dir).args(names).output().unwrap();
    assert!(
        out.status.success(),
        "make-certs: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The hub's TLS arguments.
fn hub_tls(certs: &Path) -> Vec<std::ffi::OsString> {
    [
        ("--tls-ca", "ca.pem"),
        ("--tls-cert", "hub.pem"),
        ("--tls-key", "hub.key"),
    ]
    .iter()
    .flat_map(|(flag, file)| [flag.into(), certs.join(file).into_os_string()])
    .collect()
}

/// The actors whose steps a sampled batch holds (proprio value 0 is `actor × 1000 + …`).
fn actors_in(sampled: &crate::support::Sampled) -> BTreeSet<u32> {
    let (shape, proprio) = sampled.f32s("proprio");
    let width = proprio.len() / shape[0];
    proprio
        .chunks(width)
        .map(|row| (row[0] / 1000.0) as u32)
        .collect()
}

/// A hub (replay server, hub bridge over TLS, the test as learner and observer) and
/// `count` actor-host namespaces, ready for [`Cluster::start_host`].
struct Cluster {
    /// The link's authenticated transport (`tls` or `quic`).
    transport: &'static str,
    observer: Observer,
    replay: ReplayServer,
    hub: Option<Child>,
    host_timeout_s: f64,
    port: u32,
    /// The publishing peers send a step that reached no subscriber again, as actors do
    /// (`ipc-peer publish --resend`): for a test whose peers finish before the run ends.
    resend: bool,
    spec_path: std::path::PathBuf,
    scratch: Scratch,
    run: TestRun,
    // Dropped last: the namespaces and links.
    hosts: Hosts,
}

impl Cluster {
    fn new(count: usize, host_timeout_s: f64) -> Self {
        Cluster::over(SECURE, count, host_timeout_s)
    }

    /// [`Cluster::new`] over `transport` (`tls` or `quic`).
    fn over(transport: &'static str, count: usize, host_timeout_s: f64) -> Self {
        let hosts = Hosts::new(count);
        let run = TestRun::new("hosts");
        let scratch = Scratch::new("hosts");
        let spec = real_size_spec(42).unwrap();
        let limits = RunLimits {
            actors: 2 * count,
            evaluators: 0,
        };
        let replay = ReplayServer::start(&run, &spec, limits, &scratch.0);
        // The replay serves before the hub bridge opens its remote actors' publishers (as
        // the launcher starts it first): a step published before a subscriber connects
        // is not delivered.
        let mut observer = Observer::join(&run, spec, limits);
        assert!(
            observer.wait_stats(Duration::from_secs(60), |_| true),
            "the replay server did not start"
        );
        let spec_path = scratch.0.join(format!("{}-spec.toml", &*run));
        let port = 20_000 + std::process::id() % 20_000;
        let certs = scratch.0.join("certs");
        let mut names = vec!["hub".to_string()];
        names.extend((0..count).map(|i| format!("h{i}")));
        make_certs(
            &certs,
            &names.iter().map(String::as_str).collect::<Vec<_>>(),
        );
        let mut cluster = Cluster {
            transport,
            observer,
            replay,
            hub: None,
            host_timeout_s,
            port,
            resend: false,
            spec_path,
            scratch,
            run,
            hosts,
        };
        cluster.hub = Some(cluster.spawn_hub());
        // The test plays the learner: one weights version, before any host has joined (a
        // host gets it with the hub's hello).
        let weights = cluster.observer.ipc.weights_publisher(16).unwrap();
        let values: Vec<f32> = (0..16).map(|i| i as f32 * 0.5).collect();
        let header = WeightsHeader {
            schema_version: SCHEMA_VERSION,
            version: 1,
            parameter_count: 16,
            env_layout_hash: cluster.observer.spec.layout_hash,
            ..Default::default()
        };
        // Sent once the hub bridge subscribes (iceoryx2 hands a late subscriber the
        // newest version only when the publisher updates its connections, as the learner
        // does every round; this stand-in sends once).
        let service = cluster.observer.ipc.weights().unwrap();
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while service.dynamic_config().number_of_subscribers() == 0 {
            assert!(
                std::time::Instant::now() < deadline,
                "the hub bridge did not subscribe to the weights\n{}",
                cluster.logs()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        weights.publish(&header, &values).unwrap();
        cluster
    }

    /// Starts the hub bridge (its log appended to `hub-bridge.log`).
    fn spawn_hub(&self) -> Child {
        let certs = self.scratch.0.join("certs");
        let mut hub = Command::new(binary("mmrl-bridge"));
        hub.args(["hub", "--run-id", &self.run, "--spec"])
            .arg(&self.spec_path)
            .args(["--actors", &(2 * self.hosts.namespaces.len()).to_string()])
            .args(["--host-timeout-s", &self.host_timeout_s.to_string()]);
        for (address, _) in &self.hosts.addresses {
            hub.args([
                "--listen",
                &format!("{}/{address}:{}", self.transport, self.port),
            ]);
        }
        hub.arg("--hosts-file")
            .arg(self.scratch.0.join("hosts.tsv"));
        hub.args(hub_tls(&certs));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.scratch.0.join("hub-bridge.log"))
            .unwrap();
        hub.env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("spawn the hub bridge")
    }

    /// Starts actor host `index`: its bridge, actors `2·index` and `2·index + 1` publishing
    /// `steps` steps each (`sleep_us` apart), and a process that waits for weights.
    fn start_host(&self, index: usize, steps: u64, sleep_us: u64) -> Child {
        self.start_host_via(index, steps, sleep_us, self.port)
    }

    /// [`Cluster::start_host`], the host's bridge connecting to `port` of the hub's address
    /// on its link (a relay's, in front of the hub bridge's).
    fn start_host_via(&self, index: usize, steps: u64, sleep_us: u64, port: u32) -> Child {
        let (a, b) = (2 * index as u32, 2 * index as u32 + 1);
        let dir = &self.scratch.0;
        Command::new("ip")
            .args([
                "netns",
                "exec",
                &self.hosts.namespaces[index],
                "sh",
                "-c",
                HOST_SCRIPT,
            ])
            .env("BRIDGE", binary("mmrl-bridge"))
            .env("PEER", PEER)
            .env("RUN", &*self.run)
            .env("SPEC", &self.spec_path)
            .env(
                "HUB",
                format!(
                    "{}/{}:{port}",
                    self.transport, self.hosts.addresses[index].0
                ),
            )
            .env("HOST", format!("h{index}"))
            .env("CERTS", dir.join("certs"))
            .env("A", a.to_string())
            .env("B", b.to_string())
            .env("STEPS", steps.to_string())
            .env("SLEEP_US", sleep_us.to_string())
            .env("RESEND", if self.resend { "--resend" } else { "" })
            .env("LOG", dir.join(format!("h{index}-bridge.log")))
            .env("PIDFILE", dir.join(format!("h{index}-bridge.pid")))
            .env("WEIGHTS", dir.join(format!("h{index}-weights.out")))
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn an actor host")
    }

    /// Waits until the replay has stored more than `floor` steps; returns how many it has.
    fn inserts_above(&mut self, floor: u64, what: &str) -> u64 {
        let reached = self
            .observer
            .wait_stats(Duration::from_secs(60), |s| s.inserts > floor);
        assert!(
            reached,
            "{what}: {:?}\n{}",
            self.observer.latest,
            self.logs()
        );
        self.observer.latest.map_or(0, |s| s.inserts)
    }

    /// Waits until the replay has stored `steps` steps, then asserts that it stores no
    /// more and refused none: every step arrived over `link` exactly once.
    fn assert_stored_once(&mut self, steps: u64, link: &str) {
        assert!(
            self.observer
                .wait_stats(Duration::from_secs(120), |s| s.inserts >= steps),
            "the steps did not all arrive over {link}: {:?}\n{}",
            self.observer.latest,
            self.logs()
        );
        self.observer.wait_turns(5, Duration::from_secs(10));
        let stats = self.observer.latest.unwrap();
        assert_eq!(stats.inserts, steps, "a step stored twice or lost");
        assert_eq!(stats.rejected, 0, "{}", self.logs());
    }

    /// The hub's `hosts.tsv` row of `host` once it lists `steps` steps for it (the hub
    /// rewrites the file every 2 s): the columns after the host's name.
    fn hosts_row(&self, host: &str, steps: u64) -> Vec<String> {
        let deadline = std::time::Instant::now() + Duration::from_secs(30);
        loop {
            let text = self.read("hosts.tsv");
            let row = text
                .lines()
                .map(|l| l.split('\t').map(str::to_string).collect::<Vec<_>>())
                .find(|cells| cells[0] == host);
            if let Some(row) = row.filter(|r| r[1] == steps.to_string()) {
                return row[1..].to_vec();
            }
            assert!(
                std::time::Instant::now() < deadline,
                "hosts.tsv does not list {steps} steps of {host}:\n{text}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    fn read(&self, name: &str) -> String {
        std::fs::read_to_string(self.scratch.0.join(name)).unwrap_or_default()
    }

    /// Every log of the run, for a failed assertion.
    fn logs(&self) -> String {
        let mut text = format!("hub bridge:\n{}\n", self.read("hub-bridge.log"));
        for i in 0..self.hosts.namespaces.len() {
            text += &format!("h{i} bridge:\n{}\n", self.read(&format!("h{i}-bridge.log")));
        }
        text + &format!("replay:\n{}", self.replay.log_text())
    }

    /// Ends the run with its control SHUTDOWN: the hub bridge must exit cleanly, and so
    /// must every host (its bridge gets the shutdown over the link); then nothing of the
    /// namespaces is left.
    fn shut_down(mut self, hosts: Vec<Child>) {
        self.observer
            .ipc
            .control_notifier()
            .unwrap()
            .shutdown()
            .unwrap();
        let hub_out = finish(self.hub.take().unwrap(), Duration::from_secs(30));
        assert!(hub_out.status.success(), "hub bridge: {}", self.logs());
        for (i, child) in hosts.into_iter().enumerate() {
            let out = finish(child, Duration::from_secs(60));
            assert!(
                out.status.success(),
                "actor host h{i} did not end cleanly: {}\n{}\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr),
                self.logs()
            );
        }
        let (replay_ok, replay_log) = self.replay.stop();
        assert!(replay_ok, "{replay_log}");
        let names = self.hosts.namespaces.clone();
        drop(self);
        let out = Command::new("ip").args(["netns", "list"]).output().unwrap();
        let listed = String::from_utf8_lossy(&out.stdout);
        for ns in names {
            assert!(!listed.contains(&ns), "namespace {ns} left behind");
        }
    }
}

#[test]
fn a_hub_and_two_actor_hosts_store_every_remote_actor_s_steps_deliver_weights_and_shut_down_clean()
{
    let mut cluster = Cluster::new(2, 5.0);
    let children: Vec<Child> = (0..2)
        .map(|i| cluster.start_host(i, STEPS_PER_ACTOR, 0))
        .collect();
    let total = 4 * STEPS_PER_ACTOR;
    assert!(
        cluster
            .observer
            .wait_stats(Duration::from_secs(90), |s| s.inserts >= total),
        "the replay did not get the {total} remote steps: {:?}\n{}",
        cluster.observer.latest,
        cluster.logs()
    );
    let stats = cluster.observer.latest.unwrap();
    assert_eq!(stats.inserts, total, "every remote step stored once");
    assert_eq!(
        stats.rejected,
        0,
        "no remote step refused\n{}",
        cluster.logs()
    );
    let sampled = cluster.observer.sample(256);
    assert!(sampled.ok());
    assert_eq!(
        actors_in(&sampled),
        BTreeSet::from([0, 1, 2, 3]),
        "a batch holds steps of every actor of both hosts"
    );
    // Weights reached both hosts' actors.
    for i in 0..2 {
        let name = format!("h{i}-weights.out");
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while cluster.read(&name).is_empty() {
            assert!(
                std::time::Instant::now() < deadline,
                "host h{i} got no weights\n{}",
                cluster.logs()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        let got = cluster.read(&name);
        assert!(
            got.contains("weights version=1 parameters=16 first=0"),
            "host h{i}: {got}"
        );
    }
    cluster.shut_down(children);
}

/// Resident memory of process `pid`, in KiB.
fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0)
}

#[test]
fn a_cut_link_holds_the_host_s_actors_back_and_the_steps_flow_again_when_it_returns() {
    // Two actors publish 6000 steps at 500 steps/s each; the link is cut twice: for 2 s (the hub waits:
    // its host timeout, 6 s, outlasts the cut and TCP's retransmission backoff after it)
    // and for 12 s (the hub gives the host up, and the replay truncates the actors' open
    // episodes).
    let mut cluster = Cluster::new(1, 6.0);
    let host = cluster.start_host(0, 6000, 2000);
    let link = cluster.hosts.links[0].clone();
    let inserts = |cluster: &mut Cluster| {
        cluster.observer.wait_turns(2, Duration::from_secs(10));
        cluster.observer.latest.map_or(0, |s| s.inserts)
    };
    cluster.inserts_above(199, "no steps before the cut");
    let pid: u32 = cluster.read("h0-bridge.pid").trim().parse().unwrap();
    // Short cut.
    ip(&["link", "set", &link, "down"]);
    std::thread::sleep(Duration::from_millis(500));
    let during = inserts(&mut cluster);
    let rss_before = rss_kib(pid);
    std::thread::sleep(Duration::from_millis(1500));
    let still = inserts(&mut cluster);
    assert!(
        still <= during + 8,
        "steps got through a cut link: {during} then {still}"
    );
    ip(&["link", "set", &link, "up"]);
    cluster.inserts_above(
        still + 200,
        "the steps did not flow again after a short cut",
    );
    assert!(
        !cluster.read("hub-bridge.log").contains("actor host lost"),
        "a 2 s cut made the hub give the host up\n{}",
        cluster.logs()
    );
    // Long cut: the hub gives the host up; memory on the host stays bounded.
    ip(&["link", "set", &link, "down"]);
    std::thread::sleep(Duration::from_secs(12));
    let rss_during = rss_kib(pid);
    assert!(
        rss_during < rss_before + 64 * 1024,
        "the host bridge grew from {rss_before} KiB to {rss_during} KiB while cut off"
    );
    let before_return = inserts(&mut cluster);
    ip(&["link", "set", &link, "up"]);
    cluster.inserts_above(
        before_return + 200,
        "the steps did not flow again after a long cut",
    );
    assert!(
        cluster.read("hub-bridge.log").contains("actor host lost"),
        "{}",
        cluster.logs()
    );
    // The rest of each cut episode came after its truncation: refused by the replay's
    // episode-order rule, so no episode is stored half-way.
    let episode_order = (0..mmrl_shared::wire::REJECTION_SLOTS)
        .find(|&code| mmrl_shared::validate::Rejection::name_of(code) == "dropped_episode_order")
        .unwrap();
    let latest = cluster.observer.latest.unwrap();
    assert!(
        latest.rejected_by_reason[episode_order] > 0,
        "no step after the truncation was refused: {latest:?}\n{}",
        cluster.logs()
    );
    assert!(
        cluster
            .replay
            .log_text()
            .contains("open episodes end as truncated"),
        "the episodes cut by the partition were not truncated\n{}",
        cluster.logs()
    );
    // Nothing was lost on the way, across both cuts and the links re-established after
    // them: every step the two actors published reached the replay, stored or refused.
    let published = 2 * 6000;
    let reached = cluster.observer.wait_stats(Duration::from_secs(90), |s| {
        s.inserts + s.rejected >= published
    });
    let latest = cluster.observer.latest.unwrap();
    assert!(
        reached && latest.inserts + latest.rejected == published,
        "{published} steps published, {} stored and {} refused: {latest:?}\n{}",
        latest.inserts,
        latest.rejected,
        cluster.logs()
    );
    cluster.shut_down(vec![host]);
}

#[test]
fn a_host_without_a_certificate_of_the_run_s_ca_or_with_another_spec_is_refused_and_the_right_one_joins()
 {
    let run = TestRun::new("tls-refuse");
    let scratch = Scratch::new("tls-refuse");
    let spec = real_size_spec(42).unwrap();
    let spec_path = scratch.0.join("spec.toml");
    mmrl_shared::spec_file::SpecFile::write(&spec, 1, &spec_path).unwrap();
    let certs = scratch.0.join("certs");
    make_certs(&certs, &["hub", "h0"]);
    let stranger = scratch.0.join("stranger");
    make_certs(&stranger, &["h0"]);
    let port = 40_000 + std::process::id() % 20_000;
    let hub_log = scratch.0.join("hub.log");
    let mut hub = Command::new(binary("mmrl-bridge"))
        .args(["hub", "--run-id", &run, "--actors", "2", "--spec"])
        .arg(&spec_path)
        .args(["--listen", &format!("{SECURE}/127.0.0.1:{port}")])
        .args(["--listen", &format!("quic/127.0.0.1:{port}")])
        .args(hub_tls(&certs))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&hub_log).unwrap())
        .spawn()
        .unwrap();
    let host = |endpoint: &str, tls: Option<&Path>| {
        let mut command = Command::new(binary("mmrl-bridge"));
        command
            .args(["host", "--run-id", &run, "--actors", "2", "--host", "h0"])
            .args(["--hello-timeout-s", "4", "--connect", endpoint, "--spec"])
            .arg(&spec_path);
        if let Some(dir) = tls {
            command
                .arg("--tls-ca")
                .arg(dir.join("ca.pem"))
                .arg("--tls-cert")
                .arg(dir.join("h0.pem"))
                .arg("--tls-key")
                .arg(dir.join("h0.key"));
        }
        let out = finish(
            command
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap(),
            Duration::from_secs(60),
        );
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let tls_endpoint = format!("{SECURE}/127.0.0.1:{port}");
    // A certificate of another CA (over Zenoh's TLS and over QUIC), and no certificate at
    // all: none gets the hello.
    for (what, endpoint, tls) in [
        (
            "another CA's certificate",
            tls_endpoint.as_str(),
            Some(stranger.as_path()),
        ),
        (
            "another CA's certificate, over quic/",
            &format!("quic/127.0.0.1:{port}"),
            Some(stranger.as_path()),
        ),
        ("no TLS", &format!("tcp/127.0.0.1:{port}"), None),
    ] {
        let (ok, stderr) = host(endpoint, tls);
        assert!(!ok, "a host with {what} joined: {stderr}");
        assert!(stderr.contains("did not answer"), "{what}: {stderr}");
    }
    assert!(
        hub.try_wait().unwrap().is_none(),
        "the hub bridge died: {}",
        std::fs::read_to_string(&hub_log).unwrap_or_default()
    );
    let hub_text = std::fs::read_to_string(&hub_log).unwrap_or_default();
    assert!(!hub_text.contains("actor host connected"), "{hub_text}");
    // A host of the run's CA but another environment is refused with both specs printed.
    let other_spec = scratch.0.join("other-spec.toml");
    mmrl_shared::spec_file::SpecFile::write(&real_size_spec(41).unwrap(), 1, &other_spec).unwrap();
    let out = finish(
        Command::new(binary("mmrl-bridge"))
            .args(["host", "--run-id", &run, "--actors", "2", "--host", "h0"])
            .args([
                "--hello-timeout-s",
                "20",
                "--connect",
                &tls_endpoint,
                "--spec",
            ])
            .arg(&other_spec)
            .arg("--tls-ca")
            .arg(certs.join("ca.pem"))
            .arg("--tls-cert")
            .arg(certs.join("h0.pem"))
            .arg("--tls-key")
            .arg(certs.join("h0.key"))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
        Duration::from_secs(60),
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("differs from the hub's")
            && stderr.contains("proprio=41")
            && stderr.contains("proprio=42"),
        "{stderr}"
    );
    // The control: the same host with the run's certificate and spec joins.
    let joined_log = scratch.0.join("joined.log");
    let joined = Command::new(binary("mmrl-bridge"))
        .args(["host", "--run-id", &run, "--actors", "2", "--host", "h0"])
        .args(["--connect", &tls_endpoint, "--spec"])
        .arg(&spec_path)
        .arg("--tls-ca")
        .arg(certs.join("ca.pem"))
        .arg("--tls-cert")
        .arg(certs.join("h0.pem"))
        .arg("--tls-key")
        .arg(certs.join("h0.key"))
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&joined_log).unwrap())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while !std::fs::read_to_string(&joined_log)
        .unwrap_or_default()
        .contains("joined the hub")
    {
        assert!(
            std::time::Instant::now() < deadline,
            "a host with the run's certificate did not join: {}",
            std::fs::read_to_string(&joined_log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // SAFETY: kill(2) on our own children's pids.
    unsafe {
        libc::kill(joined.id() as libc::pid_t, libc::SIGTERM);
        libc::kill(hub.id() as libc::pid_t, libc::SIGTERM);
    }
    let (joined_out, hub_out) = (
        finish(joined, Duration::from_secs(30)),
        finish(hub, Duration::from_secs(30)),
    );
    assert!(joined_out.status.success() && hub_out.status.success());
}

#[test]
fn packet_loss_on_the_link_loses_no_step_and_stores_none_twice() {
    let mut cluster = Cluster::new(1, 6.0);
    // 5 % of the packets dropped each way, in the host's namespace (iptables' `statistic`
    // match: this kernel has no `netem` qdisc, so no delay is added).
    for chain in ["INPUT", "OUTPUT"] {
        let rule = [
            "netns",
            "exec",
            &cluster.hosts.namespaces[0],
            "iptables",
            "-A",
            chain,
            "-m",
            "statistic",
            "--mode",
            "random",
            "--probability",
            "0.05",
            "-j",
            "DROP",
        ];
        ip(&rule);
    }
    // Published as fast as they go, the peers fill the host's queues while its outbox
    // waits on a resend, and iceoryx2 then reports some sends delivered to no subscriber
    // (a full used-chunk list, eclipse-iceoryx/iceoryx2#1511): an actor sends those again,
    // and so do these peers (without, 244 of 1 000 were lost at the source in CI).
    cluster.resend = true;
    let host = cluster.start_host(0, 500, 0);
    cluster.assert_stored_once(1000, "a lossy link");
    // The loss was real: the rules dropped packets.
    let counters = Command::new("ip")
        .args(["netns", "exec", &cluster.hosts.namespaces[0]])
        .args(["iptables", "-L", "-v", "-n", "-x"])
        .output()
        .unwrap();
    let dropped: u64 = String::from_utf8_lossy(&counters.stdout)
        .lines()
        .filter(|l| l.contains("DROP") && l.contains("statistic"))
        .filter_map(|l| l.split_whitespace().next()?.parse::<u64>().ok())
        .sum();
    assert!(dropped > 0, "no packet was dropped");
    cluster.shut_down(vec![host]);
}

/// A replay server that is away (not up yet, or restarting) while remote steps reach the
/// hub bridge: the hub holds them and acknowledges none (a send that reached no subscriber
/// is sent again, as an actor's is), so every step is stored once a replay server comes.
/// Before, the hub counted such a send as delivered, acknowledged it, and the host let the
/// steps go: all of them were lost.
#[test]
fn remote_steps_wait_for_a_replay_server_that_is_away_and_are_all_stored_once_it_comes() {
    let mut cluster = Cluster::new(1, 30.0);
    let (stopped, log) = cluster.replay.stop();
    assert!(
        stopped,
        "the first replay server did not stop cleanly: {log}"
    );
    let host = cluster.start_host(0, 500, 0);
    wait_for(
        "the hub bridge to get the host's steps",
        Duration::from_secs(60),
        || {
            cluster
                .read("hub-bridge.log")
                .contains("remote actor joined")
        },
    );
    // Long enough for every step to be lost, had the hub taken a send to no one as done,
    // and for the hub to say that it waits (after its step send timeout, 10 s).
    wait_for(
        "the hub bridge to say that no replay server takes the steps",
        Duration::from_secs(40),
        || {
            cluster
                .read("hub-bridge.log")
                .contains("bridge/no_replay_server")
        },
    );
    let limits = RunLimits {
        actors: 2,
        evaluators: 0,
    };
    cluster.replay = ReplayServer::start(
        &cluster.run,
        &real_size_spec(42).unwrap(),
        limits,
        &cluster.scratch.0,
    );
    cluster.assert_stored_once(1000, "a replay server that came late");
    cluster.shut_down(vec![host]);
}

/// A relay in front of the hub bridge that holds everything it forwards for `delay`, each
/// way: the link's delay, added in user space (this kernel has no `netem` qdisc). Over
/// `tls` a TCP relay (each connection gets its own towards the hub); over `quic` a UDP
/// one (each client address gets its own socket towards the hub, as a NAT would give it).
struct DelayRelay {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    /// Bytes forwarded, both ways.
    forwarded: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

/// Datagrams, or reads of a TCP stream, of up to this size (QUIC's datagrams stay under
/// the path MTU).
const RELAY_CHUNK: usize = 1 << 16;

impl DelayRelay {
    fn start(transport: &str, listen: &str, target: &str, delay: Duration) -> Self {
        let relay = DelayRelay {
            stop: std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false)),
            forwarded: std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0)),
        };
        let target: std::net::SocketAddr = target.parse().unwrap();
        match transport {
            "quic" => relay.start_udp(listen, target, delay),
            "tls" => relay.start_tcp(listen, target, delay),
            other => panic!("no relay for transport {other}"),
        }
        relay
    }

    fn start_udp(&self, listen: &str, target: std::net::SocketAddr, delay: Duration) {
        use std::collections::HashMap;
        use std::net::{SocketAddr, UdpSocket};
        use std::sync::atomic::Ordering;
        let front = UdpSocket::bind(listen).expect("bind the delay relay");
        front
            .set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let (stop, forwarded) = (self.stop.clone(), self.forwarded.clone());
        std::thread::spawn(move || {
            let mut upstreams: HashMap<SocketAddr, Delayed> = HashMap::new();
            let mut buffer = vec![0u8; RELAY_CHUNK];
            while !stop.load(Ordering::Relaxed) {
                let Ok((read, client)) = front.recv_from(&mut buffer) else {
                    continue;
                };
                forwarded.fetch_add(read as u64, Ordering::Relaxed);
                let upstream = upstreams.entry(client).or_insert_with(|| {
                    let back = UdpSocket::bind("0.0.0.0:0").expect("bind towards the hub");
                    back.connect(target).unwrap();
                    back.set_read_timeout(Some(Duration::from_millis(100)))
                        .unwrap();
                    // The hub's answers, back to this client after the delay. A datagram
                    // the kernel refuses is lost, as on a real link.
                    let to_client = front.try_clone().unwrap();
                    let answers = Delayed::start(delay, move |datagram| {
                        to_client.send_to(datagram, client).ok();
                        true
                    });
                    let (reader, stop, forwarded) =
                        (back.try_clone().unwrap(), stop.clone(), forwarded.clone());
                    std::thread::spawn(move || {
                        let mut buffer = vec![0u8; RELAY_CHUNK];
                        while !stop.load(Ordering::Relaxed) {
                            if let Ok(read) = reader.recv(&mut buffer) {
                                forwarded.fetch_add(read as u64, Ordering::Relaxed);
                                answers.send(&buffer[..read]);
                            }
                        }
                    });
                    Delayed::start(delay, move |datagram| {
                        back.send(datagram).ok();
                        true
                    })
                });
                upstream.send(&buffer[..read]);
            }
        });
    }

    fn start_tcp(&self, listen: &str, target: std::net::SocketAddr, delay: Duration) {
        use std::net::{TcpListener, TcpStream};
        use std::sync::atomic::Ordering;
        let front = TcpListener::bind(listen).expect("bind the delay relay");
        front.set_nonblocking(true).unwrap();
        let (stop, forwarded) = (self.stop.clone(), self.forwarded.clone());
        std::thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                let Ok((client, _)) = front.accept() else {
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                };
                client.set_nonblocking(false).unwrap();
                // A hub that is away refuses the connection, and the client's is dropped.
                let Ok(upstream) = TcpStream::connect(target) else {
                    continue;
                };
                for (from, to) in [
                    (client.try_clone().unwrap(), upstream.try_clone().unwrap()),
                    (upstream, client),
                ] {
                    DelayRelay::pipe(from, to, delay, stop.clone(), forwarded.clone());
                }
            }
        });
    }

    /// Forwards what `from` reads to `to`, `delay` later; the end of `from` ends `to`'s
    /// sending side once everything read before it is written.
    fn pipe(
        mut from: std::net::TcpStream,
        to: std::net::TcpStream,
        delay: Duration,
        stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
        forwarded: std::sync::Arc<std::sync::atomic::AtomicU64>,
    ) {
        use std::io::{Read as _, Write as _};
        use std::sync::atomic::Ordering;
        from.set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let mut writer = to;
        let out = Delayed::start(delay, move |chunk| {
            if chunk.is_empty() {
                writer.shutdown(std::net::Shutdown::Write).ok();
                return false;
            }
            writer.write_all(chunk).is_ok()
        });
        std::thread::spawn(move || {
            let mut buffer = vec![0u8; RELAY_CHUNK];
            while !stop.load(Ordering::Relaxed) {
                match from.read(&mut buffer) {
                    Ok(0) => break,
                    Ok(read) => {
                        forwarded.fetch_add(read as u64, Ordering::Relaxed);
                        out.send(&buffer[..read]);
                    }
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                        ) => {}
                    Err(_) => break,
                }
            }
            // The end of the stream, passed on after the delay too.
            out.send(&[]);
        });
    }

    fn forwarded(&self) -> u64 {
        self.forwarded.load(std::sync::atomic::Ordering::Relaxed)
    }
}

impl Drop for DelayRelay {
    fn drop(&mut self) {
        // Every loop reads with a timeout and sees the stop.
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Hands each chunk given to it to `sink` `delay` after it was given, in order, until the
/// sink returns false.
struct Delayed(std::sync::mpsc::Sender<(std::time::Instant, Vec<u8>)>);

impl Delayed {
    fn start(delay: Duration, mut sink: impl FnMut(&[u8]) -> bool + Send + 'static) -> Self {
        let (chunks, held) = std::sync::mpsc::channel::<(std::time::Instant, Vec<u8>)>();
        std::thread::spawn(move || {
            for (read_at, chunk) in held {
                std::thread::sleep(
                    (read_at + delay).saturating_duration_since(std::time::Instant::now()),
                );
                if !sink(&chunk) {
                    break;
                }
            }
        });
        Delayed(chunks)
    }

    fn send(&self, chunk: &[u8]) {
        // The sending thread ends only with the relay, or when its sink refuses.
        self.0
            .send((std::time::Instant::now(), chunk.to_vec()))
            .ok();
    }
}

/// Over `transport`: a 40 ms link each way loses no step, stores none twice, and the hub's
/// latency figures see the delay.
fn a_delayed_link(transport: &'static str) {
    let mut cluster = Cluster::over(transport, 1, 6.0);
    // 40 ms each way: an 80 ms round trip, as between two data centres.
    let delay = Duration::from_millis(40);
    let hub_address = cluster.hosts.addresses[0].0.clone();
    let relay_port = cluster.port + 1;
    let relay = DelayRelay::start(
        transport,
        &format!("{hub_address}:{relay_port}"),
        &format!("{hub_address}:{}", cluster.port),
        delay,
    );
    let host = cluster.start_host_via(0, 500, 500, relay_port);
    cluster.assert_stored_once(1000, &format!("a delayed {transport} link"));
    // Every message crossed the relay once: its latency (the host bridge's first send to
    // the replay holding it) is at least the delay.
    let row = cluster.hosts_row("h0", 1000);
    let p50_ms: f64 = row[2].parse().unwrap();
    let p99_ms: f64 = row[3].parse().unwrap();
    assert!(
        p50_ms >= delay.as_secs_f64() * 1e3 && p99_ms >= p50_ms,
        "latency p50 {p50_ms} ms, p99 {p99_ms} ms over a {delay:?} link: {row:?}"
    );
    // The steps went through the relay (1000 steps of about 21 kB).
    assert!(
        relay.forwarded() > 20_000_000,
        "{} bytes",
        relay.forwarded()
    );
    // Weights reached the host and the shutdown too, through the delay.
    cluster.shut_down(vec![host]);
    drop(relay);
}

#[test]
fn a_delayed_link_loses_no_step_stores_none_twice_and_the_hub_measures_the_delay() {
    a_delayed_link(SECURE);
}

#[test]
fn a_delayed_quic_link_loses_no_step_stores_none_twice_and_the_hub_measures_the_delay() {
    a_delayed_link("quic");
}

/// SIGKILL to process `pid`.
fn kill_hard(pid: u32) {
    // SAFETY: kill(2) on a process this test started.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGKILL);
    }
}

#[test]
fn a_killed_bridge_on_either_side_comes_back_and_the_steps_flow_again() {
    let mut cluster = Cluster::new(1, 6.0);
    let host = cluster.start_host(0, 6000, 2000);
    let before = cluster.inserts_above(200, "no steps at first");
    // The host's bridge, killed: its restart loop (the launcher's part) brings it back.
    let pid: u32 = cluster.read("h0-bridge.pid").trim().parse().unwrap();
    kill_hard(pid);
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while cluster.read("h0-bridge.pid").trim().parse::<u32>().ok() == Some(pid) {
        assert!(
            std::time::Instant::now() < deadline,
            "the host bridge was not restarted"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let after_host =
        cluster.inserts_above(before + 200, "no steps after the host bridge's restart");
    // The hub's bridge, killed and started again: the host finds it again.
    let hub = cluster.hub.take().unwrap();
    kill_hard(hub.id());
    finish(hub, Duration::from_secs(10));
    cluster.hub = Some(cluster.spawn_hub());
    cluster.inserts_above(after_host + 200, "no steps after the hub bridge's restart");
    assert!(
        cluster
            .read("h0-bridge.log")
            .contains("the bridge died; restarting it")
    );
    cluster.shut_down(vec![host]);
}

/// What an actor host of the launcher tests runs in its namespace: a private `/dev/shm`
/// and iceoryx2 root, then the launcher with one actor (`$FIRST` of `$TOTAL`).
const LAUNCHER_HOST_SCRIPT: &str = r#"set -eu
mount -t tmpfs tmpfs /dev/shm
mkdir -p /tmp/iceoryx2
mount -t tmpfs tmpfs /tmp/iceoryx2
exec "$MMRL" "$CONFIG" --role actors --connect "$HUB" --actors 1 \
  --set cluster.actors_total="$TOTAL" --set cluster.first_actor="$FIRST" --set cluster.host="$HOST" \
  --set "cluster.tls_ca=\"$CERTS/ca.pem\"" --set "cluster.tls_cert=\"$CERTS/$HOST.pem\"" \
  --set "cluster.tls_key=\"$CERTS/$HOST.key\"" --set "run.dir=\"$RUNS\"" --set run.id="$RUN"
"#;

/// The launcher tests' run: the test config (real MuJoCo actors, learner, evaluator,
/// replay) with a hub that runs no actor of its own, so every step it trains on came over
/// the link, and one actor host per namespace with one actor each, over mutual TLS.
struct Launchers {
    hosts: Hosts,
    scratch: Scratch,
    config: std::path::PathBuf,
    port: u32,
    /// The test's tag: the runs' ids start with it.
    tag: String,
    hub_id: String,
}

impl Launchers {
    fn new(count: usize, tag: &str) -> Self {
        let hosts = Hosts::new(count);
        let scratch = Scratch::new(tag);
        let mut names = vec!["hub".to_string()];
        names.extend((0..count).map(|i| format!("h{i}")));
        make_certs(
            &scratch.0.join("certs"),
            &names.iter().map(String::as_str).collect::<Vec<_>>(),
        );
        Launchers {
            hosts,
            scratch,
            config: Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/test.toml"),
            port: 30_000 + std::process::id() % 20_000,
            tag: tag.to_string(),
            hub_id: format!("{tag}-hub-{}", std::process::id()),
        }
    }

    fn endpoint(&self, host: usize) -> String {
        format!("{SECURE}/{}:{}", self.hosts.addresses[host].0, self.port)
    }

    /// The hub's run directory.
    fn hub_dir(&self) -> std::path::PathBuf {
        self.scratch.0.join("hub").join(&self.hub_id)
    }

    /// Host `host`'s run id (the hub's id is not part of it: [`pids_with`] tells the
    /// hub's processes by theirs).
    fn host_id(&self, host: usize) -> String {
        format!("{}-h{host}-{}", self.tag, std::process::id())
    }

    /// Host `host`'s run directory.
    fn host_dir(&self, host: usize) -> std::path::PathBuf {
        self.scratch
            .0
            .join(format!("h{host}"))
            .join(self.host_id(host))
    }

    /// The hub's launcher (`--role hub`), with `extra` overrides.
    fn hub(&self, extra: &[&str]) -> Command {
        let set = |key: &str, value: String| ["--set".to_string(), format!("{key}={value}")];
        let quoted = |path: &Path| format!("{:?}", path.display().to_string());
        let certs = self.scratch.0.join("certs");
        let listen: Vec<String> = (0..self.hosts.namespaces.len())
            .map(|i| self.endpoint(i))
            .collect();
        let args: Vec<String> = [
            set("run.actors", "0".into()),
            set("cluster.actors_total", listen.len().to_string()),
            set("cluster.listen", format!("{listen:?}")),
            set("cluster.tls_ca", quoted(&certs.join("ca.pem"))),
            set("cluster.tls_cert", quoted(&certs.join("hub.pem"))),
            set("cluster.tls_key", quoted(&certs.join("hub.key"))),
            set("run.dir", quoted(&self.scratch.0.join("hub"))),
            set("run.id", format!("{:?}", self.hub_id)),
        ]
        .concat();
        let mut command = Command::new(binary("mmrl"));
        command
            .arg(&self.config)
            .args(["--role", "hub"])
            .args(args)
            .args(extra.iter().flat_map(|kv| ["--set", kv]));
        command
    }

    /// Actor host `host`'s launcher, in its namespace.
    fn start_host(&self, host: usize) -> Child {
        Command::new("ip")
            .args(["netns", "exec", &self.hosts.namespaces[host], "sh", "-c"])
            .arg(LAUNCHER_HOST_SCRIPT)
            .env("MMRL", binary("mmrl"))
            .env("CONFIG", &self.config)
            .env("HUB", self.endpoint(host))
            .env("CERTS", self.scratch.0.join("certs"))
            .env("HOST", format!("h{host}"))
            .env("FIRST", host.to_string())
            .env("TOTAL", self.hosts.namespaces.len().to_string())
            .env("RUNS", self.scratch.0.join(format!("h{host}")))
            .env("RUN", self.host_id(host))
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }

    /// The bridges' logs, for a failed assertion.
    fn bridge_logs(&self) -> String {
        let read = |dir: std::path::PathBuf| {
            std::fs::read_to_string(dir.join("logs/bridge.log")).unwrap_or_default()
        };
        let mut text = format!("hub bridge:\n{}\n", read(self.hub_dir()));
        for host in 0..self.hosts.namespaces.len() {
            text += &format!("h{host} bridge:\n{}\n", read(self.host_dir(host)));
        }
        text
    }

    /// Asserts that nothing is left running in any actor host's namespace.
    fn assert_namespaces_empty(&self) {
        for ns in &self.hosts.namespaces {
            let left = Command::new("ip")
                .args(["netns", "pids", ns])
                .output()
                .unwrap();
            assert!(
                left.stdout.is_empty(),
                "processes left in {ns}: {}",
                String::from_utf8_lossy(&left.stdout)
            );
        }
    }
}

/// A finished launcher's stdout and stderr.
fn output_text(out: &std::process::Output) -> String {
    format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// A count from the summary line of a launcher's output (`env steps N | updates M …`).
fn summary_count(text: &str, key: &str) -> Option<u64> {
    let line = text
        .lines()
        .find(|l| l.starts_with("env steps ") && l.contains(" | updates "))?;
    let after = line.split(key).nth(1)?.trim_start();
    after.split_whitespace().next()?.parse().ok()
}

/// The cells of the hub summary's row for actor host `host` (`| h0 | steps | … |`).
fn host_row(text: &str, host: &str) -> Option<Vec<String>> {
    let row = text
        .lines()
        .find(|l| l.starts_with(&format!("| {host} |")))?;
    Some(row.split('|').map(|c| c.trim().to_string()).collect())
}

#[test]
fn the_launcher_runs_a_hub_and_an_actor_host_to_the_run_s_end() {
    let launchers = Launchers::new(1, "lh");
    let hub = launchers
        .hub(&[])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let host = launchers.start_host(0);
    let hub_out = finish(hub, Duration::from_secs(300));
    let host_out = finish(host, Duration::from_secs(60));
    let (hub_text, host_text) = (output_text(&hub_out), output_text(&host_out));
    let both = format!(
        "hub:\n{hub_text}\nactor host:\n{host_text}\n{}",
        launchers.bridge_logs()
    );
    assert!(hub_out.status.success(), "{both}");
    assert!(host_out.status.success(), "{both}");
    // The hub trained on the remote actor's steps (it has none of its own) to the end of
    // the run, and lists the host with at least every step the replay stored.
    assert!(
        hub_text.contains("mmrl: stopping: the learner finished its updates"),
        "{both}"
    );
    let count = |text: &str, key: &str| {
        summary_count(text, key).unwrap_or_else(|| panic!("no summary line\n{both}"))
    };
    let hub_steps = count(&hub_text, "env steps");
    assert!(hub_steps > 0 && count(&hub_text, "updates") > 0, "{both}");
    let row = host_row(&hub_text, "h0")
        .unwrap_or_else(|| panic!("the hub's summary lists no actor host h0\n{both}"));
    let steps: u64 = row[2].parse().unwrap();
    assert!(steps >= hub_steps, "{row:?}\n{both}");
    let latency_ms = |column: usize| -> f64 {
        row[column]
            .parse()
            .unwrap_or_else(|_| panic!("no latency in {row:?}\n{both}"))
    };
    assert!(
        latency_ms(4) > 0.0 && latency_ms(5) >= latency_ms(4),
        "{row:?}"
    );
    // The host followed the run's env-step count (the hub's replay stats reach it).
    let host_steps = count(&host_text, "env steps");
    assert!(
        host_steps * 10 >= hub_steps * 9,
        "the actor host saw {host_steps} env steps, the hub {hub_steps}\n{both}"
    );
    // The actor host ended with the hub, and cleanly.
    assert!(
        host_text.contains("stopping: the hub ended the run"),
        "{both}"
    );
    launchers.assert_namespaces_empty();
}

/// Pids of the processes whose command line holds `word`.
fn pids_with(word: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|n| n.parse().ok()) else {
            continue;
        };
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        if String::from_utf8_lossy(&cmdline).contains(word) {
            pids.push(pid);
        }
    }
    pids
}

/// The weights each actor of an actor host loaded, in order: `(learner_start, version)`
/// from its log's "loaded policy weights" lines, one list per actor log.
fn loaded_versions(run_dir: &Path) -> Vec<Vec<(u32, u64)>> {
    let mut loaded = Vec::new();
    for entry in std::fs::read_dir(run_dir.join("logs")).unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        if !(name.starts_with("actor-") && name.ends_with(".log")) {
            continue;
        }
        let mut actor = Vec::new();
        for line in read_plain(&entry.path()).lines() {
            if let Some(rest) = line.split("loaded policy weights").nth(1) {
                let field = |key: &str| {
                    rest.split(&format!("{key}="))
                        .nth(1)
                        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
                        .unwrap_or(0)
                };
                actor.push((field("learner_start") as u32, field("version")));
            }
        }
        loaded.push(actor);
    }
    loaded
}

/// The newest weights version an actor host's actors loaded.
fn newest_loaded_version(run_dir: &Path) -> u64 {
    loaded_versions(run_dir)
        .into_iter()
        .flatten()
        .map(|(_, version)| version)
        .max()
        .unwrap_or(0)
}

#[test]
fn a_restarted_hub_resumes_from_its_checkpoint_and_every_actor_host_finds_it_again() {
    // A hub whose launcher dies hard (SIGKILL: its processes go with it on the parent-death
    // signal, the replay and the learner writing their last checkpoints) while two actor
    // hosts step; then `mmrl --resume` on the hub's run directory.
    let launchers = Launchers::new(2, "rh");
    // Only the learner's updates end the hub (the test config's env-step budget could end
    // it, under load, before the kill).
    let budget = [
        "learner.run.max_updates=500",
        "run.max_env_steps=10000000",
        "run.max_seconds=600",
    ];
    let hub_log = |launch: u32| launchers.scratch.0.join(format!("hub-{launch}.out"));
    let to_file = |path: std::path::PathBuf| std::fs::File::create(path).unwrap();
    let mut first = launchers
        .hub(&budget)
        .stdout(to_file(hub_log(1)))
        .stderr(to_file(launchers.scratch.0.join("hub-1.err")))
        .spawn()
        .unwrap();
    let mut hosts: Vec<Child> = (0..2).map(|i| launchers.start_host(i)).collect();
    let dir = launchers.hub_dir();
    let hosts_listed = |text: &str, host: &str| {
        text.lines().any(|l| {
            let cells: Vec<&str> = l.split('\t').collect();
            cells[0] == host && cells.get(1).and_then(|c| c.parse::<u64>().ok()) > Some(0)
        })
    };
    wait_for_all(
        Duration::from_secs(240),
        || {
            if let Some(status) = first.try_wait().map_err(|e| e.to_string())? {
                return Err(format!(
                    "the hub's launcher ended before the kill: {status}"
                ));
            }
            let listed = std::fs::read_to_string(dir.join("hosts.tsv")).unwrap_or_default();
            Ok(vec![
                (
                    "150 updates",
                    last_csv_value(&dir.join("metrics.csv"), "train/update").unwrap_or(0.0)
                        >= 150.0,
                ),
                ("steps from h0", hosts_listed(&listed, "h0")),
                ("steps from h1", hosts_listed(&listed, "h1")),
                (
                    "a replay checkpoint",
                    read_plain(&dir.join("logs/replay.log")).contains("replay checkpoint written"),
                ),
            ])
        },
        || {
            let tail = |path: std::path::PathBuf| {
                let text = read_plain(&path);
                let lines: Vec<&str> = text.lines().collect();
                let from = lines.len().saturating_sub(40);
                format!("--- {} ---\n{}\n", path.display(), lines[from..].join("\n"))
            };
            let mut text = String::new();
            for path in [
                hub_log(1),
                launchers.scratch.0.join("hub-1.err"),
                dir.join("hosts.tsv"),
                dir.join("logs/replay.log"),
                dir.join("logs/learner.log"),
            ] {
                text += &tail(path);
            }
            text + &launchers.bridge_logs()
        },
    );
    let versions_before: Vec<u64> = (0..2)
        .map(|i| newest_loaded_version(&launchers.host_dir(i)))
        .collect();
    assert!(
        versions_before.iter().all(|&v| v > 0),
        "no host had learned weights before the hub's end: {versions_before:?}"
    );
    kill_hard(first.id());
    first.wait().unwrap();
    wait_for("the hub's processes gone", Duration::from_secs(60), || {
        pids_with(&launchers.hub_id).is_empty()
    });
    // The actor hosts wait for the hub: their launchers are still running.
    std::thread::sleep(Duration::from_secs(2));
    for (i, host) in hosts.iter_mut().enumerate() {
        assert!(
            host.try_wait().unwrap().is_none(),
            "actor host h{i} ended while the hub was down\n{}",
            launchers.bridge_logs()
        );
    }
    // The run's own config (its role, links and certificates included) comes from its
    // directory.
    // The resumed hub runs long enough for both hosts to find it: a Zenoh client tries
    // again after 1, 2, 4, 4, ... s, so a host can take several seconds, while the 350
    // updates left of the first budget take about 5 s.
    let resumed_budget = [
        "learner.run.max_updates=1500",
        "run.max_env_steps=10000000",
        "run.max_seconds=600",
    ];
    let second = Command::new(binary("mmrl"))
        .arg("--resume")
        .arg(&dir)
        .args(resumed_budget.iter().flat_map(|kv| ["--set", kv]))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let hub_out = finish(second, Duration::from_secs(300));
    let hub_text = output_text(&hub_out);
    let host_outs: Vec<(bool, std::process::Output)> = hosts
        .into_iter()
        .map(|h| finish_within(h, Duration::from_secs(60)))
        .collect();
    let host_texts: Vec<String> = host_outs.iter().map(|(_, out)| output_text(out)).collect();
    let all = format!(
        "hub, first launch:\n{}\n{}\nhub, resumed:\n{hub_text}\nh0:\n{}\nh1:\n{}\n{}",
        std::fs::read_to_string(hub_log(1)).unwrap_or_default(),
        std::fs::read_to_string(launchers.scratch.0.join("hub-1.err")).unwrap_or_default(),
        host_texts[0],
        host_texts[1],
        launchers.bridge_logs()
    );
    assert!(hub_out.status.success(), "{all}");
    assert!(hub_text.contains("mmrl: resuming (launch 2)"), "{all}");
    assert!(
        hub_text.contains("mmrl: stopping: the learner finished its updates"),
        "{all}"
    );
    // The resumed replay restored its checkpoint, and the learner its own.
    assert!(
        read_plain(&dir.join("logs/replay.log")).contains("restored replay checkpoint"),
        "{all}"
    );
    assert!(
        read_plain(&dir.join("logs/learner.log")).contains("resumed"),
        "{all}"
    );
    for host in 0..2 {
        let name = format!("h{host}");
        // Found again: the resumed hub's bridge passed on steps of every host ...
        let row = host_row(&hub_text, &name)
            .unwrap_or_else(|| panic!("the resumed hub lists no {name}\n{all}"));
        assert!(row[2].parse::<u64>().unwrap() > 0, "{row:?}\n{all}");
        // ... and every host got the resumed learner's weights, newer than before: its
        // second start's (the first version it loads may carry a number the first start
        // had published too).
        let after = newest_loaded_version(&launchers.host_dir(host));
        assert!(
            after > versions_before[host],
            "{name}'s actor loaded version {after}, {} before the hub's end\n{all}",
            versions_before[host]
        );
        for loaded in loaded_versions(&launchers.host_dir(host)) {
            let starts: Vec<u32> = loaded.iter().map(|&(start, _)| start).collect();
            assert!(
                starts.contains(&1) && starts.contains(&2) && starts.is_sorted(),
                "{name}'s actor loaded weights of learner starts {starts:?}, not 1 then 2\n{all}"
            );
        }
        let (in_time, out) = &host_outs[host];
        assert!(
            *in_time
                && out.status.success()
                && host_texts[host].contains("stopping: the hub ended the run"),
            "{name} did not end with the hub (in time: {in_time})\n{all}"
        );
    }
    // Every stored window is valid: the episodes cut by the hub's end were closed, none
    // stored half-way.
    assert_replay_consistent(&dir);
    launchers.assert_namespaces_empty();
}
