//! The checks before a run starts: every process checks its own sections of the config
//! (`mmrl-actor spec`, `mmrl-replay --check`, `mmrl-learner --check`), the resolved config
//! is written back into the run directory, and a run whose id is live on this host is
//! refused. Nothing here starts a process that runs.

use std::path::Path;

use anyhow::{Context, Result, bail};

use super::{Checked, Run};

/// Everything before the first process starts: the config checks, a live run with this
/// id refused (a refused run leaves no directory behind), the run announced, and the
/// shared-memory files of this run's earlier launches and of dead runs removed.
pub fn prepare(run: &Run) -> Result<Checked> {
    let checked = match run
        .check()
        .and_then(|c| refuse_live_run(&run.id).map(|()| c))
    {
        Ok(checked) => checked,
        Err(err) => {
            if run.fresh_dir {
                std::fs::remove_dir_all(&run.dir).ok();
            }
            return Err(err);
        }
    };
    for line in &checked.learner_lines {
        println!("mmrl: {line}");
    }
    println!("mmrl: run {} in {}", run.id, run.dir.display());
    println!("mmrl: {}", checked.spec_line);
    mmrl_shared::ipc::remove_run_leftovers(&run.id)?;
    let dead = mmrl_shared::ipc::remove_dead_runs_leftovers();
    if dead.runs > 0 {
        println!(
            "mmrl: removed {} shared-memory files of {} dead earlier run(s)",
            dead.files, dead.runs
        );
    }
    Ok(checked)
}

impl Run {
    /// Every process checks its own sections of the config, starting nothing that runs:
    /// `mmrl-actor spec` (which also writes `spec.toml`), `mmrl-replay --check`,
    /// `mmrl-learner --check`. Returns the spec line, or the first refusal with its
    /// owner's message (which names the key).
    pub fn check(&self) -> Result<Checked> {
        let config = self.dir.join("config.toml");
        let spec = self.spec_path();
        // Each process also writes its sections with every default filled in: config.toml
        // becomes the fully resolved config (what the processes then read).
        let resolved = self.dir.join(".resolved");
        std::fs::create_dir_all(&resolved)
            .with_context(|| format!("creating {}", resolved.display()))?;
        let (actor_sections, replay_section, learner_section) = (
            resolved.join("actor.toml"),
            resolved.join("replay.toml"),
            resolved.join("learner.toml"),
        );
        let spec_line = self.preflight(
            "mmrl-actor",
            &self.binaries.actor,
            &[
                "spec".as_ref(),
                "--config".as_ref(),
                config.as_os_str(),
                "--out".as_ref(),
                spec.as_os_str(),
                "--resolved".as_ref(),
                actor_sections.as_os_str(),
            ],
        )?;
        self.preflight(
            "mmrl-replay",
            &self.binaries.replay,
            &[
                "--check".as_ref(),
                "--run-id".as_ref(),
                self.id.as_ref(),
                "--spec".as_ref(),
                spec.as_os_str(),
                "--config".as_ref(),
                self.replay_config.as_os_str(),
                "--resolved".as_ref(),
                replay_section.as_os_str(),
            ],
        )?;
        let learner = self.preflight(
            "mmrl-learner",
            &self.binaries.learner,
            &[
                "--check".as_ref(),
                "--config".as_ref(),
                self.learner_config.as_os_str(),
                "--run-dir".as_ref(),
                self.dir.as_os_str(),
                "--spec".as_ref(),
                spec.as_os_str(),
                "--resolved".as_ref(),
                learner_section.as_os_str(),
            ],
        )?;
        self.write_resolved(&actor_sections, &replay_section, &learner_section)?;
        std::fs::remove_dir_all(&resolved).ok();
        // `learner device: …` and any `warning: …` (a GPU-sized agent on the CPU).
        let learner_lines: Vec<String> = learner
            .lines()
            .map(str::trim)
            .filter(|l| l.starts_with("learner device:") || l.starts_with("warning:"))
            .map(String::from)
            .collect();
        let learner_device = learner_lines
            .iter()
            .find_map(|l| l.strip_prefix("learner device:"))
            .map_or_else(|| "unknown".to_string(), |d| d.trim().to_string());
        Ok(Checked {
            spec_line,
            learner_device,
            learner_lines,
        })
    }

    /// Writes `config.toml` (and `replay.toml`, `learner.toml`) as the fully resolved
    /// config: `[run]` and `[cluster]` as the launcher read them, every other section as
    /// its process resolved it (every default filled in). `mmrl --resume` reads it back:
    /// a hub resumes as a hub, with its links and certificates.
    fn write_resolved(&self, actor: &Path, replay: &Path, learner: &Path) -> Result<()> {
        let read = |path: &Path| -> Result<toml::Table> {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))
        };
        let mut table = toml::Table::new();
        table.insert(
            "run".into(),
            toml::Value::try_from(&self.file.run).context("serialising [run]")?,
        );
        table.insert(
            "cluster".into(),
            toml::Value::try_from(&self.file.cluster).context("serialising [cluster]")?,
        );
        table.extend(read(actor)?);
        let (replay, learner) = (read(replay)?, read(learner)?);
        std::fs::write(&self.replay_config, toml::to_string(&replay)?)
            .context("writing replay.toml")?;
        std::fs::write(&self.learner_config, toml::to_string(&learner)?)
            .context("writing learner.toml")?;
        table.insert("replay".into(), toml::Value::Table(replay));
        table.insert("learner".into(), toml::Value::Table(learner));
        std::fs::write(self.dir.join("config.toml"), toml::to_string(&table)?)
            .context("writing config.toml")?;
        Ok(())
    }

    /// Runs a checking command before the run starts; fails with its output.
    fn preflight(&self, what: &str, program: &Path, args: &[&std::ffi::OsStr]) -> Result<String> {
        let out = std::process::Command::new(program)
            .args(args)
            .output()
            .with_context(|| format!("running {}", program.display()))?;
        if !out.status.success() {
            bail!(
                "{what} refused the config:\n{}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
    }
}

/// Fails when processes of a run with this id are alive on this host: the id namespaces
/// every shared-memory service, so a second run with it would join the first one's.
pub fn refuse_live_run(run_id: &str) -> Result<()> {
    let live = mmrl_shared::ipc::live_nodes(run_id)
        .with_context(|| format!("listing the processes of run {run_id}"))?
        .len();
    if live > 0 {
        bail!(
            "a run with id {run_id} is already running on this host ({live} live processes): choose another run.id"
        );
    }
    Ok(())
}
