//! `mmrl --config-reference`: every key of a run config, with its type, default and doc
//! comment, as Markdown (`docs/config.md`; a test fails when that page is stale).
//!
//! The schemas come from the code: each section's type in `mmrl_shared::config` derives
//! `schemars::JsonSchema`, which records its fields' doc comments and the defaults of its
//! `Default`. This module renders them.

use serde_json::{Map, Value};

use mmrl_shared::config::actor::{ActorConfig, EvalConfig};
use mmrl_shared::config::cluster::ClusterConfig;
use mmrl_shared::config::env::EnvConfig;
use mmrl_shared::config::learner::LearnerConfig;
use mmrl_shared::config::replay::ReplayConfig;
use mmrl_shared::config::run::RunSection;

/// The sections' JSON schemas, in the order of a run file.
pub fn schemas() -> Result<Vec<(String, Value)>, serde_json::Error> {
    Ok(vec![
        (
            "run".into(),
            serde_json::to_value(schemars::schema_for!(RunSection))?,
        ),
        (
            "env".into(),
            serde_json::to_value(schemars::schema_for!(EnvConfig))?,
        ),
        (
            "actor".into(),
            serde_json::to_value(schemars::schema_for!(ActorConfig))?,
        ),
        (
            "eval".into(),
            serde_json::to_value(schemars::schema_for!(EvalConfig))?,
        ),
        (
            "cluster".into(),
            serde_json::to_value(schemars::schema_for!(ClusterConfig))?,
        ),
        (
            "replay".into(),
            serde_json::to_value(schemars::schema_for!(ReplayConfig))?,
        ),
        (
            "learner".into(),
            serde_json::to_value(schemars::schema_for!(LearnerConfig))?,
        ),
    ])
}

/// The Markdown page.
pub fn render(sections: &[(String, Value)]) -> String {
    let mut out = String::from(
        "# Config reference\n\n\
         Every key of a run config (`deploy/configs/*.toml`; `--set key=value` overrides any), \
         with its type, its default (what a key left out means) and its doc comment. \
         Generated from the code: `target/debug/mmrl --config-reference > docs/config.md` \
         (a test fails when this page is stale). Units: env steps are agent steps summed \
         over the actors; frames = agent steps × action repeat; times in seconds. The \
         papers' values and the deviations from them: `docs/deviations.md`.\n",
    );
    for (name, schema) in sections {
        let mut renderer = Renderer {
            defs: schema.get("$defs").and_then(Value::as_object),
            out: String::new(),
        };
        renderer.section(name, schema, None);
        out.push_str(&renderer.out);
    }
    out
}

struct Renderer<'a> {
    defs: Option<&'a Map<String, Value>>,
    out: String,
}

/// One line of a doc comment's text for a table cell.
fn cell(text: &str) -> String {
    text.split("\n\n")
        .next()
        .unwrap_or_default()
        .replace('\n', " ")
        .replace('|', "\\|")
}

/// A default value as TOML would write it.
fn toml_value(value: &Value) -> String {
    match value {
        Value::Null => "none".into(),
        Value::Bool(b) => b.to_string(),
        Value::String(s) => format!("{s:?}"),
        Value::Number(n) => match (n.as_i64(), n.as_u64(), n.as_f64()) {
            (Some(i), _, _) => i.to_string(),
            (_, Some(u), _) => u.to_string(),
            (_, _, Some(f)) if f64::from(f as f32) == f => format!("{:?}", f as f32),
            (_, _, Some(f)) => format!("{f:?}"),
            _ => n.to_string(),
        },
        Value::Array(items) => format!(
            "[{}]",
            items.iter().map(toml_value).collect::<Vec<_>>().join(", ")
        ),
        Value::Object(map) => {
            let fields: Vec<String> = map
                .iter()
                .map(|(k, v)| format!("{k} = {}", toml_value(v)))
                .collect();
            format!("{{ {} }}", fields.join(", "))
        }
    }
}

impl<'a> Renderer<'a> {
    /// A schema with its `$ref` followed.
    fn resolve(&self, schema: &'a Value) -> &'a Value {
        match schema
            .get("$ref")
            .and_then(Value::as_str)
            .and_then(|r| r.strip_prefix("#/$defs/"))
        {
            Some(name) => self.defs.and_then(|d| d.get(name)).unwrap_or(schema),
            None => schema,
        }
    }

    /// The non-null alternative of an `Option<T>` (`anyOf: [T, null]`), else the schema.
    fn unwrap_optional(&self, schema: &'a Value) -> (&'a Value, bool) {
        if let Some(alts) = schema.get("anyOf").and_then(Value::as_array) {
            let some: Vec<&Value> = alts
                .iter()
                .filter(|a| a.get("type").and_then(Value::as_str) != Some("null"))
                .collect();
            if some.len() == 1 && alts.len() == 2 {
                return (some[0], true);
            }
        }
        (schema, false)
    }

    /// The variants of a tagged enum: (tag value, variant schema).
    fn tagged(&self, schema: &'a Value) -> Option<Vec<(String, &'a Value)>> {
        let variants = self.resolve(schema).get("oneOf")?.as_array()?;
        variants
            .iter()
            .map(|v| {
                Some((
                    v.get("properties")?
                        .get("kind")?
                        .get("const")?
                        .as_str()?
                        .to_string(),
                    v,
                ))
            })
            .collect()
    }

    /// The allowed strings of a plain enum.
    fn choices(&self, schema: &Value) -> Option<Vec<String>> {
        let schema = self.resolve(schema);
        if let Some(values) = schema.get("enum").and_then(Value::as_array) {
            return values
                .iter()
                .map(|v| v.as_str().map(|s| format!("{s:?}")))
                .collect();
        }
        let variants = schema.get("oneOf")?.as_array()?;
        variants
            .iter()
            .map(|v| {
                v.get("const")
                    .and_then(Value::as_str)
                    .map(|s| format!("{s:?}"))
                    .or_else(|| {
                        let values = v.get("enum")?.as_array()?;
                        Some(
                            values
                                .iter()
                                .filter_map(Value::as_str)
                                .map(|s| format!("{s:?}"))
                                .collect::<Vec<_>>()
                                .join(" \\| "),
                        )
                    })
            })
            .collect()
    }

    /// Whether a property is a table of its own (rendered as a subsection).
    fn is_table(&self, schema: &'a Value) -> bool {
        let inner = self.resolve(self.unwrap_optional(schema).0);
        inner.get("properties").is_some() || self.tagged(inner).is_some()
    }

    fn type_name(&self, schema: &'a Value, path: &str) -> String {
        let (inner, optional) = self.unwrap_optional(schema);
        let resolved = self.resolve(inner);
        let name = if self.is_table(inner) {
            format!("table, see `[{path}]`")
        } else if let Some(choices) = self.choices(inner) {
            format!("one of {}", choices.join(", "))
        } else {
            match resolved.get("type") {
                Some(Value::String(t)) if t == "array" => {
                    let items = resolved
                        .get("items")
                        .map_or("value".to_string(), |i| self.type_name(i, path));
                    format!("array of {items}")
                }
                Some(Value::String(t)) => t.clone(),
                Some(Value::Array(types)) => {
                    let types: Vec<&str> = types
                        .iter()
                        .filter_map(Value::as_str)
                        .filter(|t| *t != "null")
                        .collect();
                    let nullable = types.len() == 1
                        && resolved["type"].as_array().is_some_and(|a| a.len() == 2);
                    return format!(
                        "{}{}",
                        types.join(" or "),
                        if nullable || optional {
                            " (optional)"
                        } else {
                            ""
                        }
                    );
                }
                _ => "value".into(),
            }
        };
        if optional {
            format!("{name} (optional)")
        } else {
            name
        }
    }

    fn description(&self, schema: &Value) -> String {
        let own = schema.get("description").and_then(Value::as_str);
        let resolved = self.resolve(self.unwrap_optional(schema).0);
        cell(
            own.or_else(|| resolved.get("description").and_then(Value::as_str))
                .unwrap_or_default(),
        )
    }

    /// A `[path]` section: its keys' table, then its sub-tables.
    fn section(&mut self, path: &str, schema: &'a Value, tag: Option<&str>) {
        let schema = self.resolve(self.unwrap_optional(schema).0);
        if tag.is_none()
            && let Some(variants) = self.tagged(schema)
        {
            let about = schema
                .get("description")
                .and_then(Value::as_str)
                .map(cell)
                .unwrap_or_default();
            let kinds: Vec<String> = variants.iter().map(|(k, _)| format!("`{k}`")).collect();
            self.out.push_str(&format!(
                "\n## `[{path}]`\n\n{about} Chosen by `kind`: {}.\n",
                kinds.join(", ")
            ));
            for (kind, variant) in variants {
                self.section(path, variant, Some(&kind));
            }
            return;
        }
        let title = match tag {
            Some(kind) => format!("`[{path}]` with `kind = \"{kind}\"`"),
            None => format!("`[{path}]`"),
        };
        let about = schema
            .get("description")
            .and_then(Value::as_str)
            .map(cell)
            .unwrap_or_default();
        self.out.push_str(&format!("\n## {title}\n\n"));
        if !about.is_empty() {
            self.out.push_str(&format!("{about}\n\n"));
        }
        let Some(properties) = schema.get("properties").and_then(Value::as_object) else {
            self.out.push_str("(no keys)\n");
            return;
        };
        self.out
            .push_str("| key | type | default | meaning |\n|---|---|---|---|\n");
        let mut tables = Vec::new();
        for (key, property) in properties {
            if tag.is_some() && key == "kind" {
                continue;
            }
            let sub = format!("{path}.{key}");
            let default = match property.get("default") {
                Some(value) if self.tagged(self.unwrap_optional(property).0).is_some() => {
                    match value.get("kind") {
                        Some(kind) => format!("`kind = {}`, see below", toml_value(kind)),
                        None => "see below".to_string(),
                    }
                }
                Some(_) if self.is_table(property) => "see below".to_string(),
                Some(value) => format!("`{}`", toml_value(value)),
                None if schema
                    .get("required")
                    .and_then(Value::as_array)
                    .is_some_and(|r| r.iter().any(|k| k == key)) =>
                {
                    "required".into()
                }
                None => "none".into(),
            };
            self.out.push_str(&format!(
                "| `{key}` | {} | {default} | {} |\n",
                self.type_name(property, &sub),
                self.description(property)
            ));
            if self.is_table(property) {
                tables.push((sub, property));
            }
        }
        for (sub, property) in tables {
            self.section(&sub, property, None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_run_section_renders_every_key_with_its_type_default_and_doc() {
        let schema = serde_json::to_value(schemars::schema_for!(RunSection)).unwrap();
        let page = render(&[("run".to_string(), schema)]);
        assert!(page.contains("## `[run]`"), "{page}");
        assert!(
            page.contains(
                "| `max_seconds` | number | `1800.0` | Stop after this many seconds of wall time. |"
            ),
            "{page}"
        );
        assert!(
            page.contains("| `on_learner_crash` | one of \"stop\", \"restart\""),
            "{page}"
        );
        assert!(
            page.contains("| `tensorboard` | boolean | `true` |"),
            "{page}"
        );
        assert!(
            page.contains("| `seed` | integer (optional) | `none` |"),
            "{page}"
        );
        for key in [
            "actors",
            "evaluators",
            "max_env_steps",
            "hang_timeout_s",
            "dir",
            "id",
        ] {
            assert!(
                page.contains(&format!("| `{key}` |")),
                "{key} missing:\n{page}"
            );
        }
    }

    #[test]
    fn defaults_read_as_toml() {
        assert_eq!(toml_value(&serde_json::json!(0.9900000095367432)), "0.99");
        assert_eq!(toml_value(&serde_json::json!(1e-8)), "1e-8");
        assert_eq!(
            toml_value(&serde_json::json!(["image", "proprio"])),
            "[\"image\", \"proprio\"]"
        );
        assert_eq!(
            toml_value(&serde_json::json!({"kind": "fixed", "std": 0.2})),
            "{ kind = \"fixed\", std = 0.2 }"
        );
        assert_eq!(toml_value(&Value::Null), "none");
    }
}
