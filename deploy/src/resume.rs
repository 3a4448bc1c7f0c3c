//! What a resumed run (`mmrl --resume RUN_DIR`) takes over from its earlier launches: the
//! launcher-written CSVs (their headers here, in the run's metric namespace), appended to
//! through [`mmrl_shared::metrics::CsvLog`] (a row torn by a killed launcher is cut off
//! first; a file of an earlier build's header is rewritten under this one),
//! the evaluation rounds and training episodes already recorded (for the summary and the
//! checks), the wall time already spent, and the launch count (`launches`, which the
//! actors' seeds mix in so that a new launch does not replay the first one's episodes).

use std::path::Path;

use mmrl_shared::metrics::{AGENT_STEP, FRAME};

/// `episodes.csv`'s header: one row per finished episode (training and evaluation).
pub const EPISODES_HEADER: [&str; 11] = [
    AGENT_STEP,
    FRAME,
    "perf/wall_s",
    "actor",
    "env_slot",
    "episode",
    "eval",
    "policy_version",
    "length",
    "return",
    "success",
];
/// `episodes.csv` columns of earlier builds and their names now.
pub const EPISODES_RENAMED: &[(&str, &str)] =
    &[("wall_s", "perf/wall_s"), ("env_steps", AGENT_STEP)];
/// `eval.csv`'s header: one row per evaluation round.
pub const EVAL_HEADER: [&str; 5] = [
    AGENT_STEP,
    FRAME,
    "eval/policy_version",
    "eval/mean_return",
    "eval/success_rate",
];
/// `eval.csv` columns of earlier builds and their names now.
pub const EVAL_RENAMED: &[(&str, &str)] = &[
    ("policy_version", "eval/policy_version"),
    ("env_steps", AGENT_STEP),
    ("mean_return", "eval/mean_return"),
    ("success_rate", "eval/success_rate"),
];
/// `progress.csv`'s columns before the replay's refusal counts (`replay/dropped_<reason>`).
pub const PROGRESS_HEADER: [&str; 10] = [
    AGENT_STEP,
    FRAME,
    "perf/unix_s",
    "perf/wall_s",
    "replay/size",
    "replay/samples",
    "replay/insert_waits",
    "replay/sample_waits",
    "replay/rejected",
    "train/update",
];
/// `progress.csv` columns of earlier builds and their names now (and `dropped_<reason>`
/// → `replay/dropped_<reason>`, [`progress_renamed`]).
const PROGRESS_RENAMED: &[(&str, &str)] = &[
    ("unix_s", "perf/unix_s"),
    ("wall_s", "perf/wall_s"),
    ("env_steps", AGENT_STEP),
    ("replay_size", "replay/size"),
    ("samples", "replay/samples"),
    ("insert_waits", "replay/insert_waits"),
    ("sample_waits", "replay/sample_waits"),
    ("rejected", "replay/rejected"),
    ("updates", "train/update"),
];
/// The file counting a run's launches.
const LAUNCHES: &str = "launches";

/// `progress.csv`'s renamed columns, with each refusal reason's (`dropped_nan_reward` →
/// `replay/dropped_nan_reward`) for `reasons`.
pub fn progress_renamed(reasons: &[String]) -> Vec<(String, String)> {
    PROGRESS_RENAMED
        .iter()
        .map(|(old, new)| ((*old).to_string(), (*new).to_string()))
        .chain(
            reasons
                .iter()
                .map(|reason| (reason.clone(), format!("replay/{reason}"))),
        )
        .collect()
}

/// One evaluation round: the mean over its episodes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalPoint {
    pub version: u64,
    pub env_steps: u64,
    pub mean_return: f64,
    pub success_rate: f64,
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

/// The column `name` of `header`, under its name now or an earlier one (`renamed`), so
/// that a resumed run's file of an earlier build reads the same before it is rewritten.
fn column(header: &[String], name: &str, renamed: &[(&str, &str)]) -> Option<usize> {
    header
        .iter()
        .position(|c| c == name || renamed.iter().any(|(old, new)| *new == name && c == old))
}

/// The value of `column` in the last whole row of `progress.csv`, if it parses.
fn last_progress_value<T: std::str::FromStr>(path: &Path, column_name: &str) -> Option<T> {
    let (header, rows) = rows(path);
    column(&header, column_name, PROGRESS_RENAMED)
        .and_then(|at| rows.last()?.get(at)?.parse::<T>().ok())
}

/// Wall seconds the run had spent when its last `progress.csv` row was written (0 without
/// one).
pub fn wall_seconds(run_dir: &Path) -> f64 {
    last_progress_value::<f64>(&run_dir.join("progress.csv"), "perf/wall_s")
        .filter(|s| s.is_finite() && *s >= 0.0)
        .unwrap_or(0.0)
}

/// The env steps the run's last `progress.csv` row reported (0 without one): a resumed
/// run's count until its restored replay reports again.
pub fn env_steps(run_dir: &Path) -> u64 {
    last_progress_value(&run_dir.join("progress.csv"), AGENT_STEP).unwrap_or(0)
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
            column(&header, "eval/policy_version", EVAL_RENAMED),
            column(&header, AGENT_STEP, EVAL_RENAMED),
            column(&header, "eval/mean_return", EVAL_RENAMED),
            column(&header, "eval/success_rate", EVAL_RENAMED),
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
            column(&header, "eval", EPISODES_RENAMED),
            column(&header, "policy_version", EPISODES_RENAMED),
            column(&header, "return", EPISODES_RENAMED),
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
    fn evaluations_are_read_back_from_this_build_s_and_an_earlier_one_s_eval_csv() {
        let dir = scratch("csv");
        let path = dir.join("eval.csv");
        std::fs::write(
            &path,
            format!(
                "{}\n0,0,0,99.5,0.0000\n1200,2400,12,300.0,0.5000\n",
                EVAL_HEADER.join(",")
            ),
        )
        .unwrap();
        let expected = EvalPoint {
            version: 12,
            env_steps: 1200,
            mean_return: 300.0,
            success_rate: 0.5,
        };
        let earlier = Earlier::read(&dir);
        assert_eq!(earlier.eval_points.len(), 2);
        assert_eq!(earlier.eval_points[1], expected);
        std::fs::write(
            &path,
            "policy_version,env_steps,mean_return,success_rate\n0,0,99.5,0.0000\n12,1200,300.0,0.5000\n",
        )
        .unwrap();
        assert_eq!(
            Earlier::read(&dir).eval_points[1],
            expected,
            "an earlier build's"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn earlier_episodes_wall_time_and_launches_are_read_back() {
        let dir = scratch("earlier");
        std::fs::write(
            dir.join("episodes.csv"),
            format!("{}\n0,0,2.7,0,0,0,1,0,125,149.1,0\n125,250,3.0,0,0,1,0,0,125,80.5,0\n900,1800,9.0,0,0,2,0,7,125,300.0,1\n", EPISODES_HEADER.join(",")),
        )
        .unwrap();
        std::fs::write(
            dir.join("progress.csv"),
            "agent_step,frame,perf/unix_s,perf/wall_s\n700,1400,1.0,7.5\n900,1800,2.0,17.25\n",
        )
        .unwrap();
        let earlier = Earlier::read(&dir);
        assert_eq!((earlier.train_episodes, earlier.max_train_version), (2, 7));
        assert_eq!(earlier.train_returns_random, vec![80.5]);
        assert_eq!(wall_seconds(&dir), 17.25);
        assert_eq!(env_steps(&dir), 900);
        std::fs::write(
            dir.join("progress.csv"),
            "unix_s,wall_s,env_steps\n1.0,7.5,700\n2.0,17.25,900\n",
        )
        .unwrap();
        assert_eq!(
            (wall_seconds(&dir), env_steps(&dir)),
            (17.25, 900),
            "an earlier build's progress.csv"
        );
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
