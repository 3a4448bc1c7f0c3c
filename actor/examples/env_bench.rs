//! Environment throughput for `benchmarks/envs/run.sh` (run on one core): per task, env
//! steps/s with pixels (physics + 84x84 render + proprio/state), without pixels, and at
//! dm_control's render settings; physics steps/s; frames/s; and a bare loop of `mj_step`
//! x n_sub_steps + render of the same model, the baseline the env step is compared with.
//! Prints one JSON line per task.
//!
//! Usage: env_bench [--quick | --render-cost SIZE] [--render-device auto|nvidia|llvmpipe]
//!        [--start-at UNIX_S] [seconds per measurement] [task ...]
//!
//! `--render-cost SIZE` prints, per task, agent steps/s at SIZE×SIZE frames with mmrl's
//! render defaults against dm_control's settings (shadows, reflections, 4× MSAA), at
//! action repeat 8 and with every step rendered (the comparison suite's cost).
//!
//! `--quick` measures only the env step with pixels (physics + 84x84 render + proprio) for
//! the given seconds and prints {"task", "env_steps_per_s", "steps", "seconds", "start_unix",
//! "renderers", "gl_libs"}: `renderers` are the GL drivers this process loaded (`nvidia`, `llvmpipe`),
//! `gl_libs` the EGL/GL/LLVM files it mapped, so a run shows which driver it measured
//! (deploy/device-check.sh runs N of these side by side). `--render-device` restricts EGL
//! to one driver as `actor.render_device` does; where `__EGL_VENDOR_LIBRARY_FILENAMES` is
//! already set (a carried Mesa, say) it is kept. `--start-at` waits, after building the
//! env and a warm-up, until that wall-clock time, so that processes started one after the
//! other measure the same window.

use std::time::{Duration, Instant};

use mmrl_actor::dmc::{DmcConfig, DmcEnv, TASKS, find_task};
use mmrl_actor::env::{Env, EnvError, TimeStep};
use mmrl_actor::jaco::{JacoConfig, JacoEnv};
use mmrl_actor::render::{CameraRenderer, RenderConfig, RenderDevice};
use mmrl_actor::rng::RandomState;
use mujoco_rs::prelude::{MjData, MjModel};

/// A DMC or a Jaco task (`jaco/<task>` names), measured alike.
enum BenchEnv {
    Dmc(Box<DmcEnv>),
    Jaco(Box<JacoEnv>),
}

impl BenchEnv {
    fn new(task: &str, config: &DmcConfig) -> Result<Self, EnvError> {
        Ok(if task.starts_with("jaco/") {
            let jaco = JacoConfig {
                render: config.render.clone(),
                pixels: config.pixels,
            };
            BenchEnv::Jaco(Box::new(JacoEnv::new(task, &jaco)?))
        } else {
            BenchEnv::Dmc(Box::new(DmcEnv::new(task, config)?))
        })
    }

    fn env(&mut self) -> &mut dyn Env {
        match self {
            BenchEnv::Dmc(e) => e.as_mut(),
            BenchEnv::Jaco(e) => e.as_mut(),
        }
    }

    fn spec(&mut self) -> mmrl_shared::wire::EnvSpec {
        *self.env().spec()
    }

    fn reset(&mut self, seed: u64) -> Result<TimeStep, EnvError> {
        self.env().reset(seed)
    }

    fn step(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        self.env().step(action)
    }

    fn n_sub_steps(&self) -> usize {
        match self {
            BenchEnv::Dmc(e) => e.n_sub_steps(),
            BenchEnv::Jaco(_) => mmrl_actor::jaco::N_SUB_STEPS,
        }
    }

    fn renderer_and_data(&mut self) -> (Option<&mut CameraRenderer>, &mut MjData<Box<MjModel>>) {
        match self {
            BenchEnv::Dmc(e) => e.renderer_and_data(),
            BenchEnv::Jaco(e) => e.renderer_and_data(),
        }
    }
}

/// Runs `f` repeatedly for at least `budget`; returns calls per second.
fn rate(budget: Duration, mut f: impl FnMut()) -> f64 {
    // Warm-up.
    for _ in 0..3 {
        f();
    }
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed() < budget || n < 5 {
        f();
        n += 1;
    }
    n as f64 / start.elapsed().as_secs_f64()
}

fn env_rate(task: &str, config: &DmcConfig, budget: Duration) -> anyhow::Result<f64> {
    let mut env = BenchEnv::new(task, config)?;
    let spec = env.spec();
    let mut rng = RandomState::new(0);
    env.reset(0)?;
    let mut failure = None;
    let r = rate(budget, || {
        let a: Vec<f32> = spec
            .low()
            .iter()
            .zip(spec.high())
            .map(|(&l, &h)| rng.uniform(l as f64, h as f64) as f32)
            .collect();
        match env.step(&a) {
            Ok(t) if t.last() => {
                if let Err(e) = env.reset(0) {
                    failure = Some(e);
                }
            }
            Ok(_) => {}
            Err(e) => failure = Some(e),
        }
    });
    match failure {
        Some(e) => Err(e.into()),
        None => Ok(r),
    }
}

/// Agent steps/s at action repeat `repeat` through the run's wrappers (only the last inner
/// step rendered) against the same env stepped `repeat` times with `step` (every inner step
/// rendered, the wrapper before it skipped them), interleaved in short rounds.
fn repeat_rates(
    task: &str,
    config: &DmcConfig,
    repeat: u32,
    budget: Duration,
) -> anyhow::Result<(f64, f64)> {
    use mmrl_actor::wrappers::{ActionRepeat, NormalizeActions};
    let boxed = |env: BenchEnv| -> Box<dyn Env> {
        match env {
            BenchEnv::Dmc(e) => e,
            BenchEnv::Jaco(e) => e,
        }
    };
    let mut wrapped = ActionRepeat::new(
        NormalizeActions::new(boxed(BenchEnv::new(task, config)?))?,
        repeat,
    )?;
    let mut every = NormalizeActions::new(boxed(BenchEnv::new(task, config)?))?;
    let action_size = wrapped.spec().action_size as usize;
    wrapped.reset(0)?;
    every.reset(0)?;
    let mut rng = RandomState::new(0);
    let (mut skip_n, mut skip_t, mut all_n, mut all_t) = (0u64, 0.0, 0u64, 0.0);
    let rounds = 10;
    let slice = budget / rounds;
    for _ in 0..rounds {
        let start = Instant::now();
        while start.elapsed() < slice || skip_n == 0 {
            let a: Vec<f32> = (0..action_size)
                .map(|_| rng.uniform(-1.0, 1.0) as f32)
                .collect();
            if wrapped.step(&a)?.last() {
                wrapped.reset(0)?;
            }
            skip_n += 1;
        }
        skip_t += start.elapsed().as_secs_f64();
        let start = Instant::now();
        while start.elapsed() < slice || all_n == 0 {
            let a: Vec<f32> = (0..action_size)
                .map(|_| rng.uniform(-1.0, 1.0) as f32)
                .collect();
            for _ in 0..repeat {
                if every.step(&a)?.last() {
                    every.reset(0)?;
                    break;
                }
            }
            all_n += 1;
        }
        all_t += start.elapsed().as_secs_f64();
    }
    Ok((skip_n as f64 / skip_t, all_n as f64 / all_t))
}

/// The EGL/GL/LLVM libraries this process has mapped (which driver rendered, and from where).
fn gl_libs() -> Vec<String> {
    const KEYS: [&str; 9] = [
        "libEGL",
        "libGLdispatch",
        "libglapi",
        "swrast",
        "libgallium",
        "libLLVM",
        "libz3",
        "libicudata",
        "nvidia",
    ];
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
    let mut found: Vec<String> = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .filter(|p| {
            p.starts_with('/')
                && KEYS
                    .iter()
                    .any(|k| p.rsplit('/').next().is_some_and(|name| name.contains(k)))
        })
        .map(String::from)
        .collect();
    found.sort();
    found.dedup();
    found
}

/// `--quick`: env steps/s with pixels only, measured from `start_at` (unix seconds) if given.
fn quick(task: &str, budget: Duration, start_at: Option<f64>) -> anyhow::Result<()> {
    let mut env = BenchEnv::new(task, &DmcConfig::with_pixels())?;
    let spec = env.spec();
    let mut rng = RandomState::new(0);
    env.reset(0)?;
    let step = |env: &mut BenchEnv, rng: &mut RandomState| -> anyhow::Result<()> {
        let a: Vec<f32> = spec
            .low()
            .iter()
            .zip(spec.high())
            .map(|(&l, &h)| rng.uniform(l as f64, h as f64) as f32)
            .collect();
        if env.step(&a)?.last() {
            env.reset(0)?;
        }
        Ok(())
    };
    for _ in 0..10 {
        step(&mut env, &mut rng)?;
    }
    if let Some(at) = start_at {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)?
            .as_secs_f64();
        if at > now {
            std::thread::sleep(Duration::from_secs_f64(at - now));
        }
    }
    let start_unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)?
        .as_secs_f64();
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed() < budget || n < 5 {
        step(&mut env, &mut rng)?;
        n += 1;
    }
    let elapsed = start.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "task": task,
            "env_steps_per_s": n as f64 / elapsed,
            "steps": n,
            "seconds": elapsed,
            "start_unix": start_unix,
            "renderers": mmrl_actor::render::loaded_renderers(),
            "gl_libs": gl_libs(),
        })
    );
    Ok(())
}

/// `--render-cost SIZE`: what dm_control's render settings cost at SIZE×SIZE frames, as
/// the comparison suite runs (action repeat 8, only the last inner step rendered, and
/// every step rendered): agent steps/s with mmrl's defaults and with dm_control's, in
/// alternating rounds so that other load hits both alike.
fn render_cost(task: &str, size: u32, budget: Duration) -> anyhow::Result<()> {
    let sized = |dm_control: bool| {
        let base = if dm_control {
            RenderConfig::dm_control_defaults()
        } else {
            RenderConfig::default()
        };
        DmcConfig {
            render: RenderConfig {
                height: size,
                width: size,
                ..base
            },
            pixels: true,
        }
    };
    let (defaults, dm) = (sized(false), sized(true));
    let rounds = 4;
    let (mut repeat8, mut repeat8_dm, mut every, mut every_dm) = (0.0, 0.0, 0.0, 0.0);
    for _ in 0..rounds {
        repeat8 += repeat_rates(task, &defaults, 8, budget / (2 * rounds))?.0 / f64::from(rounds);
        repeat8_dm += repeat_rates(task, &dm, 8, budget / (2 * rounds))?.0 / f64::from(rounds);
        every += env_rate(task, &defaults, budget / (2 * rounds))? / f64::from(rounds);
        every_dm += env_rate(task, &dm, budget / (2 * rounds))? / f64::from(rounds);
    }
    println!(
        "{}",
        serde_json::json!({
            "task": task,
            "size": size,
            "agent_steps_per_s_repeat8": repeat8,
            "agent_steps_per_s_repeat8_dm_control": repeat8_dm,
            "repeat8_cost": repeat8 / repeat8_dm,
            "env_steps_per_s_every_frame": every,
            "env_steps_per_s_every_frame_dm_control": every_dm,
            "every_frame_cost": every / every_dm,
        })
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let (mut quick_mode, mut render_device, mut start_at) = (false, RenderDevice::Auto, None);
    let mut render_cost_size = None;
    while let Some(flag) = args.first().filter(|a| a.starts_with("--")).cloned() {
        args.remove(0);
        let mut value = || -> anyhow::Result<String> {
            if args.is_empty() {
                anyhow::bail!("{flag} needs a value");
            }
            Ok(args.remove(0))
        };
        match flag.as_str() {
            "--quick" => quick_mode = true,
            "--render-device" => {
                render_device = match value()?.as_str() {
                    "auto" => RenderDevice::Auto,
                    "nvidia" => RenderDevice::Nvidia,
                    "llvmpipe" => RenderDevice::Llvmpipe,
                    other => {
                        anyhow::bail!("--render-device {other:?}: use auto, nvidia or llvmpipe")
                    }
                }
            }
            "--start-at" => start_at = Some(value()?.parse::<f64>()?),
            "--render-cost" => render_cost_size = Some(value()?.parse::<u32>()?),
            other => anyhow::bail!(
                "unknown flag {other} (--quick, --render-cost, --render-device, --start-at)"
            ),
        }
    }
    // Before the first render, while this process is single-threaded. A vendor file named
    // by the caller (a carried Mesa) is kept.
    if std::env::var_os("__EGL_VENDOR_LIBRARY_FILENAMES").is_none() {
        mmrl_actor::render::select_render_device(render_device).map_err(anyhow::Error::msg)?;
    }
    let seconds: f64 = args.first().map(|s| s.parse()).transpose()?.unwrap_or(1.0);
    let tasks: Vec<String> = if args.len() > 1 {
        args[1..].to_vec()
    } else {
        TASKS
            .iter()
            .map(|t| t.name)
            .chain(mmrl_actor::jaco::TASKS.iter().map(|t| t.name))
            .map(String::from)
            .collect()
    };
    let budget = Duration::from_secs_f64(seconds);
    for task in &tasks {
        if find_task(task).is_none() && mmrl_actor::jaco::find_task(task).is_none() {
            anyhow::bail!("unknown task {task}");
        }
        if quick_mode {
            quick(task, budget, start_at)?;
            continue;
        }
        if let Some(size) = render_cost_size {
            render_cost(task, size, budget)?;
            continue;
        }
        let fast = DmcConfig::with_pixels();
        let env_no_pixels = env_rate(task, &DmcConfig::without_pixels(), budget)?;
        let slow = DmcConfig {
            render: RenderConfig::dm_control_defaults(),
            pixels: true,
        };
        let env_pixels_dm_settings = env_rate(task, &slow, budget / 2)?;

        // The full env step against the bare loop (mj_step x n_sub_steps + one render) on the
        // same model, scene and simulation (the env's own), interleaved in short rounds so
        // that load from other processes hits both alike.
        let mut env = BenchEnv::new(task, &fast)?;
        env.reset(0)?;
        let spec = env.spec();
        let n_sub = env.n_sub_steps();
        let mut rng = RandomState::new(0);
        let mut frame = vec![0u8; 84 * 84 * 3];
        let rounds = 10;
        let slice = budget / rounds;
        let (mut env_n, mut env_t, mut bare_n, mut bare_t) = (0u64, 0.0, 0u64, 0.0);
        for _ in 0..rounds {
            let start = Instant::now();
            while start.elapsed() < slice || env_n == 0 {
                let a: Vec<f32> = spec
                    .low()
                    .iter()
                    .zip(spec.high())
                    .map(|(&l, &h)| rng.uniform(l as f64, h as f64) as f32)
                    .collect();
                if env.step(&a)?.last() {
                    env.reset(0)?;
                }
                env_n += 1;
            }
            env_t += start.elapsed().as_secs_f64();
            let (renderer, data) = env.renderer_and_data();
            let renderer = renderer.ok_or_else(|| anyhow::anyhow!("no renderer"))?;
            let start = Instant::now();
            while start.elapsed() < slice || bare_n == 0 {
                // The same kind of actions as the env gets, so both see similar states.
                for (c, (&l, &h)) in data
                    .ctrl_mut()
                    .iter_mut()
                    .zip(spec.low().iter().zip(spec.high()))
                {
                    *c = rng.uniform(l as f64, h as f64);
                }
                for _ in 0..n_sub {
                    data.step();
                }
                renderer.render_hwc(data, &mut frame)?;
                bare_n += 1;
            }
            bare_t += start.elapsed().as_secs_f64();
        }
        let env_pixels = env_n as f64 / env_t;
        let bare = bare_n as f64 / bare_t;
        let (renderer, data) = env.renderer_and_data();
        let renderer = renderer.ok_or_else(|| anyhow::anyhow!("no renderer"))?;
        let mut render_failed = None;
        let frames = rate(budget / 2, || {
            if let Err(e) = renderer.render_hwc(data, &mut frame) {
                render_failed = Some(e);
            }
        });
        if let Some(e) = render_failed {
            return Err(e.into());
        }
        let physics = rate(budget / 2, || {
            for _ in 0..100 {
                data.step();
            }
        }) * 100.0;
        let (repeat8, repeat8_every_frame) = repeat_rates(task, &fast, 8, budget)?;
        println!(
            "{}",
            serde_json::json!({
                "task": task,
                "agent_steps_per_s_repeat8": repeat8,
                "agent_steps_per_s_repeat8_every_frame": repeat8_every_frame,
                "repeat8_speedup": repeat8 / repeat8_every_frame,
                "n_sub_steps": n_sub,
                "env_steps_per_s": env_pixels,
                "env_steps_per_s_no_pixels": env_no_pixels,
                "env_steps_per_s_dm_settings": env_pixels_dm_settings,
                "bare_steps_per_s": bare,
                "physics_steps_per_s": physics,
                "frames_per_s": frames,
                "env_over_bare": env_pixels / bare,
            })
        );
    }
    Ok(())
}
