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

use mmrl_shared::ipc::RunLimits;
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
        let subnet = 100 + std::process::id() % 150;
        let mut hosts = Hosts {
            namespaces: Vec::new(),
            links: Vec::new(),
            addresses: Vec::new(),
        };
        for i in 0..count {
            let ns = format!("mmrl-{tag}-h{i}");
            let (outer, inner) = (format!("mv{tag}h{i}a"), format!("mv{tag}h{i}b"));
            let hub = format!("10.231.{subnet}.{}", 4 * i + 1);
            let host = format!("10.231.{subnet}.{}", 4 * i + 2);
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
"$BRIDGE" host --run-id "$RUN" --spec "$SPEC" --connect "$HUB" --host "$HOST" --actors 2 \
  --tls-ca "$CERTS/ca.pem" --tls-cert "$CERTS/$HOST.pem" --tls-key "$CERTS/$HOST.key" 2> "$LOG" &
bridge=$!
"$PEER" publish --run "$RUN" --actor "$A" --count "$STEPS" --node "actor-$A" --linger-ms 3000 &
first=$!
"$PEER" publish --run "$RUN" --actor "$B" --count "$STEPS" --node "actor-$B" --linger-ms 3000 &
second=$!
"$PEER" await-weights --run "$RUN" --version 1 --timeout-s 60 > "$WEIGHTS"
wait $first
wait $second
# The peers are gone: nothing of the run's but the bridge is left in this namespace.
wait $bridge
"#;

fn start_host(ns: &str, run: &str, spec: &Path, hub: &str, index: usize, dir: &Path) -> Child {
    let (a, b) = (2 * index as u32, 2 * index as u32 + 1);
    Command::new("ip")
        .args(["netns", "exec", ns, "sh", "-c", HOST_SCRIPT])
        .env("BRIDGE", binary("mmrl-bridge"))
        .env("PEER", PEER)
        .env("RUN", run)
        .env("SPEC", spec)
        .env("HUB", hub)
        .env("HOST", format!("h{index}"))
        .env("CERTS", dir.join("certs"))
        .env("A", a.to_string())
        .env("B", b.to_string())
        .env("STEPS", STEPS_PER_ACTOR.to_string())
        .env("LOG", dir.join(format!("h{index}-bridge.log")))
        .env("WEIGHTS", dir.join(format!("h{index}-weights.out")))
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn an actor host")
}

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

#[test]
fn a_hub_and_two_actor_hosts_store_every_remote_actor_s_steps_deliver_weights_and_shut_down_clean()
{
    let hosts = Hosts::new(2);
    let run = TestRun::new("hosts");
    let scratch = Scratch::new("hosts");
    let spec = real_size_spec(42).unwrap();
    let limits = RunLimits {
        actors: 4,
        evaluators: 0,
    };
    let mut replay = ReplayServer::start(&run, &spec, limits, &scratch.0);
    let spec_path = scratch.0.join(format!("{}-spec.toml", &*run));
    let port = 20_000 + std::process::id() % 20_000;
    let certs = scratch.0.join("certs");
    make_certs(&certs, &["hub", "h0", "h1"]);
    let hub_log = scratch.0.join("hub-bridge.log");
    let mut hub = Command::new(binary("mmrl-bridge"));
    hub.args(["hub", "--run-id", &run, "--actors", "4", "--spec"])
        .arg(&spec_path);
    for (address, _) in &hosts.addresses {
        hub.args(["--listen", &format!("tls/{address}:{port}")]);
    }
    hub.args(hub_tls(&certs));
    let hub = hub
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&hub_log).unwrap())
        .spawn()
        .expect("spawn the hub bridge");
    let mut observer = Observer::join(&run, spec, limits);
    // The test plays the learner: one weights version, before any host has joined (a host
    // gets it with the hub's hello).
    let weights = observer.ipc.weights_publisher(16).unwrap();
    let values: Vec<f32> = (0..16).map(|i| i as f32 * 0.5).collect();
    let header = WeightsHeader {
        schema_version: SCHEMA_VERSION,
        version: 1,
        parameter_count: 16,
        env_layout_hash: observer.spec.layout_hash,
        ..Default::default()
    };
    std::thread::sleep(Duration::from_millis(500));
    weights.publish(&header, &values).unwrap();
    let children: Vec<Child> = hosts
        .namespaces
        .iter()
        .enumerate()
        .map(|(i, ns)| {
            let hub = format!("tls/{}:{port}", hosts.addresses[i].0);
            start_host(ns, &run, &spec_path, &hub, i, &scratch.0)
        })
        .collect();
    let logs = || {
        let read = |name: &str| std::fs::read_to_string(scratch.0.join(name)).unwrap_or_default();
        format!(
            "hub bridge:\n{}\nh0 bridge:\n{}\nh1 bridge:\n{}\nreplay:\n{}",
            read("hub-bridge.log"),
            read("h0-bridge.log"),
            read("h1-bridge.log"),
            replay.log_text()
        )
    };
    let total = 4 * STEPS_PER_ACTOR;
    assert!(
        observer.wait_stats(Duration::from_secs(90), |s| s.inserts >= total),
        "the replay did not get the {total} remote steps: {:?}\n{}",
        observer.latest,
        logs()
    );
    let stats = observer.latest.unwrap();
    assert_eq!(stats.inserts, total, "every remote step stored once");
    assert_eq!(stats.rejected, 0, "no remote step refused\n{}", logs());
    let sampled = observer.sample(256);
    assert!(sampled.ok());
    assert_eq!(
        actors_in(&sampled),
        BTreeSet::from([0, 1, 2, 3]),
        "a batch holds steps of every actor of both hosts"
    );
    // Weights reached both hosts' actors.
    for i in 0..2 {
        let path = scratch.0.join(format!("h{i}-weights.out"));
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while std::fs::read_to_string(&path)
            .unwrap_or_default()
            .is_empty()
        {
            assert!(
                std::time::Instant::now() < deadline,
                "host h{i} got no weights\n{}",
                logs()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        let got = std::fs::read_to_string(&path).unwrap();
        assert!(
            got.contains("weights version=1 parameters=16 first=0"),
            "host h{i}: {got}"
        );
    }
    // The run's shutdown reaches every host: their bridges and scripts end cleanly.
    observer.ipc.control_notifier().unwrap().shutdown().unwrap();
    let hub_out = finish(hub, Duration::from_secs(30));
    assert!(hub_out.status.success(), "hub bridge: {}", logs());
    for (i, child) in children.into_iter().enumerate() {
        let out = finish(child, Duration::from_secs(60));
        assert!(
            out.status.success(),
            "actor host h{i} did not end cleanly: {}\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
            logs()
        );
    }
    let (replay_ok, replay_log) = replay.stop();
    assert!(replay_ok, "{replay_log}");
    drop(observer);
    let names = hosts.namespaces.clone();
    drop(hosts);
    let out = Command::new("ip").args(["netns", "list"]).output().unwrap();
    let listed = String::from_utf8_lossy(&out.stdout);
    for ns in names {
        assert!(!listed.contains(&ns), "namespace {ns} left behind");
    }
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
