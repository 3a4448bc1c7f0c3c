//! The config model of a run, one serde type per concern, each with its defaults written
//! once (the papers' values) and `deny_unknown_fields`:
//!
//! - [`network`]: the network modules' switches (MERL's encoders, fusion and MLP; CoRAL's
//!   encoders, RSSM and heads), which the learner and the actors both build from.
//! - [`learner`]: the `[learner]` section (the agents and the update loop) and the typed
//!   accessors other processes read it through: what the agent samples
//!   ([`learner::AgentConfig::sampling`]: the launcher's replay settings, the learner's
//!   requests) and the policy the actors build ([`learner::AgentConfig::policy`]).
//! - [`replay`]: the `[replay]` section (table, selector, rate limiter, checkpoints),
//!   whose n-step window and samples-per-insert the launcher derives from the learner's.
//!
//! - [`run`]: the launcher's `[run]` section.
//!
//! - [`env`]: the `[env]` section (task, rendering, wrappers, perturbations) and
//!   [`actor`]: `[actor]` and `[eval]`, plain data here; the actor builds MuJoCo tasks,
//!   renderers and perturbations from them.
//!
//! No process re-reads another's section as raw TOML: the launcher and the actors parse
//! every section they need with these types ([`root_section`]), so a default exists here
//! and nowhere else.

pub mod actor;
pub mod cluster;
pub mod env;
pub mod learner;
pub mod network;
pub mod replay;
pub mod run;

/// Why a config could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The config file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The text is not TOML of the config's shape (unknown keys, wrong types).
    #[error("config {path} is invalid: {source}")]
    Parse {
        /// The config file (`<text>` for text parsed from memory).
        path: String,
        /// The TOML error.
        source: toml::de::Error,
    },
    /// A section read from a run config (`[learner]` by the launcher and the actors) has a
    /// key of the wrong shape (unknown, wrong type); names it in full.
    #[error("{key}: {detail}")]
    Key {
        /// The dotted key, from the run config's root (`learner.agent.network.stoch`).
        key: String,
        /// What is wrong with it.
        detail: String,
    },
    /// The values parse but break a rule serde cannot check; says which.
    #[error("config is inconsistent: {0}")]
    Invalid(String),
}

/// The dotted key at byte `offset` of TOML `text` as `toml::to_string` writes a table
/// (`[a.b]` headers, then `key = value` lines), prefixed by `section`.
fn key_at(section: &str, text: &str, offset: usize) -> String {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let line_end = text[line_start..]
        .find('\n')
        .map_or(text.len(), |i| line_start + i);
    let line = text[line_start..line_end].trim();
    let header = text[..line_start].lines().rev().find_map(|l| {
        l.trim()
            .strip_prefix('[')
            .and_then(|l| l.strip_suffix(']'))
            .map(|l| l.trim_matches(|c| c == '[' || c == ']').to_string())
    });
    let key = line
        .split('=')
        .next()
        .map(str::trim)
        .filter(|k| !k.starts_with('['));
    [Some(section.to_string()), header, key.map(str::to_string)]
        .into_iter()
        .flatten()
        .filter(|part| !part.is_empty())
        .collect::<Vec<_>>()
        .join(".")
}

/// Parses `table`, the run config's `[section]`, as `T`; an error names the full key.
pub fn parse_section<T: serde::de::DeserializeOwned>(
    section: &str,
    table: &toml::Table,
) -> Result<T, ConfigError> {
    let text = toml::to_string(table).map_err(|e| ConfigError::Key {
        key: section.to_string(),
        detail: e.to_string(),
    })?;
    toml::from_str(&text).map_err(|e: toml::de::Error| ConfigError::Key {
        key: e.span().map_or_else(
            || section.to_string(),
            |span| key_at(section, &text, span.start),
        ),
        detail: e.message().to_string(),
    })
}

/// Parses the run config's `[key]` section of `root` as `T` (an absent section as an empty
/// table, so its defaults, or an error naming a required key); an error names the key.
pub fn root_section<T: serde::de::DeserializeOwned>(
    root: &toml::Table,
    key: &str,
) -> Result<T, ConfigError> {
    match root.get(key) {
        None => parse_section(key, &toml::Table::new()),
        Some(toml::Value::Table(table)) => parse_section(key, table),
        Some(other) => Err(ConfigError::Key {
            key: key.to_string(),
            detail: format!("must be a table, not {}", other.type_str()),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_key_of_a_section_is_named_from_the_root() {
        let table: toml::Table = toml::from_str(
            "[agent]\nkind = \"coral\"\nimagination = 2\n[agent.network]\nstoch = 3\n",
        )
        .unwrap();
        let err = learner::LearnerConfig::from_table(&table).unwrap_err();
        let text = err.to_string();
        assert!(
            text.starts_with("learner.agent.imagination: ")
                || text.starts_with("learner.agent.network.stoch: "),
            "{text}"
        );
        let mut typo = toml::Table::new();
        typo.insert("max_updatez".into(), toml::Value::Integer(3));
        let mut run = toml::Table::new();
        run.insert("run".into(), toml::Value::Table(typo));
        let err = learner::LearnerConfig::from_table(&run).unwrap_err();
        assert!(
            err.to_string().starts_with("learner.run.max_updatez: "),
            "{err}"
        );
    }
}
