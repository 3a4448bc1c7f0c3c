//! What a resumed run (`mmrl --resume RUN_DIR`) takes over from its earlier launches: the
//! launcher-written CSVs, appended to (a row torn by a killed launcher is cut off first),
//! the evaluation rounds and training episodes already recorded (for the summary and the
//! checks), the wall time already spent, and the launch count (`launches`, which the
//! actors' seeds mix in so that a new launch does not replay the first one's episodes).

use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

/// `episodes.csv`'s header.
pub const EPISODES_HEADER: &str =
    "wall_s,actor,env_slot,episode,eval,policy_version,length,return,success,env_steps";
/// `eval.csv`'s header.
pub const EVAL_HEADER: &str = "policy_version,env_steps,mean_return,success_rate";
/// The file counting a run's launches.
const LAUNCHES: &str = "launches";

/// One evaluation round: the mean over its episodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalPoint {
    pub version: u64,
    pub env_steps: u64,
    pub mean_return: f64,
    pub success_rate: f64,
}

/// Opens a CSV for appending whole rows: writes `header` into a new or empty file, and cuts
/// a torn last row (no newline: its writer died mid-row) off an existing one.
pub fn append_csv(path: &Path, header: &str) -> std::io::Result<std::fs::File> {
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .read(true)
        .append(true)
        .open(path)?;
    let len = file.metadata()?.len();
    if len == 0 {
        file.write_all(format!("{header}\n").as_bytes())?;
        return Ok(file);
    }
    let mut text = Vec::with_capacity(len as usize);
    file.seek(SeekFrom::Start(0))?;
    file.read_to_end(&mut text)?;
    if text.last() != Some(&b'\n') {
        let keep = text
            .iter()
            .rposition(|&b| b == b'\n')
            .map_or(0, |at| at + 1);
        file.set_len(keep as u64)?;
        if keep == 0 {
            file.write_all(format!("{header}\n").as_bytes())?;
        }
    }
    Ok(file)
}

/// The rows of a CSV as (header, rows of fields), whole lines only.
fn rows(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let whole = &text[..text.rfind('\n').map_or(0, |at| at + 1)];
    let mut lines = whole.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap_or_default()
        .split(',')
        .map(str::to_string)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(str::to_string).collect::<Vec<_>>())
        .filter(|r| r.len() == header.len())
        .collect();
    (header, rows)
}

fn column(header: &[String], name: &str) -> Option<usize> {
    header.iter().position(|c| c == name)
}

/// The value of `column` in the last whole row of a CSV, if it parses.
fn last_value<T: std::str::FromStr>(path: &Path, column_name: &str) -> Option<T> {
    let (header, rows) = rows(path);
    column(&header, column_name).and_then(|at| rows.last()?.get(at)?.parse::<T>().ok())
}

/// Wall seconds the run had spent when its last `progress.csv` row was written (0 without
/// one).
pub fn wall_seconds(run_dir: &Path) -> f64 {
    last_value::<f64>(&run_dir.join("progress.csv"), "wall_s")
        .filter(|s| s.is_finite() && *s >= 0.0)
        .unwrap_or(0.0)
}

/// The env steps the run's last `progress.csv` row reported (0 without one): a resumed
/// run's count until its restored replay reports again.
pub fn env_steps(run_dir: &Path) -> u64 {
    last_value(&run_dir.join("progress.csv"), "env_steps").unwrap_or(0)
}

/// The next launch number of a run (1 for a new one), recorded in its `launches` file.
pub fn next_launch(run_dir: &Path, resumed: bool) -> std::io::Result<u64> {
    let before = if resumed {
        std::fs::read_to_string(run_dir.join(LAUNCHES))
            .ok()
            .and_then(|t| t.trim().parse::<u64>().ok())
            .unwrap_or(1)
    } else {
        0
    };
    let launch = before + 1;
    std::fs::write(run_dir.join(LAUNCHES), format!("{launch}\n"))?;
    Ok(launch)
}

/// What the earlier launches of a run recorded.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Earlier {
    /// Evaluation rounds (`eval.csv`).
    pub eval_points: Vec<EvalPoint>,
    /// Training episodes finished (`episodes.csv`, eval = 0).
    pub train_episodes: u64,
    /// The newest policy version a training episode ran.
    pub max_train_version: u64,
    /// Returns of the training episodes of the random policy (version 0).
    pub train_returns_random: Vec<f64>,
}

impl Earlier {
    /// Reads `eval.csv` and `episodes.csv` of a run directory (missing files: nothing).
    pub fn read(run_dir: &Path) -> Self {
        let mut earlier = Earlier::default();
        let (header, evals) = rows(&run_dir.join("eval.csv"));
        if let (Some(v), Some(s), Some(r), Some(w)) = (
            column(&header, "policy_version"),
            column(&header, "env_steps"),
            column(&header, "mean_return"),
            column(&header, "success_rate"),
        ) {
            for row in &evals {
                if let (Ok(version), Ok(env_steps), Ok(mean_return), Ok(success_rate)) = (
                    row[v].parse(),
                    row[s].parse(),
                    row[r].parse(),
                    row[w].parse(),
                ) {
                    earlier.eval_points.push(EvalPoint {
                        version,
                        env_steps,
                        mean_return,
                        success_rate,
                    });
                }
            }
        }
        let (header, episodes) = rows(&run_dir.join("episodes.csv"));
        if let (Some(e), Some(v), Some(r)) = (
            column(&header, "eval"),
            column(&header, "policy_version"),
            column(&header, "return"),
        ) {
            for row in episodes.iter().filter(|row| row[e] == "0") {
                earlier.train_episodes += 1;
                let version = row[v].parse::<u64>().unwrap_or(0);
                earlier.max_train_version = earlier.max_train_version.max(version);
                if version == 0
                    && let Ok(ret) = row[r].parse::<f64>()
                {
                    earlier.train_returns_random.push(ret);
                }
            }
        }
        earlier
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("mmrl-resume-{name}-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn csvs_get_one_header_and_lose_only_a_torn_last_row() {
        let dir = scratch("csv");
        let path = dir.join("eval.csv");
        {
            let mut f = append_csv(&path, EVAL_HEADER).unwrap();
            f.write_all(b"0,0,99.5,0.0000\n10,1000,2").unwrap(); // the launcher died mid-row
        }
        let mut f = append_csv(&path, EVAL_HEADER).unwrap();
        f.write_all(b"12,1200,300.0,0.5000\n").unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text,
            format!("{EVAL_HEADER}\n0,0,99.5,0.0000\n12,1200,300.0,0.5000\n")
        );
        let earlier = Earlier::read(&dir);
        assert_eq!(earlier.eval_points.len(), 2);
        assert_eq!(
            earlier.eval_points[1],
            EvalPoint {
                version: 12,
                env_steps: 1200,
                mean_return: 300.0,
                success_rate: 0.5
            }
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn earlier_episodes_wall_time_and_launches_are_read_back() {
        let dir = scratch("earlier");
        std::fs::write(
            dir.join("episodes.csv"),
            format!("{EPISODES_HEADER}\n2.7,0,0,0,1,0,125,149.1,0,0\n3.0,0,0,1,0,0,125,80.5,0,125\n9.0,0,0,2,0,7,125,300.0,1,900\n"),
        )
        .unwrap();
        std::fs::write(
            dir.join("progress.csv"),
            "unix_s,wall_s,env_steps\n1.0,7.5,700\n2.0,17.25,900\n",
        )
        .unwrap();
        let earlier = Earlier::read(&dir);
        assert_eq!((earlier.train_episodes, earlier.max_train_version), (2, 7));
        assert_eq!(earlier.train_returns_random, vec![80.5]);
        assert_eq!(wall_seconds(&dir), 17.25);
        assert_eq!(env_steps(&dir), 900);
        assert_eq!(wall_seconds(&dir.join("none")), 0.0);
        assert_eq!(next_launch(&dir, false).unwrap(), 1);
        assert_eq!(next_launch(&dir, true).unwrap(), 2);
        assert_eq!(next_launch(&dir, true).unwrap(), 3);
        assert_eq!(
            next_launch(&dir, false).unwrap(),
            1,
            "a new run starts counting again"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
