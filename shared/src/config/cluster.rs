//! The `[cluster]` section: one run over several hosts. The hub host (`mmrl --role hub`)
//! runs the replay server, the learner, the evaluator, its own actors (`run.actors`, none
//! allowed) and `mmrl-bridge hub`; each actor host (`mmrl --role actors`) runs its actors
//! and `mmrl-bridge host`. A single-host run (`--role single`, the default) ignores it.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Where the hub listens unless told: loopback only.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";
/// Seconds without a word from an actor host before the hub counts its actors as gone.
pub const DEFAULT_HOST_TIMEOUT_S: f64 = 5.0;

/// The transports a Zenoh endpoint of the run may name, and whether each is authenticated
/// (needs the TLS files).
const TRANSPORTS: [(&str, bool); 3] = [("tcp", false), ("tls", true), ("quic", true)];

/// Checks that `endpoint` names a known transport that matches the link: an authenticated
/// one (`tls/`, `quic/`) when the TLS files are given (`authenticated`), plain `tcp/`
/// when they are not. Certificates given with a `tcp/` endpoint would be ignored in
/// silence, and a `tls/` or `quic/` endpoint cannot open without them.
pub fn check_endpoint(endpoint: &str, authenticated: bool) -> Result<(), String> {
    let scheme = endpoint.split_once('/').map_or("", |(scheme, _)| scheme);
    match TRANSPORTS.iter().find(|(name, _)| *name == scheme) {
        None => Err(format!(
            "{endpoint:?}: the transport must be tcp/, tls/ or quic/"
        )),
        Some((_, true)) if !authenticated => Err(format!(
            "{endpoint:?} is an authenticated transport: give the TLS files (cluster.tls_ca, \
             tls_cert, tls_key; --tls-ca, --tls-cert, --tls-key) or use tcp/"
        )),
        Some((_, false)) if authenticated => Err(format!(
            "{endpoint:?} is plain TCP, which would ignore the TLS files: use tls/"
        )),
        Some(_) => Ok(()),
    }
}

/// Which part of a run this host runs.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    Serialize,
    Deserialize,
    schemars::JsonSchema,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// The whole run on this host.
    #[default]
    Single,
    /// The replay server, the learner, the evaluator, `run.actors` actors (0 allowed) and
    /// the hub's bridge, listening on `listen`.
    Hub,
    /// `run.actors` actors (indices from `first_actor`) and a bridge to the hub at
    /// `connect`.
    Actors,
}

/// One run over several hosts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterConfig {
    /// This host's part of the run (`--role`).
    pub role: Role,
    /// The run's name on the link (the Zenoh key prefix): the hub and every actor host give
    /// the same; their run ids, which name each host's own run directory and shared
    /// memory, may differ. Letters, digits, `-`, `_`.
    pub name: String,
    /// Zenoh endpoints the hub's bridge listens on (`tcp/10.0.0.1:7447`, `tls/0.0.0.0:7447`).
    /// With the TLS files, every endpoint is `tls/` (TLS 1.3 over TCP) or `quic/` (over UDP,
    /// about half `tls/`'s throughput: `bridge/src/link.rs`); without them, `tcp/`.
    /// Loopback only unless configured.
    pub listen: Vec<String>,
    /// The hub's endpoints an actor host connects to (`--connect` on the command line).
    pub connect: Vec<String>,
    /// Actor processes of the whole run, on every host together (sizes every host's
    /// services; each actor index is one process of one host). 0: this host's own actors,
    /// as on one host.
    pub actors_total: usize,
    /// An actor host's first actor index: it runs `first_actor .. first_actor + run.actors`
    /// (the hub runs `0 .. run.actors`). Indices of two hosts must not overlap: the hub
    /// refuses a second host's steps for an index another host owns.
    pub first_actor: usize,
    /// This actor host's name on the link (unique per run; letters, digits, `-`, `_`).
    /// Empty: the machine's host name.
    pub host: String,
    /// The run's CA certificate (`deploy/make-certs.sh`): with `tls_cert` and `tls_key`, the
    /// link (`tls/` or `quic/`) is TLS 1.3 with mutual authentication, and a peer without a
    /// certificate the CA signed is refused. All three or none.
    pub tls_ca: Option<PathBuf>,
    /// This host's certificate, signed by `tls_ca`.
    pub tls_cert: Option<PathBuf>,
    /// This host's private key.
    pub tls_key: Option<PathBuf>,
    /// Seconds without a word from an actor host before the hub counts its actors as gone
    /// (the replay truncates their open episodes).
    pub host_timeout_s: f64,
}

impl Default for ClusterConfig {
    fn default() -> Self {
        ClusterConfig {
            role: Role::Single,
            name: "mmrl".into(),
            listen: vec![DEFAULT_LISTEN.into()],
            connect: Vec::new(),
            actors_total: 0,
            first_actor: 0,
            host: String::new(),
            tls_ca: None,
            tls_cert: None,
            tls_key: None,
            host_timeout_s: DEFAULT_HOST_TIMEOUT_S,
        }
    }
}

impl ClusterConfig {
    /// The TLS files, when all three are given; an error names what is missing when only
    /// some are.
    pub fn tls(&self) -> Result<Option<[&PathBuf; 3]>, String> {
        match (&self.tls_ca, &self.tls_cert, &self.tls_key) {
            (Some(ca), Some(cert), Some(key)) => Ok(Some([ca, cert, key])),
            (None, None, None) => Ok(None),
            _ => Err("cluster.tls_ca, tls_cert and tls_key: give all three or none".into()),
        }
    }

    /// This host's first actor index: `first_actor` on an actor host, 0 elsewhere.
    pub fn own_first_actor(&self) -> usize {
        match self.role {
            Role::Actors => self.first_actor,
            Role::Single | Role::Hub => 0,
        }
    }

    /// Actor processes of the run as this host sizes its services, `own` of them its own:
    /// on one host `own`; in a cluster `actors_total`, or at least this host's highest
    /// index + 1.
    pub fn run_actors(&self, own: usize) -> usize {
        match self.role {
            Role::Single => own,
            Role::Hub | Role::Actors => self.actors_total.max(self.own_first_actor() + own),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_endpoint_must_name_a_transport_that_matches_the_tls_files() {
        assert_eq!(check_endpoint(DEFAULT_LISTEN, false), Ok(()));
        assert_eq!(check_endpoint("quic/10.0.0.1:7447", true), Ok(()));
        assert_eq!(check_endpoint("tls/0.0.0.0:7447", true), Ok(()));
        let plain = check_endpoint("tcp/0.0.0.0:7447", true).unwrap_err();
        assert!(
            plain.contains("plain TCP") && plain.contains("use tls/"),
            "{plain}"
        );
        for bare in ["quic/10.0.0.1:7447", "tls/10.0.0.1:7447"] {
            let bare = check_endpoint(bare, false).unwrap_err();
            assert!(bare.contains("give the TLS files"), "{bare}");
        }
        let unknown = check_endpoint("udp/0.0.0.0:7447", false).unwrap_err();
        assert!(unknown.contains("tcp/, tls/ or quic/"), "{unknown}");
        assert!(
            check_endpoint("0.0.0.0:7447", false)
                .unwrap_err()
                .contains("\"0.0.0.0:7447\"")
        );
    }

    #[test]
    fn tls_files_come_all_three_or_none() {
        let mut cluster = ClusterConfig::default();
        assert_eq!(cluster.tls(), Ok(None));
        cluster.tls_ca = Some("ca.pem".into());
        assert!(cluster.tls().unwrap_err().contains("all three"));
        cluster.tls_cert = Some("h.pem".into());
        cluster.tls_key = Some("h.key".into());
        assert!(cluster.tls().unwrap().is_some());
    }

    #[test]
    fn a_host_sizes_its_services_for_the_whole_run_or_its_own_indices() {
        let mut cluster = ClusterConfig {
            role: Role::Actors,
            actors_total: 6,
            first_actor: 4,
            ..ClusterConfig::default()
        };
        assert_eq!(cluster.run_actors(2), 6);
        assert_eq!(cluster.run_actors(3), 7);
        cluster.role = Role::Hub;
        assert_eq!(cluster.own_first_actor(), 0);
        assert_eq!(cluster.run_actors(0), 6);
        cluster.role = Role::Single;
        assert_eq!(cluster.run_actors(2), 2);
    }

    #[test]
    fn an_unknown_key_is_refused_by_name() {
        let err = toml::from_str::<ClusterConfig>("listn = []")
            .unwrap_err()
            .to_string();
        assert!(err.contains("listn"), "{err}");
    }
}
