//! One run over several "hosts" on this machine: the hub (a real replay server and
//! `mmrl-bridge hub`) in the test's own namespaces, and two actor hosts, each in a network
//! namespace of its own joined to the hub by a veth pair, with its own `/dev/shm` and
//! iceoryx2 root (tmpfs mounts in the namespace's private mount table), so no host can see
//! another's shared memory. On each actor host `mmrl-bridge host` and two real publisher
//! processes (`ipc-peer publish`, as actors `actor-<a>`) and one that waits for weights
//! as an actor does. The link is TLS with mutual authentication (certificates made by
//! `deploy/make-certs.sh` for the test); a peer without a certificate of the run's CA is
//! refused. The test makes the namespaces and links itself, on addresses of its own, and
//! removes them. Needs root (network namespaces), as CI has.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use mmrl_shared::ipc::{RunLimits, ServicePorts as _};
use mmrl_shared::wire::{SCHEMA_VERSION, WeightsHeader};
use mmrl_tests::real_size_spec;

use crate::support::{Observer, PEER, ReplayServer, Scratch, TestRun, binary, finish};

/// Steps each remote actor publishes.
const STEPS_PER_ACTOR: u64 = 300;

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
/// root: its bridge, two publishing actors, and a process that waits for weights. Exits
/// non-zero if any of them fails.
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
"$PEER" publish --run "$RUN" --actor "$A" --count "$STEPS" --sleep-us "$SLEEP_US" --node "actor-$A" --linger-ms 3000 &
first=$!
"$PEER" publish --run "$RUN" --actor "$B" --count "$STEPS" --sleep-us "$SLEEP_US" --node "actor-$B" --linger-ms 3000 &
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
    observer: Observer,
    replay: ReplayServer,
    hub: Option<Child>,
    host_timeout_s: f64,
    port: u32,
    spec_path: std::path::PathBuf,
    scratch: Scratch,
    run: TestRun,
    // Dropped last: the namespaces and links.
    hosts: Hosts,
}

impl Cluster {
    fn new(count: usize, host_timeout_s: f64) -> Self {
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
            observer,
            replay,
            hub: None,
            host_timeout_s,
            port,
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
            hub.args(["--listen", &format!("tls/{address}:{}", self.port)]);
        }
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
                format!("tls/{}:{}", self.hosts.addresses[index].0, self.port),
            )
            .env("HOST", format!("h{index}"))
            .env("CERTS", dir.join("certs"))
            .env("A", a.to_string())
            .env("B", b.to_string())
            .env("STEPS", steps.to_string())
            .env("SLEEP_US", sleep_us.to_string())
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
        .args(["--listen", &format!("tls/127.0.0.1:{port}")])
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
    let tls_endpoint = format!("tls/127.0.0.1:{port}");
    // A certificate of another CA, and no certificate at all: neither gets the hello.
    for (what, endpoint, tls) in [
        (
            "another CA's certificate",
            tls_endpoint.as_str(),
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
    let host = cluster.start_host(0, 500, 0);
    assert!(
        cluster
            .observer
            .wait_stats(Duration::from_secs(120), |s| s.inserts >= 1000),
        "the steps did not all arrive over a lossy link: {:?}\n{}",
        cluster.observer.latest,
        cluster.logs()
    );
    cluster.observer.wait_turns(5, Duration::from_secs(10));
    let stats = cluster.observer.latest.unwrap();
    assert_eq!(stats.inserts, 1000, "a step stored twice or lost");
    assert_eq!(stats.rejected, 0, "{}", cluster.logs());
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

/// What the actor host of [`the_launcher_runs_a_hub_and_an_actor_host_to_the_run_s_end`]
/// runs in its namespace: a private `/dev/shm` and iceoryx2 root, then the launcher.
const LAUNCHER_HOST_SCRIPT: &str = r#"set -eu
mount -t tmpfs tmpfs /dev/shm
mkdir -p /tmp/iceoryx2
mount -t tmpfs tmpfs /tmp/iceoryx2
exec "$MMRL" "$CONFIG" --role actors --connect "$HUB" --actors 1 \
  --set cluster.actors_total=1 --set cluster.host=h0 \
  --set "cluster.tls_ca=\"$CERTS/ca.pem\"" --set "cluster.tls_cert=\"$CERTS/h0.pem\"" \
  --set "cluster.tls_key=\"$CERTS/h0.key\"" --set "run.dir=\"$RUNS\"" --set run.id="$RUN"
"#;

#[test]
fn the_launcher_runs_a_hub_and_an_actor_host_to_the_run_s_end() {
    // The test config's run (real MuJoCo actor, learner, evaluator, replay), with its one
    // actor on another host: the hub runs none of its own, so every step it trains on came
    // over the link.
    let hosts = Hosts::new(1);
    let scratch = Scratch::new("launcher-hosts");
    let certs = scratch.0.join("certs");
    make_certs(&certs, &["hub", "h0"]);
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/configs/test.toml");
    let endpoint = format!(
        "tls/{}:{}",
        hosts.addresses[0].0,
        30_000 + std::process::id() % 20_000
    );
    let set = |key: &str, value: String| ["--set".to_string(), format!("{key}={value}")];
    let quoted = |path: &Path| format!("{:?}", path.display().to_string());
    let hub_args: Vec<String> = [
        set("run.actors", "0".into()),
        set("cluster.actors_total", "1".into()),
        set("cluster.listen", format!("[{endpoint:?}]")),
        set("cluster.tls_ca", quoted(&certs.join("ca.pem"))),
        set("cluster.tls_cert", quoted(&certs.join("hub.pem"))),
        set("cluster.tls_key", quoted(&certs.join("hub.key"))),
        set("run.dir", quoted(&scratch.0.join("hub"))),
        set("run.id", format!("\"lh-hub-{}\"", std::process::id())),
    ]
    .concat();
    let hub = Command::new(binary("mmrl"))
        .arg(&config)
        .args(["--role", "hub"])
        .args(&hub_args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let host = Command::new("ip")
        .args(["netns", "exec", &hosts.namespaces[0], "sh", "-c"])
        .arg(LAUNCHER_HOST_SCRIPT)
        .env("MMRL", binary("mmrl"))
        .env("CONFIG", &config)
        .env("HUB", &endpoint)
        .env("CERTS", &certs)
        .env("RUNS", scratch.0.join("h0"))
        .env("RUN", format!("lh-h0-{}", std::process::id()))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let hub_out = finish(hub, Duration::from_secs(300));
    let host_out = finish(host, Duration::from_secs(60));
    let text = |out: &std::process::Output| {
        format!(
            "{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    };
    let (hub_text, host_text) = (text(&hub_out), text(&host_out));
    let bridge_log = |side: &str, id: String| {
        std::fs::read_to_string(scratch.0.join(side).join(id).join("logs/bridge.log"))
            .unwrap_or_default()
    };
    let pid = std::process::id();
    let both = format!(
        "hub:\n{hub_text}\nactor host:\n{host_text}\nhub bridge:\n{}\nhost bridge:\n{}",
        bridge_log("hub", format!("lh-hub-{pid}")),
        bridge_log("h0", format!("lh-h0-{pid}"))
    );
    assert!(hub_out.status.success(), "{both}");
    assert!(host_out.status.success(), "{both}");
    // The hub trained on the remote actor's steps (it has none of its own) to the end of
    // the run, and lists the host with at least every step the replay stored.
    assert!(
        hub_text.contains("mmrl: stopping: the learner finished its updates"),
        "{both}"
    );
    let summary_count = |text: &str, key: &str| -> u64 {
        let line = text
            .lines()
            .find(|l| l.starts_with("env steps ") && l.contains(" | updates "))
            .unwrap_or_else(|| panic!("no summary line\n{both}"));
        let after = line.split(key).nth(1).unwrap().trim_start();
        after.split_whitespace().next().unwrap().parse().unwrap()
    };
    let hub_steps = summary_count(&hub_text, "env steps");
    assert!(
        hub_steps > 0 && summary_count(&hub_text, "updates") > 0,
        "{both}"
    );
    let row = hub_text
        .lines()
        .find(|l| l.starts_with("| h0 |"))
        .unwrap_or_else(|| panic!("the hub's summary lists no actor host h0\n{both}"));
    let steps: u64 = row.split('|').nth(2).unwrap().trim().parse().unwrap();
    assert!(steps >= hub_steps, "{row}\n{both}");
    let latency_ms = |column: usize| -> f64 {
        let cell = row.split('|').nth(column).unwrap().trim();
        cell.parse()
            .unwrap_or_else(|_| panic!("no latency in {row}\n{both}"))
    };
    assert!(
        latency_ms(4) > 0.0 && latency_ms(5) >= latency_ms(4),
        "{row}"
    );
    // The host followed the run's env-step count (the hub's replay stats reach it).
    let host_steps = summary_count(&host_text, "env steps");
    assert!(
        host_steps * 10 >= hub_steps * 9,
        "the actor host saw {host_steps} env steps, the hub {hub_steps}\n{both}"
    );
    // The actor host ended with the hub, and cleanly.
    assert!(
        host_text.contains("stopping: the hub ended the run"),
        "{both}"
    );
    let left = Command::new("ip")
        .args(["netns", "pids", &hosts.namespaces[0]])
        .output()
        .unwrap();
    assert!(
        left.stdout.is_empty(),
        "processes left in the actor host's namespace: {}",
        String::from_utf8_lossy(&left.stdout)
    );
}
