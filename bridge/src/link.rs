//! The Zenoh side of the bridge: the key expressions of a run and the session settings of
//! each role.
//!
//! The hub listens on the endpoints it is given and nowhere else (`tcp/127.0.0.1:7447`
//! unless configured); an actor host is a Zenoh client that connects to the hub and
//! listens on nothing. Multicast and gossip scouting are off, so no socket is opened that
//! the config does not name. With [`Tls`] the link is authenticated both ways: each side
//! presents a certificate signed by the run's CA and refuses a peer without one.
//!
//! The authenticated link is `tls/…` (TLS 1.3 over TCP) or `quic/…` (QUIC: TLS 1.3 inside,
//! over UDP). `tls/` is the one to use: on this machine it carries about twice QUIC's steps/s
//! (`deploy/bench.sh multihost`). It runs on a patched zenoh-link-tls
//! (`bridge/vendor/zenoh-link-tls`): upstream 1.10.2 reads and writes a link's one rustls
//! connection from two tasks at once (eclipse-zenoh/zenoh#2557), which lost and corrupted
//! messages under load ([`tests::a_tls_link_carries_heavy_traffic_both_ways_at_once_intact`]
//! fails on it).

use std::path::PathBuf;

use zenoh::Wait as _;

pub use mmrl_shared::config::cluster::DEFAULT_LISTEN;

/// The key expressions of run `run_id`.
#[derive(Debug, Clone)]
pub struct Keys {
    run_id: String,
}

impl Keys {
    /// The keys of run `run_id` (a checked run id: `[A-Za-z0-9_-]`, no key-expression
    /// wildcards).
    pub fn new(run_id: &str) -> Self {
        Keys {
            run_id: run_id.to_string(),
        }
    }

    /// The keys of link `link_name` (`--link-name`), or of run `run_id` when none is given;
    /// refuses a name that is not `[A-Za-z0-9_-]`.
    pub fn for_link(link_name: Option<&str>, run_id: &str) -> anyhow::Result<Self> {
        let name = link_name.unwrap_or(run_id);
        mmrl_shared::ipc::check_run_id(name)
            .map_err(|e| anyhow::anyhow!("--link-name {name:?}: {e}"))?;
        Ok(Keys::new(name))
    }

    /// What actor host `host` sends the hub ([`crate::codec::Up`]).
    pub fn up(&self, host: &str) -> String {
        format!("mmrl/{}/up/{host}", self.run_id)
    }

    /// Every actor host's [`Keys::up`].
    pub fn up_any(&self) -> String {
        format!("mmrl/{}/up/*", self.run_id)
    }

    /// The hub's acknowledgements of actor host `host`'s steps ([`crate::reliable::Ack`]).
    pub fn ack(&self, host: &str) -> String {
        format!("mmrl/{}/ack/{host}", self.run_id)
    }

    /// What the hub sends every actor host ([`crate::codec::Down`]).
    pub fn down(&self) -> String {
        format!("mmrl/{}/down", self.run_id)
    }

    /// The hub's queryable, for a host that joins or reconnects: [`Keys::hello_spec`] and
    /// [`Keys::hello_weights`] (one key each: Zenoh consolidates replies per key).
    pub fn hello(&self) -> String {
        format!("mmrl/{}/hello/*", self.run_id)
    }

    /// The hub's reply with the run's spec ([`crate::codec::Hello`]).
    pub fn hello_spec(&self) -> String {
        format!("mmrl/{}/hello/spec", self.run_id)
    }

    /// The hub's reply with the newest weights ([`crate::codec::Down::Weights`]).
    pub fn hello_weights(&self) -> String {
        format!("mmrl/{}/hello/weights", self.run_id)
    }

    /// The host name at the end of an [`Keys::up`] key.
    pub fn host_of<'k>(&self, key: &'k str) -> Option<&'k str> {
        key.strip_prefix(&format!("mmrl/{}/up/", self.run_id))
            .filter(|host| !host.is_empty() && !host.contains('/'))
    }
}

/// The files of a mutually authenticated TLS link (made by `deploy/make-certs.sh`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tls {
    /// The run's CA certificate: a peer's certificate must be signed by it.
    pub ca: PathBuf,
    /// This side's certificate (signed by the CA).
    pub certificate: PathBuf,
    /// This side's private key.
    pub key: PathBuf,
}

/// Batches in a link's data queue (Zenoh allows 1 to 16; its default is 2).
pub const TX_QUEUE_BATCHES: u32 = 16;

/// Which side of the link a session is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Role {
    /// The hub: listens on these endpoints.
    Hub {
        /// Zenoh endpoints (`tcp/10.0.0.1:7447`, `tls/hub.example:7447`).
        listen: Vec<String>,
    },
    /// An actor host: connects to these endpoints of the hub.
    Host {
        /// Zenoh endpoints of the hub.
        connect: Vec<String>,
    },
}

/// A session setting was refused.
#[derive(Debug, thiserror::Error)]
#[error("zenoh config {key}: {detail}")]
pub struct LinkConfigError {
    key: &'static str,
    detail: String,
}

/// Checks every endpoint of `role` against `tls`
/// ([`mmrl_shared::config::cluster::check_endpoint`]).
pub fn check_endpoints(role: &Role, tls: Option<&Tls>) -> Result<(), LinkConfigError> {
    let (key, endpoints) = match role {
        Role::Hub { listen } => ("listen/endpoints", listen),
        Role::Host { connect } => ("connect/endpoints", connect),
    };
    for endpoint in endpoints {
        mmrl_shared::config::cluster::check_endpoint(endpoint, tls.is_some())
            .map_err(|detail| LinkConfigError { key, detail })?;
    }
    Ok(())
}

/// The Zenoh config of `role`, authenticated when `tls` is given (the same settings serve
/// `tls/` and `quic/` endpoints).
pub fn config(role: &Role, tls: Option<&Tls>) -> Result<zenoh::Config, LinkConfigError> {
    check_endpoints(role, tls)?;
    let mut config = zenoh::Config::default();
    let mut set = |key: &'static str, value: String| {
        config
            .insert_json5(key, &value)
            .map_err(|e| LinkConfigError {
                key,
                detail: e.to_string(),
            })
    };
    let list = |endpoints: &[String]| {
        format!(
            "[{}]",
            endpoints
                .iter()
                .map(|e| format!("{e:?}"))
                .collect::<Vec<_>>()
                .join(",")
        )
    };
    set("scouting/multicast/enabled", "false".into())?;
    set("scouting/gossip/enabled", "false".into())?;
    match role {
        Role::Hub { listen } => {
            set("mode", "\"peer\"".into())?;
            set("listen/endpoints", list(listen))?;
            set("connect/endpoints", "[]".into())?;
        }
        Role::Host { connect } => {
            set("mode", "\"client\"".into())?;
            set("listen/endpoints", "[]".into())?;
            set("connect/endpoints", list(connect))?;
            // Open even while the hub is away, and keep trying in the background (a hub
            // that starts later, a partition, a hub restart).
            set("connect/timeout_ms", "2000".into())?;
            set("connect/exit_on_failure", "false".into())?;
        }
    }
    // A step message (32 real-size steps, about 690 KB) is sent as 64 KB batches; with
    // Zenoh's default of 2 batches in a link's data queue the sending thread blocks after
    // every 128 KB and is woken for each batch sent (about 10 000 wake-ups a second at
    // 20 000 steps/s, a cost of its own on a VM). 16 batches, Zenoh's most, hold a whole
    // message (1 MiB a link, allocated as it is used).
    set(
        "transport/link/tx/queue/size/data",
        TX_QUEUE_BATCHES.to_string(),
    )?;
    if let Some(tls) = tls {
        let path = |p: &PathBuf| format!("{:?}", p.display().to_string());
        set("transport/link/tls/root_ca_certificate", path(&tls.ca))?;
        set("transport/link/tls/enable_mtls", "true".into())?;
        set(
            "transport/link/tls/listen_certificate",
            path(&tls.certificate),
        )?;
        set("transport/link/tls/listen_private_key", path(&tls.key))?;
        set(
            "transport/link/tls/connect_certificate",
            path(&tls.certificate),
        )?;
        set("transport/link/tls/connect_private_key", path(&tls.key))?;
        // Hosts are named by address in the test and in small clusters; the CA is the run's
        // own, so a certificate it signed is the proof of membership.
        set("transport/link/tls/verify_name_on_connect", "false".into())?;
    }
    Ok(config)
}

/// Whether a subscriber matches `publisher` now (no, when Zenoh cannot say).
pub fn has_subscribers(publisher: &zenoh::pubsub::Publisher<'_>) -> bool {
    publisher
        .matching_status()
        .wait()
        .map(|s| s.matching())
        .unwrap_or(false)
}

/// Opens a session of `role`.
pub fn open(role: &Role, tls: Option<&Tls>) -> anyhow::Result<zenoh::Session> {
    let config = config(role, tls)?;
    zenoh::open(config)
        .wait()
        .map_err(|e| anyhow::anyhow!("opening the zenoh session: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_name_the_run_and_the_host() {
        let keys = Keys::new("run-1");
        assert_eq!(keys.up("h2"), "mmrl/run-1/up/h2");
        assert_eq!(keys.ack("h2"), "mmrl/run-1/ack/h2");
        assert_eq!(keys.host_of("mmrl/run-1/up/h2"), Some("h2"));
        assert_eq!(keys.host_of("mmrl/run-2/up/h2"), None);
        assert_eq!(keys.host_of("mmrl/run-1/up/"), None);
    }

    #[test]
    fn a_host_listens_nowhere_and_the_hub_only_where_told() {
        let host = config(
            &Role::Host {
                connect: vec!["tcp/10.0.0.1:7447".into()],
            },
            None,
        )
        .unwrap();
        assert_eq!(host.get_json("listen/endpoints").unwrap(), "[]");
        assert_eq!(
            host.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
        let hub = config(
            &Role::Hub {
                listen: vec![DEFAULT_LISTEN.into()],
            },
            None,
        )
        .unwrap();
        assert_eq!(
            hub.get_json("listen/endpoints").unwrap(),
            format!("[\"{DEFAULT_LISTEN}\"]")
        );
        assert_eq!(hub.get_json("scouting/gossip/enabled").unwrap(), "false");
    }

    #[test]
    fn the_config_refuses_an_endpoint_that_does_not_match_the_tls_files() {
        let tls = Tls {
            ca: "ca.pem".into(),
            certificate: "h.pem".into(),
            key: "h.key".into(),
        };
        let hub = |endpoint: &str| Role::Hub {
            listen: vec![endpoint.into()],
        };
        let host = |endpoint: &str| Role::Host {
            connect: vec![endpoint.into()],
        };
        assert!(config(&hub("quic/0.0.0.0:7447"), Some(&tls)).is_ok());
        let plain = config(&hub("tcp/0.0.0.0:7447"), Some(&tls)).unwrap_err();
        assert!(plain.to_string().contains("listen/endpoints"), "{plain}");
        let bare = config(&host("quic/10.0.0.1:7447"), None).unwrap_err();
        assert!(bare.to_string().contains("connect/endpoints"), "{bare}");
    }

    /// Payload `index` of a stream seeded `seed`: its bytes depend on both, so a message
    /// that arrives corrupted, out of order or from the other stream is told apart.
    fn payload(seed: u8, index: u32, bytes: usize) -> Vec<u8> {
        let mut state = u64::from(index) << 8 | u64::from(seed);
        (0..bytes)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (state >> 56) as u8
            })
            .collect()
    }

    /// The regression test of the patched `zenoh-link-tls` (bridge/vendor/zenoh-link-tls,
    /// eclipse-zenoh/zenoh#2557): upstream reads and writes a link's one rustls connection
    /// from two tasks at once, and with heavy traffic both ways the link resets (messages
    /// lost across the reconnect) or memory is corrupted. Here both sides of an
    /// authenticated `tls/` link send 256 KiB messages to each other at the same time, and
    /// every message must arrive, in order, byte for byte.
    #[test]
    fn a_tls_link_carries_heavy_traffic_both_ways_at_once_intact() {
        use std::sync::mpsc;
        use std::time::{Duration, Instant};
        use zenoh::qos::CongestionControl;

        const MESSAGES: u32 = 600;
        const BYTES: usize = 256 << 10;
        let dir = std::env::temp_dir().join(format!("mmrl-link-tls-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let script =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/make-certs.sh");
        let out = std::process::Command::new(script)
            .arg(&dir)
            .args(["hub", "host"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "make-certs: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let tls = |name: &str| Tls {
            ca: dir.join("ca.pem"),
            certificate: dir.join(format!("{name}.pem")),
            key: dir.join(format!("{name}.key")),
        };
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let endpoint = format!("tls/127.0.0.1:{port}");
        let hub = open(
            &Role::Hub {
                listen: vec![endpoint.clone()],
            },
            Some(&tls("hub")),
        )
        .unwrap();
        let host = open(
            &Role::Host {
                connect: vec![endpoint],
            },
            Some(&tls("host")),
        )
        .unwrap();

        // Each side checks what it receives on its own key, and reports the count (or the
        // first fault) when its stream is complete.
        let receive = |session: &zenoh::Session, key: &'static str, seed: u8| {
            let (done, result) = mpsc::channel::<Result<u32, String>>();
            // Zenoh calls back from its own threads, one sample at a time per subscriber.
            let next = std::sync::Mutex::new(0u32);
            let subscriber = session
                .declare_subscriber(key)
                .callback(move |sample| {
                    let mut next = next.lock().unwrap();
                    if *next == MESSAGES {
                        return;
                    }
                    let got = sample.payload().to_bytes();
                    if got.as_ref() != payload(seed, *next, BYTES).as_slice() {
                        // A later message in its place: the ones between were lost (a link
                        // reset); none: the bytes were corrupted.
                        let later = (*next + 1..MESSAGES.min(*next + 64))
                            .find(|&i| got.as_ref() == payload(seed, i, BYTES).as_slice());
                        let fault = match later {
                            Some(i) => format!("messages {}..{i} lost", *next),
                            None => format!("message {} corrupted ({} bytes)", *next, got.len()),
                        };
                        let _ = done.send(Err(format!("{key}: {fault}")));
                        *next = MESSAGES;
                        return;
                    }
                    *next += 1;
                    if *next == MESSAGES {
                        let _ = done.send(Ok(*next));
                    }
                })
                .wait()
                .unwrap();
            (subscriber, result)
        };
        let (_at_hub, hub_result) = receive(&hub, "mmrl/test/up", 1);
        let (_at_host, host_result) = receive(&host, "mmrl/test/down", 2);
        let send = |session: &zenoh::Session, key: &'static str, seed: u8| {
            let publisher = session
                .declare_publisher(key)
                .congestion_control(CongestionControl::Block)
                .wait()
                .unwrap();
            let deadline = Instant::now() + Duration::from_secs(30);
            while !has_subscribers(&publisher) {
                assert!(
                    Instant::now() < deadline,
                    "{key}: no subscriber across the link"
                );
                std::thread::sleep(Duration::from_millis(20));
            }
            let messages: Vec<Vec<u8>> = (0..MESSAGES).map(|i| payload(seed, i, BYTES)).collect();
            move || {
                for message in messages {
                    publisher.put(message).wait().unwrap();
                }
            }
        };
        let up = send(&host, "mmrl/test/up", 1);
        let down = send(&hub, "mmrl/test/down", 2);
        let senders = [std::thread::spawn(up), std::thread::spawn(down)];
        for (name, result) in [("hub", hub_result), ("host", host_result)] {
            let got = result
                .recv_timeout(Duration::from_secs(120))
                .unwrap_or_else(|_| {
                    panic!("the {name} did not get all {MESSAGES} messages in 120 s")
                });
            assert_eq!(got, Ok(MESSAGES), "at the {name}");
        }
        for sender in senders {
            sender.join().unwrap();
        }
        drop((host, hub));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
