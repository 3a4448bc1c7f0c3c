//! The run config: one TOML file for every process of a run, each section a type of
//! `mmrl_shared::config`. The launcher owns `[run]` ([`RunSection`]) and reads `[env]`,
//! `[actor]` and `[eval]` typed (an error names the key before anything starts); `[replay]`
//! and `[learner]` go to `mmrl-replay` and `mmrl-learner` as written, after the settings
//! derived from the learner's section are filled in ([`derive_settings`]), and each checks
//! its own (deny-unknown-fields) in the preflight. `--set key=value` overrides one key.

use std::path::Path;

use mmrl_shared::config::actor::{ActorConfig, EvalConfig};
use mmrl_shared::config::cluster::{ClusterConfig, Role};
use mmrl_shared::config::env::EnvConfig;
use mmrl_shared::config::learner::LearnerConfig;
use mmrl_shared::config::root_section;
pub use mmrl_shared::config::run::{CrashPolicy, RunSection};
use serde::{Deserialize, Serialize};

/// The whole run file as the launcher sees it: `[run]`, `[env]`, `[actor]` and `[eval]`
/// typed; `[replay]` and `[learner]` as written, for their processes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunFile {
    /// The launcher's section.
    #[serde(default)]
    pub run: RunSection,
    /// The task and its wrappers.
    pub env: EnvConfig,
    /// Acting settings.
    #[serde(default)]
    pub actor: ActorConfig,
    /// Evaluation settings.
    #[serde(default)]
    pub eval: EvalConfig,
    /// One run over several hosts (`--role`).
    #[serde(default)]
    pub cluster: ClusterConfig,
    /// `mmrl-replay`: the table.
    #[serde(default)]
    pub replay: toml::Table,
    /// `mmrl-learner`: the agent and its update loop.
    #[serde(default)]
    pub learner: toml::Table,
}

/// A config problem, named by key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {detail}")]
    Read { path: String, detail: String },
    #[error("{path}: {detail}")]
    Parse { path: String, detail: String },
    #[error("--set {0:?}: expected key=value")]
    BadOverride(String),
    #[error("--set {key}: {detail}")]
    OverridePath { key: String, detail: String },
    #[error("run.{key}: {detail}")]
    Invalid { key: &'static str, detail: String },
    #[error("cluster.{key}: {detail}")]
    Cluster { key: &'static str, detail: String },
    /// A section the launcher reads with its shared type (`[env]`, `[actor]`, `[eval]`, and
    /// `[learner]` for the settings it derives) is invalid; the error names the key.
    #[error(transparent)]
    Section(#[from] mmrl_shared::config::ConfigError),
}

/// Sets dotted `key` to `value` in `table` (the value parsed as TOML, else as a string),
/// making missing tables on the way. A typo in a key or a table name is caught by the
/// section's owner (deny-unknown-fields) before anything starts.
pub fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<(), ConfigError> {
    let (key, raw) = assignment
        .split_once('=')
        .ok_or_else(|| ConfigError::BadOverride(assignment.to_string()))?;
    let key = key.trim();
    let raw = raw.trim();
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    let parts: Vec<&str> = key.split('.').collect();
    let Some((last, parents)) = parts.split_last() else {
        return Err(ConfigError::BadOverride(assignment.to_string()));
    };
    let mut cursor = table;
    for part in parents {
        let entry = cursor
            .entry((*part).to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cursor = match entry {
            toml::Value::Table(inner) => inner,
            _ => {
                return Err(ConfigError::OverridePath {
                    key: key.to_string(),
                    detail: format!("{part} is not a table"),
                });
            }
        };
    }
    cursor.insert((*last).to_string(), value);
    Ok(())
}

pub(crate) fn get<'a>(table: &'a toml::Table, path: &[&str]) -> Option<&'a toml::Value> {
    let (first, rest) = path.split_first()?;
    rest.iter()
        .try_fold(table.get(*first)?, |value, key| value.get(*key))
}

/// Fills the settings one process derives from another's, unless the config sets them
/// (the learner's through its own config types, `mmrl_shared::config::learner`, so a
/// default exists once):
/// the replay's checkpoint folder (`<run dir>/replay`), its n-step window (the learner's
/// `n_step`), the learner's requests in flight (the replay's `prefetch`) and the replay's
/// samples-per-insert ratio (`updates_per_step × batch_size`: the
/// update-to-data ratio is enforced by the replay's rate limiter). The limiter counts
/// batch rows: a transition, or for CoRAL one sub-sequence of `sequence_len` steps, so
/// `updates_per_step × batch_size` rows per inserted step is `updates_per_step` updates
/// per step for both (a CoRAL batch reads `batch_size × sequence_len` steps).
pub fn derive_settings(table: &mut toml::Table, run_dir: &Path) -> Result<(), ConfigError> {
    let learner = match table.get("learner") {
        None => LearnerConfig::default(),
        Some(toml::Value::Table(learner)) => LearnerConfig::from_table(learner)?,
        Some(other) => {
            return Err(ConfigError::Invalid {
                key: "learner",
                detail: format!("must be a table, not {}", other.type_str()),
            });
        }
    };
    let sampling = learner.agent.sampling();
    let (batch, n_step) = (sampling.batch, sampling.n_step());
    let updates_per_step = learner.run.updates_per_step;
    let mut sets = Vec::new();
    // run.seed: one number seeds every process that has no seed of its own in the config.
    if let Some(seed) = get(table, &["run", "seed"]).and_then(toml::Value::as_integer) {
        for key in [
            &["actor", "seed"][..],
            &["learner", "run", "seed"],
            &["replay", "seed"],
        ] {
            if get(table, key).is_none() {
                sets.push(format!("{}={seed}", key.join(".")));
            }
        }
    }
    if get(table, &["replay", "checkpoint", "dir"]).is_none() {
        let dir = run_dir.join("replay").display().to_string();
        sets.push(format!(
            "replay.checkpoint.dir={}",
            toml::Value::String(dir)
        ));
    }
    if get(table, &["replay", "n_step"]).is_none() {
        sets.push(format!("replay.n_step={n_step}"));
    }
    // The learner keeps as many requests in flight as the replay is sized to hold.
    if let Some(prefetch) = get(table, &["replay", "prefetch"]).and_then(toml::Value::as_integer)
        && get(table, &["learner", "run", "prefetch"]).is_none()
    {
        sets.push(format!("learner.run.prefetch={prefetch}"));
    }
    if get(table, &["replay", "rate_limiter", "samples_per_insert"]).is_none()
        && updates_per_step > 0.0
    {
        sets.push(format!(
            "replay.rate_limiter.samples_per_insert={:?}",
            updates_per_step * batch as f64
        ));
    }
    for set in sets {
        apply_override(table, &set)?;
    }
    Ok(())
}

impl RunFile {
    /// Reads a config file, applies overrides, and checks the launcher's section.
    pub fn load(path: &Path, overrides: &[String]) -> Result<(Self, toml::Table), ConfigError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: name.clone(),
            detail: e.to_string(),
        })?;
        let mut table: toml::Table = toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: name.clone(),
            detail: e.to_string(),
        })?;
        for assignment in overrides {
            apply_override(&mut table, assignment)?;
        }
        // The actor's sections first, so that an error names the whole key.
        let _: EnvConfig = root_section(&table, "env")?;
        let _: ActorConfig = root_section(&table, "actor")?;
        let _: EvalConfig = root_section(&table, "eval")?;
        let _: ClusterConfig = root_section(&table, "cluster")?;
        let file: RunFile =
            toml::Value::Table(table.clone())
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    path: name,
                    detail: e.to_string(),
                })?;
        file.validate()?;
        Ok((file, table))
    }

    /// Checks what serde cannot in `[run]`.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let run = &self.run;
        let invalid = |key: &'static str, detail: &str| {
            Err(ConfigError::Invalid {
                key,
                detail: detail.into(),
            })
        };
        let hub = self.cluster.role == Role::Hub;
        if (run.actors == 0 && !hub) || run.actors > 64 {
            return invalid(
                "actors",
                "must be in 1..=64 (the services are sized for it; 0 only on a cluster's hub)",
            );
        }
        if run.evaluators > 1 {
            return invalid("evaluators", "must be 0 or 1");
        }
        if run.max_seconds.is_nan() || run.max_seconds <= 0.0 {
            return invalid("max_seconds", "must be positive");
        }
        // Each seconds field becomes a `Duration` or a deadline: finite, and named when wrong.
        if !(run.shutdown_grace_s > 0.0 && run.shutdown_grace_s.is_finite()) {
            return invalid(
                "shutdown_grace_s",
                "must be a positive, finite number of seconds",
            );
        }
        if !(run.restart_backoff_s >= 0.0 && run.restart_backoff_s.is_finite()) {
            return invalid(
                "restart_backoff_s",
                "must be a finite number of seconds, not negative",
            );
        }
        if !(run.progress_every_s > 0.0 && run.progress_every_s.is_finite()) {
            return invalid(
                "progress_every_s",
                "must be a positive, finite number of seconds",
            );
        }
        if !(run.hang_timeout_s >= 0.0 && run.hang_timeout_s.is_finite()) {
            return invalid(
                "hang_timeout_s",
                "must be a finite number of seconds, 0 to turn the check off",
            );
        }
        if let Some(id) = &run.id {
            mmrl_shared::ipc::check_run_id(id).map_err(|e| ConfigError::Invalid {
                key: "id",
                detail: e.to_string(),
            })?;
        }
        self.validate_cluster()
    }

    /// Checks `[cluster]` for this host's role (a single-host run ignores it).
    fn validate_cluster(&self) -> Result<(), ConfigError> {
        let cluster = &self.cluster;
        let invalid = |key: &'static str, detail: String| Err(ConfigError::Cluster { key, detail });
        if cluster.role == Role::Single {
            return Ok(());
        }
        if let Err(e) = mmrl_shared::ipc::check_run_id(&cluster.name) {
            return invalid("name", e.to_string());
        }
        if let Err(detail) = cluster.tls() {
            return invalid("tls_ca", detail);
        }
        if !(cluster.host_timeout_s > 0.0 && cluster.host_timeout_s.is_finite()) {
            return invalid(
                "host_timeout_s",
                "must be a positive, finite number of seconds".into(),
            );
        }
        let total = cluster.run_actors(self.run.actors);
        if total == 0 || total > 64 {
            return invalid(
                "actors_total",
                format!("the run has {total} actors on every host together; must be in 1..=64"),
            );
        }
        let tls = cluster.tls().is_ok_and(|files| files.is_some());
        let endpoints = match cluster.role {
            Role::Hub => ("listen", &cluster.listen),
            Role::Actors | Role::Single => ("connect", &cluster.connect),
        };
        for endpoint in endpoints.1 {
            if let Err(detail) = mmrl_shared::config::cluster::check_endpoint(endpoint, tls) {
                return invalid(endpoints.0, detail);
            }
        }
        match cluster.role {
            Role::Hub if cluster.listen.is_empty() => {
                invalid("listen", "the hub listens on at least one endpoint".into())
            }
            Role::Actors if cluster.connect.is_empty() => invalid(
                "connect",
                "an actor host connects to the hub: give its endpoint (--connect tcp/HUB:7447)"
                    .into(),
            ),
            Role::Actors if !cluster.host.is_empty() => {
                mmrl_shared::ipc::check_run_id(&cluster.host)
                    .or_else(|e| invalid("host", e.to_string()))
            }
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = "[run]\nactors = 2\n[env]\ntask = \"dmc/cartpole-swingup\"\n[replay]\n[learner.agent]\nkind = \"merl\"\n";

    fn table() -> toml::Table {
        toml::from_str(BASE).unwrap()
    }

    #[test]
    fn overrides_parse_values_and_name_bad_paths() {
        let mut t = table();
        apply_override(&mut t, "run.actors=4").unwrap();
        apply_override(&mut t, "env.task = dmc/walker-walk").unwrap();
        apply_override(&mut t, "learner.agent.kind=\"sac_state\"").unwrap();
        apply_override(&mut t, "eval.episodes=3").unwrap();
        assert_eq!(t["run"]["actors"].as_integer(), Some(4));
        assert_eq!(t["env"]["task"].as_str(), Some("dmc/walker-walk"));
        assert_eq!(t["learner"]["agent"]["kind"].as_str(), Some("sac_state"));
        assert_eq!(t["eval"]["episodes"].as_integer(), Some(3));
        assert!(matches!(
            apply_override(&mut t, "novalue"),
            Err(ConfigError::BadOverride(_))
        ));
        apply_override(&mut t, "replay.rate_limiter.min_size_to_sample=10").unwrap();
        assert_eq!(
            t["replay"]["rate_limiter"]["min_size_to_sample"].as_integer(),
            Some(10)
        );
        let err = apply_override(&mut t, "env.task.x=1")
            .unwrap_err()
            .to_string();
        assert!(err.contains("task is not a table"), "{err}");
    }

    #[test]
    fn derived_settings_follow_the_learner_unless_set() {
        let mut t = table();
        apply_override(&mut t, "learner.agent.ddpg={ batch_size = 64, n_step = 5 }").unwrap();
        derive_settings(&mut t, Path::new("/runs/x")).unwrap();
        assert_eq!(t["replay"]["n_step"].as_integer(), Some(5));
        assert_eq!(
            t["replay"]["rate_limiter"]["samples_per_insert"].as_float(),
            Some(64.0)
        );
        assert_eq!(
            t["replay"]["checkpoint"]["dir"].as_str(),
            Some("/runs/x/replay")
        );
        let mut t = table();
        apply_override(&mut t, "replay.n_step=2").unwrap();
        derive_settings(&mut t, Path::new("/r")).unwrap();
        assert_eq!(t["replay"]["n_step"].as_integer(), Some(2));
        assert_eq!(
            t["replay"]["rate_limiter"]["samples_per_insert"].as_float(),
            Some(256.0)
        );
    }

    #[test]
    fn run_seed_seeds_every_process_without_a_seed_of_its_own() {
        let mut t = table();
        apply_override(&mut t, "run.seed=7").unwrap();
        apply_override(&mut t, "replay.seed=3").unwrap();
        derive_settings(&mut t, Path::new("/r")).unwrap();
        assert_eq!(t["actor"]["seed"].as_integer(), Some(7));
        assert_eq!(t["learner"]["run"]["seed"].as_integer(), Some(7));
        assert_eq!(
            t["replay"]["seed"].as_integer(),
            Some(3),
            "a process's own seed wins"
        );
        let file: RunFile = toml::Value::Table(t).try_into().unwrap();
        assert_eq!(file.run.seed, Some(7));
        let mut t = table();
        derive_settings(&mut t, Path::new("/r")).unwrap();
        assert!(
            get(&t, &["actor", "seed"]).is_none(),
            "no run.seed: each process's default"
        );
    }

    #[test]
    fn derived_settings_take_each_agents_own_defaults() {
        // CoRAL: batch_size counts sub-sequences (default 32), no n-step window.
        let mut t = table();
        apply_override(&mut t, "learner.agent.kind=\"coral\"").unwrap();
        apply_override(&mut t, "learner.run.updates_per_step=0.5").unwrap();
        derive_settings(&mut t, Path::new("/r")).unwrap();
        assert_eq!(
            t["replay"]["rate_limiter"]["samples_per_insert"].as_float(),
            Some(16.0)
        );
        assert_eq!(t["replay"]["n_step"].as_integer(), Some(1));
        let mut t = table();
        apply_override(
            &mut t,
            "learner.agent={ kind = \"coral\", batch_size = 16, sequence_len = 16 }",
        )
        .unwrap();
        apply_override(&mut t, "learner.run.updates_per_step=0.5").unwrap();
        derive_settings(&mut t, Path::new("/r")).unwrap();
        assert_eq!(
            t["replay"]["rate_limiter"]["samples_per_insert"].as_float(),
            Some(8.0)
        );
        // SAC-state: its own n_step default (1), its batch_size at the agent's top level.
        let mut t = table();
        apply_override(
            &mut t,
            "learner.agent={ kind = \"sac_state\", batch_size = 128 }",
        )
        .unwrap();
        derive_settings(&mut t, Path::new("/r")).unwrap();
        assert_eq!(t["replay"]["n_step"].as_integer(), Some(1));
        assert_eq!(
            t["replay"]["rate_limiter"]["samples_per_insert"].as_float(),
            Some(128.0)
        );
    }

    #[test]
    fn unknown_keys_and_bad_values_in_run_are_refused() {
        let file: Result<RunFile, _> = toml::Value::Table(table()).try_into();
        assert!(file.unwrap().validate().is_ok());
        let mut t = table();
        apply_override(&mut t, "run.actorz=1").unwrap();
        let err = toml::Value::Table(t)
            .try_into::<RunFile>()
            .unwrap_err()
            .to_string();
        assert!(err.contains("actorz"), "{err}");
        let mut t = table();
        t.insert("bogus".into(), toml::Value::Table(toml::Table::new()));
        assert!(toml::Value::Table(t).try_into::<RunFile>().is_err());
        for bad in [
            "run.actors=0",
            "run.actors=65",
            "run.evaluators=2",
            "run.max_seconds=-1",
            "run.id=\"a/b\"",
            "run.hang_timeout_s=-1",
        ] {
            let mut t = table();
            apply_override(&mut t, bad).unwrap();
            let file: RunFile = toml::Value::Table(t).try_into().unwrap();
            assert!(file.validate().is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn a_cluster_role_s_settings_are_checked_and_named_by_key() {
        let check = |overrides: &[&str]| {
            let mut t = table();
            for o in overrides {
                apply_override(&mut t, o).unwrap();
            }
            let file: RunFile = toml::Value::Table(t).try_into().unwrap();
            file.validate().map_err(|e| e.to_string())
        };
        // A hub may run no actor of its own, in a run with actors elsewhere.
        assert_eq!(
            check(&[
                "cluster.role=\"hub\"",
                "run.actors=0",
                "cluster.actors_total=4"
            ]),
            Ok(())
        );
        assert!(
            check(&["cluster.role=\"hub\"", "run.actors=0"])
                .unwrap_err()
                .contains("cluster.actors_total")
        );
        assert!(
            check(&["run.actors=0", "cluster.actors_total=4"])
                .unwrap_err()
                .contains("run.actors")
        );
        assert!(
            check(&["cluster.role=\"actors\""])
                .unwrap_err()
                .contains("cluster.connect")
        );
        assert_eq!(
            check(&[
                "cluster.role=\"actors\"",
                "cluster.connect=[\"tcp/10.0.0.1:7447\"]",
                "cluster.first_actor=2"
            ]),
            Ok(())
        );
        assert!(
            check(&["cluster.role=\"hub\"", "cluster.tls_ca=\"ca.pem\""])
                .unwrap_err()
                .contains("all three")
        );
        assert!(
            check(&["cluster.role=\"hub\"", "cluster.name=\"a/b\""])
                .unwrap_err()
                .contains("cluster.name")
        );
        // An endpoint's transport matches the TLS files: certificates with plain TCP (the
        // default loopback listen) are refused, and QUIC needs them.
        let certificates = [
            "cluster.tls_ca=\"ca.pem\"",
            "cluster.tls_cert=\"hub.pem\"",
            "cluster.tls_key=\"hub.key\"",
        ];
        let hub_tcp = [&["cluster.role=\"hub\""][..], &certificates[..]].concat();
        let refused = check(&hub_tcp).unwrap_err();
        assert!(
            refused.contains("cluster.listen") && refused.contains("plain TCP"),
            "{refused}"
        );
        let listen_quic = "cluster.listen=[\"quic/0.0.0.0:7447\"]";
        assert_eq!(check(&[&hub_tcp[..], &[listen_quic][..]].concat()), Ok(()));
        let bare = check(&[
            "cluster.role=\"actors\"",
            "cluster.connect=[\"quic/10.0.0.1:7447\"]",
        ])
        .unwrap_err();
        assert!(
            bare.contains("cluster.connect") && bare.contains("TLS files"),
            "{bare}"
        );
        // A single-host run ignores the section.
        assert_eq!(check(&["cluster.name=\"a/b\""]), Ok(()));
    }

    /// Every preset of `deploy/configs/` (a run file) and `learner/configs/` (a learner
    /// section, run here as the `[learner]` of the test config): what the launcher derives
    /// for the replay, and what the actors act with, is the learner's one definition.
    #[test]
    fn every_preset_s_mirrored_values_come_from_the_learner_s_definition() {
        use mmrl_shared::config::learner::{
            AgentConfig, CoralBehavior, CoralExploration, Exploration, PolicyConfig, SampleKind,
        };
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut checked = Vec::new();
        for dir in ["deploy/configs", "learner/configs"] {
            let mut paths: Vec<_> = std::fs::read_dir(root.join(dir))
                .unwrap()
                .map(|e| e.unwrap().path())
                .filter(|p| p.extension().is_some_and(|e| e == "toml"))
                .collect();
            paths.sort();
            for path in paths {
                let name = format!("{dir}/{}", path.file_name().unwrap().to_string_lossy());
                let text = std::fs::read_to_string(&path).unwrap();
                let mut table: toml::Table = toml::from_str(&text).unwrap();
                if dir == "learner/configs" {
                    let mut run = table_of(include_str!("../configs/test.toml"));
                    run.insert("learner".into(), toml::Value::Table(table));
                    table = run;
                }
                let preset = table.clone();
                derive_settings(&mut table, Path::new("/r"))
                    .unwrap_or_else(|e| panic!("{name}: {e}"));
                let learner = LearnerConfig::from_table(table["learner"].as_table().unwrap())
                    .unwrap_or_else(|e| panic!("{name}: {e}"));
                let sampling = learner.agent.sampling();
                // The replay's n-step window and its rate limiter, as the launcher derives them.
                let n_step = match sampling.kind {
                    SampleKind::Transitions { n_step, .. } => i64::from(n_step),
                    SampleKind::Sequences { .. } => 1,
                };
                assert_eq!(
                    table["replay"]["n_step"].as_integer(),
                    Some(n_step),
                    "{name}"
                );
                if get(&preset, &["replay", "rate_limiter", "samples_per_insert"]).is_none() {
                    assert_eq!(
                        table["replay"]["rate_limiter"]["samples_per_insert"].as_float(),
                        Some(learner.run.updates_per_step * sampling.batch as f64),
                        "{name}"
                    );
                }
                // Batch, n-step, γ and modalities of the sample requests; the policy the actors
                // build and its exploration.
                let policy = learner.agent.policy();
                match (&learner.agent, &policy) {
                    (
                        AgentConfig::Merl(merl),
                        PolicyConfig::Feedforward {
                            network,
                            exploration: Exploration::Noise(schedule),
                        },
                    ) => {
                        assert_eq!(sampling.batch, merl.ddpg.batch_size, "{name}");
                        assert_eq!(
                            sampling.kind,
                            SampleKind::Transitions {
                                n_step: merl.ddpg.n_step,
                                gamma: merl.ddpg.gamma
                            },
                            "{name}"
                        );
                        assert_eq!(network, &merl.network, "{name}");
                        assert_eq!(sampling.modalities, merl.network.modalities, "{name}");
                        assert_eq!(schedule, &merl.ddpg.std_schedule, "{name}");
                    }
                    (
                        AgentConfig::SacState(sac),
                        PolicyConfig::Feedforward {
                            network,
                            exploration: Exploration::TanhGaussian { log_std_bounds },
                        },
                    ) => {
                        assert_eq!(sampling.batch, sac.batch_size, "{name}");
                        assert_eq!(
                            sampling.kind,
                            SampleKind::Transitions {
                                n_step: sac.n_step,
                                gamma: sac.gamma
                            },
                            "{name}"
                        );
                        assert_eq!(sampling.modalities, sac.modalities, "{name}");
                        assert_eq!(network.modalities, sac.modalities, "{name}");
                        assert_eq!(network.mlp, sac.mlp, "{name}");
                        assert_eq!(log_std_bounds, &sac.log_std_bounds, "{name}");
                    }
                    (AgentConfig::Coral(coral), PolicyConfig::Coral(acting)) => {
                        assert_eq!(sampling.batch, coral.batch_size, "{name}");
                        assert_eq!(
                            sampling.kind,
                            SampleKind::Sequences {
                                len: coral.sequence_len
                            },
                            "{name}"
                        );
                        assert_eq!(sampling.modalities, coral.network.observed_modalities());
                        assert_eq!(acting.network, coral.network, "{name}");
                        let expected = match coral.behavior {
                            CoralBehavior::Sac => CoralExploration::Sac,
                            CoralBehavior::Imagination => CoralExploration::Imagination {
                                exploration_std: coral.imagination.exploration_std,
                            },
                        };
                        assert_eq!(acting.exploration, expected, "{name}");
                    }
                    (agent, policy) => panic!("{name}: {} acts as {policy:?}", agent.kind()),
                }
                checked.push(name);
            }
        }
        for name in [
            "deploy/configs/coral-test.toml",
            "deploy/configs/sac-state-dmc.toml",
            "deploy/configs/merl-jaco.toml",
            "learner/configs/coral-imagination.toml",
            "learner/configs/proprio-sac.toml",
        ] {
            assert!(
                checked.iter().any(|c| c == name),
                "{name} not checked: {checked:?}"
            );
        }
    }

    fn table_of(text: &str) -> toml::Table {
        toml::from_str(text).unwrap()
    }

    /// Property tests (proptest): random edits of the real test config (`configs/test.toml`)
    /// through the launcher's entry point (`RunFile::load` of a written file): a deleted
    /// `[run]` key falls back to its default; an unknown key or section, a value of the
    /// wrong type and an out-of-range number are refused with an error that names the key;
    /// whatever is accepted satisfies every rule of `[run]`.
    mod fuzz {
        use super::*;
        use proptest::prelude::*;

        const TEST_CONFIG: &str = include_str!("../configs/test.toml");

        /// The keys of `[run]`.
        fn run_keys() -> Vec<String> {
            let defaults = toml::Table::try_from(RunSection {
                id: Some("x".into()),
                ..RunSection::default()
            })
            .unwrap();
            defaults.keys().cloned().collect()
        }

        #[derive(Debug, Clone)]
        enum Edit {
            /// Remove `[run]` key n.
            Delete(usize),
            /// Remove `task` from `[env]`.
            DeleteTask,
            /// Add an unknown key to `[run]`.
            UnknownKey(u16),
            /// Add an unknown top-level section.
            UnknownSection(u16),
            /// Give `[run]` key n a value of another type than its own.
            WrongType(usize, u8),
            /// Set `[run]` key n to a number.
            Number(usize, toml::Value),
        }

        fn number() -> impl Strategy<Value = toml::Value> {
            prop_oneof![
                prop_oneof![
                    Just(-5i64),
                    Just(-1),
                    Just(0),
                    Just(1),
                    Just(2),
                    Just(64),
                    Just(65),
                    Just(i64::MAX),
                    any::<i64>()
                ]
                .prop_map(toml::Value::Integer),
                prop_oneof![
                    Just(f64::NAN),
                    Just(f64::INFINITY),
                    Just(f64::NEG_INFINITY),
                    Just(-1.5),
                    Just(0.0),
                    Just(0.5),
                    Just(1e300),
                    any::<f64>()
                ]
                .prop_map(toml::Value::Float),
            ]
        }

        fn edit() -> impl Strategy<Value = Edit> {
            let keys = run_keys().len();
            prop_oneof![
                (0..keys).prop_map(Edit::Delete),
                Just(Edit::DeleteTask),
                any::<u16>().prop_map(Edit::UnknownKey),
                any::<u16>().prop_map(Edit::UnknownSection),
                (0..keys, 0u8..3).prop_map(|(k, t)| Edit::WrongType(k, t)),
                (0..keys, number()).prop_map(|(k, v)| Edit::Number(k, v)),
            ]
        }

        /// Every rule of `[run]` holds.
        fn satisfies_the_rules(run: &RunSection) -> bool {
            let seconds =
                |v: f64, zero_ok: bool| v.is_finite() && (v > 0.0 || (zero_ok && v == 0.0));
            (1..=64).contains(&run.actors)
                && run.evaluators <= 1
                && run.max_seconds > 0.0
                && seconds(run.shutdown_grace_s, false)
                && seconds(run.restart_backoff_s, true)
                && seconds(run.progress_every_s, false)
                && seconds(run.hang_timeout_s, true)
                && run
                    .id
                    .as_deref()
                    .is_none_or(|id| mmrl_shared::ipc::check_run_id(id).is_ok())
        }

        fn load(table: &toml::Table, case: u64) -> Result<(RunFile, toml::Table), ConfigError> {
            let path = std::env::temp_dir().join(format!(
                "mmrl-config-fuzz-{}-{case}.toml",
                std::process::id()
            ));
            std::fs::write(&path, toml::to_string(table).unwrap()).unwrap();
            let loaded = RunFile::load(&path, &[]);
            std::fs::remove_file(&path).ok();
            loaded
        }

        proptest! {
            #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

            #[test]
            fn random_edits_give_a_valid_run_section_or_an_error_naming_the_key(edit in edit(), case in any::<u64>()) {
                let keys = run_keys();
                let mut table: toml::Table = toml::from_str(TEST_CONFIG).unwrap();
                let run = table.entry("run").or_insert_with(|| toml::Value::Table(toml::Table::new()));
                let run = run.as_table_mut().unwrap();
                // The key the error must name, and whether the edit must be refused.
                let (named, must_fail) = match &edit {
                    Edit::Delete(k) => {
                        run.remove(&keys[*k]);
                        (keys[*k].clone(), false)
                    }
                    Edit::DeleteTask => {
                        table.get_mut("env").and_then(|e| e.as_table_mut()).unwrap().remove("task");
                        ("task".to_string(), true)
                    }
                    Edit::UnknownKey(n) => {
                        let key = format!("fuzz_key_{n}");
                        run.insert(key.clone(), toml::Value::Integer(1));
                        (key, true)
                    }
                    Edit::UnknownSection(n) => {
                        let key = format!("fuzz_section_{n}");
                        table.insert(key.clone(), toml::Value::Table(toml::Table::new()));
                        (key, true)
                    }
                    Edit::WrongType(k, t) => {
                        let defaults = toml::Table::try_from(RunSection::default()).unwrap();
                        let is_bool = defaults.get(&keys[*k]).is_some_and(toml::Value::is_bool);
                        let value = match t {
                            0 if is_bool => toml::Value::String("yes".into()),
                            0 => toml::Value::Boolean(true),
                            1 => toml::Value::Array(vec![toml::Value::Integer(1)]),
                            _ => toml::Value::Table(toml::Table::from_iter([("a".to_string(), toml::Value::Integer(1))])),
                        };
                        run.insert(keys[*k].clone(), value);
                        (keys[*k].clone(), true)
                    }
                    Edit::Number(k, value) => {
                        run.insert(keys[*k].clone(), value.clone());
                        (keys[*k].clone(), false)
                    }
                };
                match load(&table, case) {
                    Ok((file, _)) => {
                        prop_assert!(!must_fail, "{:?} was accepted", edit);
                        prop_assert!(satisfies_the_rules(&file.run), "{:?} accepted as {:?}", edit, file.run);
                        if let Edit::Delete(k) = edit {
                            let default = toml::Table::try_from(RunSection::default()).unwrap();
                            let got = toml::Table::try_from(&file.run).unwrap();
                            prop_assert_eq!(got.get(&keys[k]), default.get(&keys[k]), "{} is not its default", keys[k]);
                        }
                    }
                    Err(err) => {
                        let text = err.to_string();
                        prop_assert!(text.contains(&named), "{:?}: the error does not name {}: {}", edit, named, text);
                    }
                }
            }
        }
    }
}
