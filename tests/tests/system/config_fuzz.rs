//! Config fuzzing through the real launcher: random edits of the real test config
//! (`deploy/configs/test.toml`): a deleted key, an unknown key, a value of the wrong type,
//! an out-of-range number, an unknown task, each given to `mmrl --check` (the launcher's
//! own validation and every process's check of its sections, exactly as before a run).
//! Each gives either "config ok" or a clear error naming the key (or the task), and in
//! both cases no process of the run starts and nothing is left: no shared-memory file of
//! the run, no run directory, no scratch folder. The edits come from a seeded generator
//! (`MMRL_CONFIG_FUZZ_SEED`, `MMRL_CONFIG_FUZZ_CASES` to explore more); the in-process
//! property test of `[run]` is in `deploy/src/config.rs`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use crate::support;

use std::process::Command;

use support::{Scratch, TestRun, binary};

/// xorshift64*: a small seeded generator, so that a failing case can be replayed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Every leaf of a table as a dotted path.
fn leaves(table: &toml::Table, prefix: &str, out: &mut Vec<String>) {
    for (key, value) in table {
        let path = if prefix.is_empty() {
            key.clone()
        } else {
            format!("{prefix}.{key}")
        };
        match value {
            toml::Value::Table(inner) => leaves(inner, &path, out),
            _ => out.push(path),
        }
    }
}

/// Every table (dotted path, "" for the top).
fn tables(table: &toml::Table, prefix: &str, out: &mut Vec<String>) {
    out.push(prefix.to_string());
    for (key, value) in table {
        if let toml::Value::Table(inner) = value {
            let path = if prefix.is_empty() {
                key.clone()
            } else {
                format!("{prefix}.{key}")
            };
            tables(inner, &path, out);
        }
    }
}

fn table_at<'a>(table: &'a mut toml::Table, path: &str) -> &'a mut toml::Table {
    if path.is_empty() {
        return table;
    }
    path.split('.').fold(table, |t, key| {
        t.get_mut(key).and_then(toml::Value::as_table_mut).unwrap()
    })
}

fn split_last(path: &str) -> (&str, &str) {
    path.rsplit_once('.').unwrap_or(("", path))
}

/// One random edit: the new config, a description, and the word the error must contain
/// (`None`: the edit may be accepted; if refused, the error must still name the key).
fn edit(base: &toml::Table, rng: &mut Rng, case: u64) -> (toml::Table, String, String, bool) {
    let mut table = base.clone();
    let mut all_leaves = Vec::new();
    leaves(&table, "", &mut all_leaves);
    // Keep the run's own place and id: the test sets them.
    all_leaves.retain(|p| p != "run.dir" && p != "run.id");
    let mut all_tables = Vec::new();
    tables(&table, "", &mut all_tables);
    match rng.below(5) {
        0 => {
            let path = all_leaves[rng.below(all_leaves.len())].clone();
            let (parent, key) = split_last(&path);
            table_at(&mut table, parent).remove(key);
            (table, format!("delete {path}"), key.to_string(), false)
        }
        1 => {
            let parent = all_tables[rng.below(all_tables.len())].clone();
            let key = format!("fuzz_key_{case}");
            table_at(&mut table, &parent).insert(key.clone(), toml::Value::Integer(1));
            (table, format!("unknown key {parent}.{key}"), key, true)
        }
        2 => {
            let path = all_leaves[rng.below(all_leaves.len())].clone();
            let (parent, key) = split_last(&path);
            let slot = table_at(&mut table, parent);
            let wrong = match slot.get(key) {
                Some(toml::Value::Boolean(_)) => toml::Value::Array(vec![toml::Value::Integer(1)]),
                Some(toml::Value::Array(_)) => toml::Value::Boolean(true),
                _ => [
                    toml::Value::Boolean(true),
                    toml::Value::Array(vec![toml::Value::Integer(1)]),
                ][rng.below(2)]
                .clone(),
            };
            let text = format!("{key} = {wrong}");
            slot.insert(key.to_string(), wrong);
            (
                table,
                format!("wrong type {parent}.{text}"),
                key.to_string(),
                true,
            )
        }
        3 => {
            let numeric: Vec<&String> = all_leaves
                .iter()
                .filter(|p| {
                    let (parent, key) = split_last(p);
                    let mut copy = base.clone();
                    matches!(
                        table_at(&mut copy, parent).get(key),
                        Some(toml::Value::Integer(_) | toml::Value::Float(_))
                    )
                })
                .collect();
            let path = numeric[rng.below(numeric.len())].clone();
            let (parent, key) = split_last(&path);
            let value = [
                toml::Value::Integer(-1),
                toml::Value::Integer(0),
                toml::Value::Integer(1 << 40),
                toml::Value::Float(f64::NAN),
                toml::Value::Float(-0.5),
                toml::Value::Float(1e300),
            ][rng.below(6)]
            .clone();
            let text = format!("{path} = {value}");
            table_at(&mut table, parent).insert(key.to_string(), value);
            (
                table,
                format!("out of range {text}"),
                key.to_string(),
                false,
            )
        }
        _ => {
            let task = format!("dmc/no-such-task-{case}");
            table_at(&mut table, "env").insert("task".into(), toml::Value::String(task.clone()));
            (table, format!("unknown task {task}"), task, true)
        }
    }
}

#[test]
fn random_config_edits_give_a_valid_config_or_an_error_naming_the_key_before_anything_starts() {
    let seed = std::env::var("MMRL_CONFIG_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0x5eed_c0f1_u64);
    let cases = std::env::var("MMRL_CONFIG_FUZZ_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(8u64);
    let base: toml::Table = toml::from_str(
        &std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../deploy/configs/test.toml"
        ))
        .unwrap(),
    )
    .unwrap();
    let scratch = Scratch::new("config-fuzz");
    let runs = scratch.0.join("runs");
    let mut rng = Rng(seed | 1);
    let mut accepted = 0;
    for case in 0..cases {
        let (mut table, what, named, must_fail) = edit(&base, &mut rng, case);
        let run = TestRun::new(&format!("cfg{case}"));
        let run_table = table
            .entry("run")
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let run_table = run_table.as_table_mut().unwrap();
        run_table.insert("id".into(), toml::Value::String(run.0.clone()));
        run_table.insert(
            "dir".into(),
            toml::Value::String(runs.display().to_string()),
        );
        let path = scratch.0.join(format!("case-{case}.toml"));
        std::fs::write(&path, toml::to_string(&table).unwrap()).unwrap();
        let child = Command::new(binary("mmrl"))
            .arg("--check")
            .arg(&path)
            .env("RUST_BACKTRACE", "0")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let pid = child.id();
        let out = support::finish(child, std::time::Duration::from_secs(300));
        let (stdout, stderr) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        let context = format!("case {case} (seed {seed:#x}): {what}\n{stdout}\n{stderr}");
        if out.status.success() {
            assert!(!must_fail, "accepted: {context}");
            assert!(stdout.contains("mmrl: config ok"), "{context}");
            accepted += 1;
        } else {
            assert_eq!(out.status.code(), Some(2), "{context}");
            assert!(
                stderr.contains(&named),
                "the error does not name {named:?}: {context}"
            );
        }
        // Nothing started, nothing left.
        assert!(!stdout.contains("mmrl: run "), "a run started: {context}");
        assert!(
            mmrl_shared::ipc::run_files(&run).is_empty(),
            "shared memory of the run exists: {context}"
        );
        assert!(
            !runs.join(&run.0).exists(),
            "a run directory was left: {context}"
        );
        assert!(
            !std::env::temp_dir()
                .join(format!("mmrl-check-{pid}"))
                .exists(),
            "scratch folder left: {context}"
        );
        eprintln!(
            "case {case}: {what} -> {}",
            if out.status.success() {
                "ok"
            } else {
                "refused"
            }
        );
    }
    eprintln!("{accepted} of {cases} edits accepted");
}
