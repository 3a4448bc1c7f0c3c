//! `coral-bench`: times CoRAL's full update (`CoralAgent::update_sequences`: the
//! representation step, then critics, actor, temperature and the Polyak target) on one
//! fixed in-memory `SequenceBatch`, for `benchmarks/coral/run.sh`, which runs the same
//! networks and losses in PyTorch (`benchmarks/coral/coral_torch.py`) beside it.
//!
//! Sizes: the CPU preset (`learner/configs/coral-cpu.toml`) and the paper's
//! (`learner/configs/coral.toml`, 32 × 32 sub-sequences); variants `v` (V-CoRAL:
//! contrastive image, reconstructed proprio), `p` (P-CoRAL) and `r` (reconstruction for
//! both, Dreamer-like, 64×64 frames). Frames are 76×76 for the contrastive variants (the
//! paper's renders, randomly cropped to 64), proprio 24 and action 6 (walker's sizes).
//!
//! Prints `key=value` lines: `<size>_<variant>_update_ms` (median of the timed updates
//! after the warm-ups), `<size>_<variant>_repr_ms` and `_sac_ms` (the two halves timed
//! apart), and `<size>_<variant>_params` (`group:count,...`, the parameter count of every
//! top-level module, which the PyTorch side must match). With `--dump-configs FILE` it
//! writes the resolved configs and sizes as JSON for the PyTorch side and exits; with
//! `--lockstep CASE` it times one update per `go` line on stdin (see [`lockstep`]).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Parser;
use mmrl_learner::agent::Agent;
use mmrl_learner::agents::coral::CoralAgent;
use mmrl_learner::config::{AgentConfig, CoralConfig, CoralObjective, LearnerConfig, ModalityLoss};
use mmrl_learner::data::sequences::{SequenceBatch, random_sequences};
use mmrl_shared::nets::ObsDims;
use tch::Device;
use tch::nn::VarStore;

#[derive(Debug, Parser)]
struct Cli {
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Timed updates at the paper's sizes (after one warm-up).
    #[arg(long, default_value_t = 6)]
    paper_repeats: usize,
    /// Timed updates of the CPU preset (after three warm-ups).
    #[arg(long, default_value_t = 30)]
    cpu_repeats: usize,
    /// Sizes to run: `cpu`, `paper` (comma-separated).
    #[arg(long, default_value = "cpu,paper", value_delimiter = ',')]
    sizes: Vec<String>,
    /// Variants to run: `v` (V-CoRAL), `p` (P-CoRAL), `r` (reconstruction for both).
    #[arg(long, default_value = "v,p", value_delimiter = ',')]
    variants: Vec<String>,
    /// The CPU preset file.
    #[arg(long, default_value = "learner/configs/coral-cpu.toml")]
    cpu_preset: PathBuf,
    /// The paper preset file.
    #[arg(long, default_value = "learner/configs/coral.toml")]
    paper_preset: PathBuf,
    /// Proprio length.
    #[arg(long, default_value_t = 24)]
    proprio: i64,
    /// Action length.
    #[arg(long, default_value_t = 6)]
    action: i64,
    /// Side of the rendered frames of the contrastive variants (cropped to 64).
    #[arg(long, default_value_t = 76)]
    render_size: i64,
    /// Write the resolved configs and sizes as JSON to this file and exit.
    #[arg(long)]
    dump_configs: Option<PathBuf>,
    /// Run this one case in lock-step with a driver on stdin/stdout (see `lockstep`).
    #[arg(long)]
    lockstep: Option<String>,
    /// `cpu` or `cuda:N` (`cuda` = `cuda:0`); a CUDA device this host's libtorch cannot
    /// use is refused. The fixed batch is uploaded once; on CUDA every timer is read after
    /// `tch::Cuda::synchronize`.
    #[arg(long, default_value = "cpu")]
    device: String,
}

/// `--device` resolved on this host ([`mmrl_learner::device::parse_device`]).
fn device_of(name: &str) -> anyhow::Result<Device> {
    Ok(mmrl_learner::device::parse_device(name)?)
}

/// Waits for the device's queued work ([`mmrl_learner::device::synchronize`]).
fn sync(device: Device) {
    mmrl_learner::device::synchronize(device);
}

/// One benchmark case: a size, a variant, its config and its observation sizes.
struct Case {
    name: String,
    config: CoralConfig,
    dims: ObsDims,
    warmup: usize,
    repeats: usize,
}

fn preset(path: &Path) -> anyhow::Result<CoralConfig> {
    let config =
        LearnerConfig::from_file(path).with_context(|| format!("reading {}", path.display()))?;
    match config.agent {
        AgentConfig::Coral(coral) => Ok(coral),
        _ => anyhow::bail!("{} is not a coral preset", path.display()),
    }
}

fn cases(cli: &Cli) -> anyhow::Result<Vec<Case>> {
    let mut out = Vec::new();
    for size in &cli.sizes {
        let (base, warmup, repeats) = match size.as_str() {
            "cpu" => (preset(&cli.cpu_preset)?, 3, cli.cpu_repeats),
            "paper" => (preset(&cli.paper_preset)?, 1, cli.paper_repeats),
            other => anyhow::bail!("unknown size {other:?} (cpu, paper)"),
        };
        for variant in &cli.variants {
            let mut config = base.clone();
            match variant.as_str() {
                "v" => {}
                "p" => config.objective = CoralObjective::Predictive,
                "r" => config.image_loss = ModalityLoss::Reconstruction,
                other => anyhow::bail!("unknown variant {other:?} (v, p, r)"),
            }
            let side = if config.image_loss == ModalityLoss::Contrastive {
                cli.render_size
            } else {
                config.network.encoder.image_size
            };
            let dims = ObsDims {
                image: Some((3, side, side)),
                proprio: cli.proprio,
                state: 0,
                action: cli.action,
            };
            out.push(Case {
                name: format!("{size}_{variant}"),
                config,
                dims,
                warmup,
                repeats,
            });
        }
    }
    Ok(out)
}

/// CPU time this process has used, in ms (all its threads).
fn process_cpu_ms() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid pointer it is given.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 / 1e6
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Parameter count per top-level module, keyed `<store>.<module>`.
fn counts(into: &mut BTreeMap<String, usize>, store: &str, vs: &VarStore) {
    for (name, tensor) in vs.variables() {
        let module = name.split('.').next().unwrap_or(&name).to_string();
        *into.entry(format!("{store}.{module}")).or_default() += tensor.numel();
    }
}

/// One full update, timed: (wall ms, process CPU ms). Fails on a non-finite metric.
fn timed_update(
    agent: &mut CoralAgent,
    batch: &SequenceBatch,
    name: &str,
    device: Device,
) -> anyhow::Result<(f64, f64)> {
    let start = Instant::now();
    let cpu_start = process_cpu_ms();
    let metrics = agent.update_sequences(batch)?;
    sync(device);
    let wall = start.elapsed().as_secs_f64() * 1e3;
    let cpu = process_cpu_ms() - cpu_start;
    if let Some((key, value)) = metrics.iter().find(|(_, v)| !v.is_finite()) {
        anyhow::bail!("{name}: metric {key} = {value} is not finite");
    }
    Ok((wall, cpu))
}

/// The agent and the fixed batch of a case, both on `device`.
fn setup(case: &Case, device: Device) -> anyhow::Result<(CoralAgent, SequenceBatch)> {
    let agent = CoralAgent::new(&case.config, &case.dims, device, 1)?;
    tch::manual_seed(0);
    let (b, l) = (
        case.config.batch_size as i64,
        case.config.sequence_len as i64,
    );
    let batch = random_sequences(&case.dims, b, l).to_device(device);
    sync(device);
    Ok((agent, batch))
}

/// Lock-step mode for `coral_torch.py --lockstep`: warm up, print `ready`, then one
/// timed update per `go` line read from stdin, answering `ms=<wall> cpu=<cpu>`, until
/// EOF or `quit`. The driver alternates these with its own PyTorch updates, so each
/// pair of updates meets the same load on a shared machine.
fn lockstep(case: &Case, device: Device) -> anyhow::Result<()> {
    let (mut agent, batch) = setup(case, device)?;
    for _ in 0..case.warmup {
        agent.update_sequences(&batch)?;
    }
    sync(device);
    let mut out = std::io::stdout().lock();
    writeln!(out, "ready")?;
    out.flush()?;
    for line in std::io::stdin().lines() {
        if line?.trim() != "go" {
            break;
        }
        let (wall, cpu) = timed_update(&mut agent, &batch, &case.name, device)?;
        writeln!(out, "ms={wall:.3} cpu={cpu:.3}")?;
        out.flush()?;
    }
    Ok(())
}

fn run_case(case: &Case, device: Device) -> anyhow::Result<()> {
    let (mut agent, batch) = setup(case, device)?;
    let mut groups = BTreeMap::new();
    counts(&mut groups, "policy", agent.policy_vs());
    counts(&mut groups, "model", agent.model_vs());
    if let Some(critic_vs) = agent.critic_vs() {
        counts(&mut groups, "critic", critic_vs);
    }
    // The target critics are a copy of the critics; the temperature is one scalar.
    let critic: usize = groups
        .iter()
        .filter(|(k, _)| k.starts_with("critic."))
        .map(|(_, v)| v)
        .sum();
    groups.insert("target".into(), critic);
    groups.insert("log_alpha".into(), 1);
    let total: usize = groups.values().sum();
    let listed: Vec<String> = groups.iter().map(|(k, v)| format!("{k}:{v}")).collect();
    println!("{}_params={}", case.name, listed.join(","));
    println!("{}_params_total={total}", case.name);

    let (b, l) = (batch.batch_size(), batch.len());
    for _ in 0..case.warmup {
        agent.update_sequences(&batch)?;
    }
    sync(device);
    let mut times = Vec::with_capacity(case.repeats);
    let mut cpu_times = Vec::with_capacity(case.repeats);
    for _ in 0..case.repeats {
        let (wall, cpu) = timed_update(&mut agent, &batch, &case.name, device)?;
        times.push(wall);
        cpu_times.push(cpu);
    }
    let update_ms = median(times);
    let cpu_ms = median(cpu_times);
    // The two halves apart: the representation step, then SAC on its detached features.
    let (mut repr, mut sac) = (Vec::new(), Vec::new());
    for _ in 0..case.repeats.div_ceil(2) {
        let start = Instant::now();
        let (_, features) = agent.update_model(&batch)?;
        sync(device);
        let middle = Instant::now();
        let inputs = agent.sac_inputs(&batch, &features);
        agent.update_sac(&inputs)?;
        sync(device);
        repr.push((middle - start).as_secs_f64() * 1e3);
        sac.push(middle.elapsed().as_secs_f64() * 1e3);
    }
    println!(
        "{name}_update_ms={update_ms:.2} {name}_cpu_ms={cpu_ms:.2} {name}_repr_ms={:.2} {name}_sac_ms={:.2} {name}_batch={b}x{l}",
        median(repr),
        median(sac),
        name = case.name
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    tch::set_num_threads(cli.threads);
    let cases = cases(&cli)?;
    if let Some(path) = &cli.dump_configs {
        let json: BTreeMap<String, serde_json::Value> = cases
            .iter()
            .map(|case| {
                let (c, h, w) = case.dims.image.unwrap_or((0, 0, 0));
                let value = serde_json::json!({
                    "config": case.config,
                    "kl": case.config.kl(),
                    "image": [c, h, w],
                    "proprio": case.dims.proprio,
                    "action": case.dims.action,
                    "warmup": case.warmup,
                    "repeats": case.repeats,
                });
                (case.name.clone(), value)
            })
            .collect();
        std::fs::write(path, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
        return Ok(());
    }
    if let Some(name) = &cli.lockstep {
        let case = cases
            .iter()
            .find(|c| &c.name == name)
            .with_context(|| format!("no case {name} among --sizes x --variants"))?;
        return lockstep(case, device_of(&cli.device)?);
    }
    let device = device_of(&cli.device)?;
    println!(
        "threads={} torch_threads={} device={}",
        cli.threads,
        tch::get_num_threads(),
        match device {
            Device::Cuda(index) => format!("cuda:{index}"),
            _ => "cpu".into(),
        }
    );
    for case in &cases {
        run_case(case, device).with_context(|| format!("case {}", case.name))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use mmrl_shared::nets::parameter_count;

    fn cli(args: &[&str]) -> Cli {
        let mut all = vec!["coral-bench", "--cpu-preset", "configs/coral-cpu.toml"];
        all.extend_from_slice(args);
        all.extend_from_slice(&["--paper-preset", "configs/coral.toml"]);
        Cli::parse_from(all)
    }

    #[test]
    fn cases_follow_the_variant_switches() {
        let all = cases(&cli(&["--sizes", "cpu,paper", "--variants", "v,p,r"])).unwrap();
        let names: Vec<&str> = all.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            ["cpu_v", "cpu_p", "cpu_r", "paper_v", "paper_p", "paper_r"]
        );
        let by = |name: &str| all.iter().find(|c| c.name == name).unwrap();
        assert_eq!(by("cpu_v").config.objective, CoralObjective::Variational);
        assert_eq!(by("cpu_p").config.objective, CoralObjective::Predictive);
        assert_eq!(by("cpu_r").config.image_loss, ModalityLoss::Reconstruction);
        // Contrastive variants get the 76×76 renders they crop; reconstruction 64×64.
        assert_eq!(by("cpu_v").dims.image, Some((3, 76, 76)));
        assert_eq!(by("paper_r").dims.image, Some((3, 64, 64)));
        assert_eq!(
            (
                by("paper_v").config.batch_size,
                by("paper_v").config.sequence_len
            ),
            (32, 32)
        );
        assert_eq!((by("cpu_v").warmup, by("paper_v").warmup), (3, 1));
        assert!(
            cases(&cli(&["--variants", "x"])).is_err(),
            "an unknown variant is refused"
        );
        assert!(
            cases(&cli(&["--sizes", "huge"])).is_err(),
            "an unknown size is refused"
        );
    }

    #[test]
    fn module_counts_cover_every_parameter() {
        let case = cases(&cli(&["--sizes", "cpu", "--variants", "v"]))
            .unwrap()
            .remove(0);
        let agent = CoralAgent::new(&case.config, &case.dims, Device::Cpu, 1).unwrap();
        let mut groups = BTreeMap::new();
        counts(&mut groups, "policy", agent.policy_vs());
        counts(&mut groups, "model", agent.model_vs());
        let keys: Vec<&str> = groups.keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            [
                "model.image_nce",
                "model.proprio_decoder",
                "model.reward",
                "policy.actor",
                "policy.image_encoder",
                "policy.proprio_encoder",
                "policy.rssm"
            ]
        );
        let total: usize = groups.values().sum();
        assert_eq!(
            total,
            parameter_count(agent.policy_vs()) + parameter_count(agent.model_vs())
        );
    }
}
