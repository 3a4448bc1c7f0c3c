//! The `[actor]` and `[eval]` sections: the acting and evaluation roles' settings (envs
//! per process, exploration steps, threads, the render device, the evaluation cadence).

use serde::{Deserialize, Serialize};

/// The acting role's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Environments stepped per actor process (their policy forward passes are batched).
    pub envs_per_actor: usize,
    /// The run's agent steps (all actors together, as the replay counts its inserts) with
    /// uniform random actions before the policy acts: MERL Table 1's "exploration steps"
    /// 2000 (the policy also waits for its first weights). The run's "seed frames" (no
    /// update before) are the replay's `rate_limiter.min_size_to_sample`.
    pub exploration_steps: u64,
    /// libtorch threads for the policy forward pass (1: actors scale by processes).
    pub torch_threads: i32,
    /// Rasteriser threads of Mesa's llvmpipe (the CPU OpenGL driver) in this process, set as
    /// `LP_NUM_THREADS` before the first render; 0 rasterises on the stepping thread. Mesa's
    /// own default, one thread per core in every actor, oversubscribes a host that runs
    /// several actors (`deploy/bench.sh scaling` measures both). Hardware GL drivers ignore it.
    pub render_threads: u32,
    /// Which EGL driver renders: `auto` (the NVIDIA GPU where its EGL driver is installed,
    /// Mesa's llvmpipe otherwise), `nvidia` or `llvmpipe`. The policy forward stays on the
    /// CPU (`torch_threads`).
    pub render_device: RenderDevice,
    /// Seconds one send waits for the replay server to drain before it is logged and sent
    /// again (the replay's rate limiter holds actors back while the learner catches up).
    pub step_send_timeout_s: f64,
    /// Base seed; env slot s of actor a gets episode seeds derived from (seed, a, s, episode).
    pub seed: u64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        ActorConfig {
            envs_per_actor: 1,
            exploration_steps: 2000,
            torch_threads: 1,
            render_threads: 0,
            render_device: RenderDevice::Auto,
            step_send_timeout_s: 10.0,
            seed: 1,
        }
    }
}

/// Which EGL driver renders the frames (`actor.render_device`).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum RenderDevice {
    /// The first EGL device that opens a context: the NVIDIA GPU where its EGL driver is
    /// installed (glvnd lists it before Mesa), Mesa's llvmpipe on a CPU-only host.
    #[default]
    Auto,
    /// NVIDIA's EGL driver only (the first GPU): refused where it is not installed.
    Nvidia,
    /// Mesa only (llvmpipe, the CPU rasteriser), even on a GPU host.
    Llvmpipe,
}

/// The evaluation role's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Evaluate every this many learner weight versions (M), unless `every_frames` is set.
    pub every_versions: u64,
    /// Evaluate every this many env frames of the run (agent steps of all actors × action
    /// repeat, the papers' x-axis): rounds line up across machines of any speed. 0: count
    /// versions (`every_versions`).
    pub every_frames: u64,
    /// Episodes per evaluation.
    pub episodes: u32,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            every_versions: 10,
            every_frames: 0,
            episodes: 5,
        }
    }
}

impl EvalConfig {
    /// Whether an evaluation round of trained weights is due: the weights' learner start
    /// and `version` (0: none yet) and the run's env frames now, against the last round's
    /// (None: no trained round yet). Counted in versions, the first weights of another
    /// learner start (a restarted or resumed learner, whose versions repeat numbers from
    /// its checkpoint on) are due at once, and the count goes on from them.
    pub fn due(&self, now: EvalPoint, last: Option<EvalPoint>) -> bool {
        match last {
            _ if now.version == 0 => false,
            None => true,
            Some(last) if self.every_frames > 0 => now.frames >= last.frames + self.every_frames,
            Some(last) if now.learner_start != last.learner_start => true,
            Some(last) => now.version >= last.version + self.every_versions,
        }
    }
}

/// Where the evaluator's policy and the run stand, for [`EvalConfig::due`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EvalPoint {
    /// The learner start that published the weights (`WeightsHeader::learner_start`).
    pub learner_start: u32,
    /// Their version (0: none yet).
    pub version: u64,
    /// The run's env frames.
    pub frames: u64,
}
