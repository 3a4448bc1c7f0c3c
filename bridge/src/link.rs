//! The Zenoh side of the bridge: the key expressions of a run and the session settings of
//! each role.
//!
//! The hub listens on the endpoints it is given and nowhere else (`tcp/127.0.0.1:7447`
//! unless configured); an actor host is a Zenoh client that connects to the hub and
//! listens on nothing. Multicast and gossip scouting are off, so no socket is opened that
//! the config does not name. With [`Tls`] the link is authenticated both ways: each side
//! presents a certificate signed by the run's CA and refuses a peer without one.
//!
//! The authenticated link is `quic/…` (QUIC: TLS 1.3 inside, over UDP). Zenoh's `tls/…`
//! (TLS over TCP) works too, but its session is unsound under load: zenoh-link-tls 1.10
//! reads and writes one rustls connection from two tasks at once through an `UnsafeCell`
//! (eclipse-zenoh/zenoh#2557, open). Here it made links reset over and over and once ended
//! a host's bridge with a corrupted allocation, in the multihost benchmark's 2-host phase;
//! the bridge warns when it is given a `tls/` endpoint.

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

/// Which side of the link a session is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Role {
    /// The hub: listens on these endpoints.
    Hub {
        /// Zenoh endpoints (`tcp/10.0.0.1:7447`, `quic/hub.example:7447`).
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
/// ([`mmrl_shared::config::cluster::check_endpoint`]), and warns of a `tls/` one.
pub fn check_endpoints(role: &Role, tls: Option<&Tls>) -> Result<(), LinkConfigError> {
    let (key, endpoints) = match role {
        Role::Hub { listen } => ("listen/endpoints", listen),
        Role::Host { connect } => ("connect/endpoints", connect),
    };
    for endpoint in endpoints {
        mmrl_shared::config::cluster::check_endpoint(endpoint, tls.is_some())
            .map_err(|detail| LinkConfigError { key, detail })?;
        if endpoint.starts_with("tls/") {
            tracing::warn!(
                endpoint,
                "Zenoh's tls/ link is unsound under load (eclipse-zenoh/zenoh#2557: links \
                 reset, a process may crash); quic/ is authenticated the same way"
            );
        }
    }
    Ok(())
}

/// The Zenoh config of `role`, authenticated when `tls` is given (the same settings serve
/// `quic/` and `tls/` endpoints).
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
}
