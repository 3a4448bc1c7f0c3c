//! The run's metric namespace and the one writer of its CSV files.
//!
//! Every metric a process writes is named `<group>/<name>`:
//!
//! | group | what | written by |
//! |---|---|---|
//! | `train/` | training statistics and counters (Q means, gradient norms, α, updates, policy version) | learner, launcher |
//! | `losses/` | every loss an agent minimises | learner |
//! | `eval/` | evaluation rounds (mean return, success rate) | launcher |
//! | `perf/` | rates and clocks (updates/s, batch waits, wall time) | learner, launcher |
//! | `replay/` | the replay's counters (size, samples, waits, refused steps by reason) | learner, launcher |
//!
//! The same concept has the same name in every agent (`losses/critic_loss` for MERL,
//! SAC-state and CoRAL alike), and TensorBoard's tags are the column names. Every CSV of a
//! run begins with [`AGENT_STEP`] (agent steps summed over the actors) and [`FRAME`] (env
//! frames = agent steps × action repeat, the papers' x-axis).
//!
//! [`CsvLog`] appends whole rows (a row torn by a killed writer is cut off on open); a file
//! written under an earlier header (a run resumed by a newer build) is rewritten under the
//! new one first, its columns matched by name through the writer's table of renamed
//! columns and `frame` filled in from `agent_step`.

use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Agent steps summed over the actors (the replay's inserted steps), the first column of
/// every CSV.
pub const AGENT_STEP: &str = "agent_step";
/// Env frames = agent steps × action repeat, the second column of every CSV.
pub const FRAME: &str = "frame";

/// Env frames after `agent_steps` agent steps at `action_repeat`.
pub fn frames(agent_steps: u64, action_repeat: u32) -> u64 {
    agent_steps.saturating_mul(u64::from(action_repeat.max(1)))
}

/// A CSV file of one header, appended to a whole row at a time.
#[derive(Debug)]
pub struct CsvLog {
    path: PathBuf,
    file: std::fs::File,
    columns: usize,
}

/// Why a CSV could not be opened or written.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    /// Reading, rewriting or appending to the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The CSV file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A row has another number of fields than the header.
    #[error("{path}: a row of {got} fields under a header of {expected}")]
    RowLength {
        /// The CSV file.
        path: String,
        /// Columns of the header.
        expected: usize,
        /// Fields given.
        got: usize,
    },
}

impl CsvLog {
    /// Opens `path` for appending rows under `header`. A new or empty file gets the header;
    /// an existing one has a torn last row cut off, and if it was written under another
    /// header, is rewritten under this one (atomically): each old column is renamed through
    /// `renamed` (`(old, new)` pairs) and kept where `header` has it, `frame` is computed
    /// from `agent_step` at `action_repeat` where the file had none, and columns new to
    /// `header` are left empty.
    pub fn open(
        path: &Path,
        header: &[&str],
        renamed: &[(&str, &str)],
        action_repeat: u32,
    ) -> Result<Self, CsvError> {
        let io = |source| CsvError::Io {
            path: path.display().to_string(),
            source,
        };
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .read(true)
            .append(true)
            .open(path)
            .map_err(io)?;
        let mut text = String::new();
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        file.read_to_string(&mut text).map_err(io)?;
        let whole = &text[..text.rfind('\n').map_or(0, |at| at + 1)];
        let line = header.join(",");
        let existing_header = whole.lines().next();
        if existing_header == Some(line.as_str()) {
            if whole.len() < text.len() {
                file.set_len(whole.len() as u64).map_err(io)?;
            }
        } else {
            let migrated = match existing_header {
                None => format!("{line}\n"),
                Some(_) => migrate(whole, header, renamed, action_repeat),
            };
            let partial = path.with_extension("csv.migrating");
            std::fs::write(&partial, migrated).map_err(io)?;
            std::fs::rename(&partial, path).map_err(io)?;
            file = std::fs::OpenOptions::new()
                .append(true)
                .open(path)
                .map_err(io)?;
        }
        Ok(CsvLog {
            path: path.to_path_buf(),
            file,
            columns: header.len(),
        })
    }

    /// Appends one row (written whole in one call: the metrics exporter tails these files).
    pub fn write_row(&mut self, fields: &[String]) -> Result<(), CsvError> {
        if fields.len() != self.columns {
            return Err(CsvError::RowLength {
                path: self.path.display().to_string(),
                expected: self.columns,
                got: fields.len(),
            });
        }
        let mut line = fields.join(",");
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.flush())
            .map_err(|source| CsvError::Io {
                path: self.path.display().to_string(),
                source,
            })
    }
}

/// `whole` (a header and whole rows) under `header`: see [`CsvLog::open`].
fn migrate(whole: &str, header: &[&str], renamed: &[(&str, &str)], action_repeat: u32) -> String {
    let mut lines = whole.lines();
    let old: Vec<&str> = lines
        .next()
        .unwrap_or_default()
        .split(',')
        .map(|name| {
            renamed
                .iter()
                .find(|(from, _)| *from == name)
                .map_or(name, |(_, to)| *to)
        })
        .collect();
    let at = |name: &str| old.iter().position(|c| *c == name);
    let agent_step = at(AGENT_STEP);
    let mut out = header.join(",");
    out.push('\n');
    for row in lines {
        let fields: Vec<&str> = row.split(',').collect();
        if fields.len() != old.len() {
            continue;
        }
        let values: Vec<String> = header
            .iter()
            .map(|name| match at(name) {
                Some(column) => fields[column].to_string(),
                None if *name == FRAME => agent_step
                    .and_then(|column| fields[column].parse::<f64>().ok())
                    .map_or(String::new(), |steps| {
                        frames(steps as u64, action_repeat).to_string()
                    }),
                None => String::new(),
            })
            .collect();
        out.push_str(&values.join(","));
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("mmrl-csv-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("log.csv")
    }

    #[test]
    fn rows_append_under_one_header_and_a_torn_row_is_cut() {
        let path = scratch("append");
        let header = [AGENT_STEP, FRAME, "eval/mean_return"];
        let mut log = CsvLog::open(&path, &header, &[], 2).unwrap();
        log.write_row(&["10".into(), "20".into(), "1.5".into()])
            .unwrap();
        assert!(matches!(
            log.write_row(&["1".into()]),
            Err(CsvError::RowLength {
                expected: 3,
                got: 1,
                ..
            })
        ));
        drop(log);
        // A writer killed mid-row leaves no newline.
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        file.write_all(b"11,2").unwrap();
        let mut log = CsvLog::open(&path, &header, &[], 2).unwrap();
        log.write_row(&["12".into(), "24".into(), "2.5".into()])
            .unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "agent_step,frame,eval/mean_return\n10,20,1.5\n12,24,2.5\n"
        );
    }

    #[test]
    fn a_file_of_an_earlier_header_is_rewritten_under_the_new_one() {
        let path = scratch("migrate");
        std::fs::write(
            &path,
            "policy_version,env_steps,mean_return,gone\n1,100,3.5,x\n2,200,4.5,y\n3,30",
        )
        .unwrap();
        let renamed = [
            ("policy_version", "eval/policy_version"),
            ("env_steps", AGENT_STEP),
            ("mean_return", "eval/mean_return"),
        ];
        let header = [
            AGENT_STEP,
            FRAME,
            "eval/policy_version",
            "eval/mean_return",
            "eval/new",
        ];
        let mut log = CsvLog::open(&path, &header, &renamed, 4).unwrap();
        log.write_row(&[
            "300".into(),
            "1200".into(),
            "3".into(),
            "5.5".into(),
            "1".into(),
        ])
        .unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "agent_step,frame,eval/policy_version,eval/mean_return,eval/new\n\
             100,400,1,3.5,\n200,800,2,4.5,\n300,1200,3,5.5,1\n"
        );
        assert_eq!(frames(7, 0), 7, "no repeat counts as 1");
    }
}
