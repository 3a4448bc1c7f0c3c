//! `learner-bench`: times the learner's update for `benchmarks/learner/run.sh` and prints
//! `key=value` lines: median update ms of the paper config (B 256, hidden 1024, 6 layers,
//! 84×84 × 3 stacked RGB, proprio 42, action 9) and of the CPU preset (the synthetic
//! 24×24 task), the random-shift augmentation's time per update (obs and next obs) and its
//! share of the update, the DrQ-v2 `grid_sample` formulation's time for comparison, and
//! the time to parse a paper-size batch response into tensors.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Parser;
use mmrl_learner::agents::merl::MerlAgent;
use mmrl_learner::config::{AgentConfig, LearnerConfig, MerlConfig};
use mmrl_learner::data::batch::{BatchSpec, batch_arrays, encode_arrays, parse_transitions};
use mmrl_learner::data::synthetic::{DrawnTargetTask, random_batch};
use mmrl_shared::nets::{ObsDims, augment};
use tch::{Device, Kind, Tensor};

#[derive(Debug, Parser)]
struct Cli {
    /// libtorch threads.
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Timed updates of the paper config (after one warm-up).
    #[arg(long, default_value_t = 5)]
    paper_repeats: usize,
    /// Timed updates of the CPU preset (after five warm-ups).
    #[arg(long, default_value_t = 30)]
    cpu_repeats: usize,
    /// The CPU preset file.
    #[arg(long, default_value = "learner/configs/merl-cpu.toml")]
    cpu_preset: PathBuf,
    /// `cpu` or `cuda:N` (`cuda` = `cuda:0`); a CUDA device this host's libtorch cannot
    /// use is refused. On CUDA every timer is read after `tch::Cuda::synchronize`.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Batch size of the paper config (256 in the paper; smaller for a quick check).
    #[arg(long, default_value_t = 256)]
    paper_batch: i64,
    /// Skip the CPU preset (its 24×24 task says little on a GPU).
    #[arg(long)]
    paper_only: bool,
}

/// `--device` resolved on this host ([`mmrl_learner::device::parse_device`]).
fn device_of(name: &str) -> anyhow::Result<Device> {
    Ok(mmrl_learner::device::parse_device(name)?)
}

/// `cpu` or `cuda:N`.
fn device_name(device: Device) -> String {
    match device {
        Device::Cuda(index) => format!("cuda:{index}"),
        _ => "cpu".into(),
    }
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Waits for the device's queued work ([`mmrl_learner::device::synchronize`]).
fn sync(device: Device) {
    mmrl_learner::device::synchronize(device);
}

fn time_updates(
    agent: &mut MerlAgent,
    batch: &mmrl_learner::data::batch::TransitionBatch,
    warmup: usize,
    repeats: usize,
    device: Device,
) -> anyhow::Result<f64> {
    let batch = batch.to_device(device);
    for _ in 0..warmup {
        agent.update_transitions(&batch)?;
    }
    sync(device);
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let start = Instant::now();
        agent.update_transitions(&batch)?;
        sync(device);
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(times))
}

fn time_ms(repeats: usize, device: Device, mut f: impl FnMut()) -> f64 {
    f();
    sync(device);
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let start = Instant::now();
        f();
        sync(device);
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    median(times)
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    tch::set_num_threads(cli.threads);
    let device = device_of(&cli.device)?;
    println!("device={} threads={}", device_name(device), cli.threads);

    // Paper config.
    let paper = MerlConfig::default();
    let dims = ObsDims {
        image: Some((9, 84, 84)),
        proprio: 42,
        state: 0,
        action: 9,
    };
    let mut agent = MerlAgent::new(&paper, &dims, device, 1)?;
    tch::manual_seed(0);
    let batch = random_batch(&dims, cli.paper_batch, &paper.network.modalities);
    let paper_ms = time_updates(&mut agent, &batch, 1, cli.paper_repeats, device)?;
    println!(
        "paper_update_ms={paper_ms:.1} paper_batch={}",
        cli.paper_batch
    );
    let images = batch
        .obs
        .image
        .as_ref()
        .context("paper batch has images")?
        .to_device(device);
    let aug_ms = time_ms(20, device, || {
        let _ = augment::random_shift(&images, 4);
        let _ = augment::random_shift(&images, 4);
    });
    let float_images = images.to_kind(Kind::Float);
    let shifts = augment::draw_shifts(cli.paper_batch, 4, device);
    let grid_ms = time_ms(5, device, || {
        let _ = augment::shift_by_grid_sample(&float_images, &shifts, 4);
        let _ = augment::shift_by_grid_sample(&float_images, &shifts, 4);
    });
    println!("paper_aug_ms={aug_ms:.2}");
    println!("paper_aug_share={:.4}", aug_ms / paper_ms);
    println!("paper_grid_sample_aug_ms={grid_ms:.2}");
    let spec = BatchSpec {
        batch: cli.paper_batch as usize,
        dims,
        modalities: paper.network.modalities.clone(),
        layout_hash: 1,
    };
    let (header, bytes) = encode_arrays(&batch_arrays(&batch), 1);
    let parse_ms = time_ms(20, Device::Cpu, || {
        let _ = parse_transitions(&header, &bytes, &spec).map(|b| b.to_device(device));
    });
    println!(
        "paper_parse_ms={parse_ms:.2} paper_batch_mb={:.1}",
        bytes.len() as f64 / 1e6
    );
    drop(agent);
    if cli.paper_only {
        return Ok(());
    }

    // CPU preset on the synthetic task.
    let config = LearnerConfig::from_file(&cli.cpu_preset)?;
    let AgentConfig::Merl(cpu) = config.agent else {
        anyhow::bail!("the CPU preset is not a merl preset")
    };
    let task = DrawnTargetTask::default();
    let data = task.random_dataset(4096, 1);
    let mut agent = MerlAgent::new(&cpu, &task.dims(), device, 1)?;
    let batch = task.sample(&data, cpu.ddpg.batch_size as i64);
    let cpu_ms = time_updates(&mut agent, &batch, 5, cli.cpu_repeats, device)?;
    let images = batch
        .obs
        .image
        .as_ref()
        .context("cpu batch has images")?
        .to_device(device);
    let cpu_aug_ms = time_ms(50, device, || {
        let _ = augment::random_shift(&images, cpu.augmentation.pad);
        let _ = augment::random_shift(&images, cpu.augmentation.pad);
    });
    println!("cpu_update_ms={cpu_ms:.2}");
    println!("cpu_aug_share={:.4}", cpu_aug_ms / cpu_ms);
    let _ = Tensor::zeros([1], (Kind::Float, device));
    Ok(())
}
