//! The end of a run: `summary.txt` (why it stopped, each process's restarts and hang kills,
//! env steps, updates, the final and the random policy's evaluation) and, in test mode, the
//! PASS/FAIL checks of every stage.

use std::path::Path;

use anyhow::{Context, Result};

use super::children::Child;
use super::monitor::Monitor;
use super::{Checked, Run};

/// How the run ended, as the report needs it.
pub struct Ending<'a> {
    /// Why it stopped.
    pub reason: &'a str,
    /// Every child, with its restarts and last exit.
    pub children: &'a [Child],
    /// Children killed after the shutdown grace period.
    pub killed: &'a [String],
    /// Whether anything failed.
    pub failed: bool,
    /// The run's shared-memory files still there after the cleanup.
    pub leftovers: usize,
}

/// Prints the summary and writes it to `summary.txt`; in test mode prints the checks too.
/// Returns whether the run succeeded (in test mode: every check passed).
pub fn write(run: &Run, checked: &Checked, monitor: &Monitor, ending: &Ending<'_>) -> Result<bool> {
    let summary = summary(run, checked, monitor, ending);
    print!("\n{summary}");
    std::fs::write(run.dir.join("summary.txt"), &summary).context("writing summary.txt")?;
    Ok(if run.test_mode {
        print_checks(&test_checks(run, monitor, ending))
    } else {
        !ending.failed
    })
}

/// The text of `summary.txt`.
pub fn summary(run: &Run, checked: &Checked, monitor: &Monitor, ending: &Ending<'_>) -> String {
    let mut summary = format!(
        "run {} — stopped: {}\nlearner device: {}\n\n",
        run.id, ending.reason, checked.learner_device
    );
    summary.push_str("| process | restarts | killed as hung | last exit |\n|---|---:|---:|---|\n");
    for child in ending.children {
        summary.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            child.kind.name(),
            child.restarts.total,
            child.hangs,
            child.last_exit.as_deref().unwrap_or("-")
        ));
    }
    // The evaluator's round 0 is the uniform random policy; without an evaluator, the
    // training episodes played before the first weights arrived stand in.
    let random = match monitor.eval_points.iter().find(|p| p.version == 0) {
        Some(p) => format!(
            "{:.2} (success rate {:.2}, evaluator)",
            p.mean_return, p.success_rate
        ),
        None if !monitor.train_returns_random.is_empty() => format!(
            "{:.2} (training episodes before the first weights)",
            monitor.train_returns_random.iter().sum::<f64>()
                / monitor.train_returns_random.len() as f64
        ),
        None => "-".to_string(),
    };
    let final_eval = monitor
        .eval_points
        .iter()
        .rev()
        .find(|p| p.version > 0)
        .map_or("-".to_string(), |p| {
            format!(
                "{:.2} (success rate {:.2}, policy version {})",
                p.mean_return, p.success_rate, p.version
            )
        });
    summary.push_str(&format!(
        "\nenv steps {} | updates {} | episodes {} | wall {:.0} s\nfinal eval return {final_eval}\nrandom policy return {random}\n",
        monitor.env_steps(),
        monitor.updates,
        monitor.episodes,
        monitor.wall_seconds()
    ));
    summary.push_str(&actor_hosts(&run.hosts_path()));
    summary
}

/// A hub's actor hosts, from the file its bridge keeps (`mmrl-bridge hub --hosts-file`):
/// a table, or nothing where there is no such file (one host, an actor host).
fn actor_hosts(path: &std::path::Path) -> String {
    let Ok(text) = std::fs::read_to_string(path) else {
        return String::new();
    };
    let mut table = String::from(
        "\n| actor host | steps | steps/s | latency p50 ms | latency p99 ms | state |\n\
         |---|---:|---:|---:|---:|---|\n",
    );
    let mut rows = 0;
    for line in text.lines().skip(1) {
        let fields: Vec<&str> = line.split('\t').collect();
        if let [host, steps, rate, p50, p99, state] = fields[..] {
            table.push_str(&format!(
                "| {host} | {steps} | {rate} | {p50} | {p99} | {state} |\n"
            ));
            rows += 1;
        }
    }
    if rows == 0 {
        table = "\nactor hosts: none joined\n".into();
    }
    table
}

/// The test mode's checks of every stage, each (what, passed).
pub fn test_checks(run: &Run, monitor: &Monitor, ending: &Ending<'_>) -> Vec<(&'static str, bool)> {
    let settings = &run.file.run;
    let replay = monitor.replay.unwrap_or_default();
    let nonempty = |dir: &Path| {
        std::fs::read_dir(dir)
            .map(|mut d| d.next().is_some())
            .unwrap_or(false)
    };
    let metrics_rows =
        std::fs::read_to_string(run.dir.join("metrics.csv")).map_or(0, |t| t.lines().count());
    // A task without an image modality renders nothing, so it has no video to write.
    let has_image = mmrl_shared::spec_file::SpecFile::read(&run.spec_path())
        .map(|spec| spec.has_image())
        .unwrap_or(true);
    let video = run.dir.join("videos").join("eval.gif").is_file();
    vec![
        (
            "all processes started and stayed up (no restart)",
            ending.children.iter().all(|c| c.restarts.total == 0),
        ),
        (
            "steps stored in the replay",
            replay.inserts > 0 && replay.size > 0,
        ),
        (
            "batches sampled by the learner",
            replay.samples > 0 && monitor.updates > 0,
        ),
        ("learner metrics written", metrics_rows >= 2),
        (
            "weight versions reached the actors",
            monitor.max_train_version >= 1,
        ),
        (
            "random-policy baseline evaluated",
            monitor.eval_points.iter().any(|p| p.version == 0),
        ),
        (
            "evaluation of learned weights reported",
            monitor.eval_points.iter().any(|p| p.version > 0),
        ),
        (
            if has_image {
                "eval video written"
            } else {
                "no eval video (the task has no image)"
            },
            video == has_image,
        ),
        (
            "learning curve plotted",
            run.dir.join("plots").join("learning_curve.png").is_file(),
        ),
        (
            "live TensorBoard metrics written (tb/)",
            !settings.tensorboard || has_events(&run.dir.join("tb")),
        ),
        (
            "learner checkpoint written",
            nonempty(&run.dir.join("checkpoints")),
        ),
        (
            "replay checkpoint written",
            nonempty(&run.dir.join("replay")),
        ),
        (
            "clean shutdown (every process exited 0, none killed)",
            ending.killed.is_empty() && !ending.failed,
        ),
        ("no shared-memory files left", ending.leftovers == 0),
    ]
}

/// Prints the checks as `PASS …`/`FAIL …` lines and `N passed, M failed`; returns whether
/// all passed.
pub fn print_checks(checks: &[(&str, bool)]) -> bool {
    println!();
    for (name, ok) in checks {
        println!("{} {name}", if *ok { "PASS" } else { "FAIL" });
    }
    let passed = checks.iter().filter(|(_, ok)| *ok).count();
    println!("{passed} passed, {} failed", checks.len() - passed);
    passed == checks.len()
}

/// Whether `dir` holds a non-empty TensorBoard event file.
fn has_events(dir: &Path) -> bool {
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .any(|entry| {
            entry
                .file_name()
                .to_string_lossy()
                .starts_with("events.out.tfevents.")
                && entry.metadata().is_ok_and(|m| m.len() > 0)
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hub_s_summary_lists_its_actor_hosts() {
        let dir = std::env::temp_dir().join(format!("mmrl-hosts-summary-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("hosts.tsv");
        assert_eq!(actor_hosts(&path), "");
        let header = "host\tsteps\tsteps_per_s\tlatency_p50_ms\tlatency_p99_ms\tstate\n";
        std::fs::write(
            &path,
            format!("{header}h0\t1200\t300.5\t2.5\t9.0\tconnected\n"),
        )
        .unwrap();
        assert!(actor_hosts(&path).contains("| h0 | 1200 | 300.5 | 2.5 | 9.0 | connected |"));
        std::fs::write(&path, header).unwrap();
        assert!(actor_hosts(&path).contains("none joined"));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn event_files_count_only_when_not_empty() {
        let dir = std::env::temp_dir().join(format!("mmrl-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(!has_events(&dir));
        std::fs::write(dir.join("events.out.tfevents.1.host"), b"").unwrap();
        assert!(!has_events(&dir), "an empty event file is not a metric");
        std::fs::write(dir.join("events.out.tfevents.2.host"), b"x").unwrap();
        assert!(has_events(&dir));
        assert!(!has_events(&dir.join("missing")));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
