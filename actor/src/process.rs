//! The actor process (`mmrl-actor run`): E environments stepped in one process, the
//! policy forward pass on the newest weights it has, exploration noise, and every step and
//! finished episode published over the run's iceoryx2 services; or, in the evaluation role
//! (`--eval`), the deterministic policy every M learner versions, reporting return and
//! success rate and nothing to the replay.
//!
//! It reads the run's one TOML config: `[env]` ([`EnvConfig`]), `[actor]`
//! ([`ActorConfig`]), `[eval]` ([`EvalConfig`]) and `[learner]`, parsed with the learner's
//! own config types (`mmrl_shared::config::learner`), whose
//! [`AgentConfig::policy`] gives the policy network and exploration of the agent
//! (MERL-family: `network`, `ddpg.std_schedule`; `sac_state`: its tanh-Gaussian policy;
//! `coral`: the RSSM filter and its actor head, [`crate::coral_policy`]), so that it builds
//! the same network the learner trains.

use std::path::Path;
use std::time::{Duration, Instant};

use mmrl_shared::config::actor::EvalPoint;
pub use mmrl_shared::config::actor::{ActorConfig, EvalConfig};
pub use mmrl_shared::config::env::EnvConfig;
use mmrl_shared::config::learner::{AgentConfig, Exploration, LearnerConfig, PolicyConfig};
use mmrl_shared::config::root_section;
use mmrl_shared::ipc::roles::ActorPorts;
use mmrl_shared::ipc::wake::{WakeListener, flush_steps, wait_events};
use mmrl_shared::ipc::{RunIpc, RunLimits, StepParts, StepSender, write_step};
use mmrl_shared::nets::{ObsDims, ObsTensors, PolicyNet};
use mmrl_shared::validate::check_weights_header;
use mmrl_shared::wire::{EnvSpec, EpisodeStats, SCHEMA_VERSION, StepHeader, control_event};
use tch::{Device, Kind, Tensor, nn::VarStore};

use crate::coral_policy::{CoralPolicy, SlotObservation};
use crate::dmc::DmcEnv;
use crate::env::{Env, EnvError, TimeStep};
pub use crate::error::ProcessError;
use crate::rng::RandomState;
use crate::wrappers::{ActionRepeat, FrameStack, NormalizeActions};

/// Everything `mmrl-actor run` reads from the run config.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorRunConfig {
    /// `[env]`.
    pub env: EnvConfig,
    /// `[actor]`.
    pub actor: ActorConfig,
    /// `[eval]`.
    pub eval: EvalConfig,
    /// From `[learner.agent]`.
    pub policy: PolicyConfig,
}

impl ActorRunConfig {
    /// Parses the actor's sections of a run config.
    pub fn from_toml(text: &str, path: &str) -> Result<Self, ProcessError> {
        let bad = |detail: String| ProcessError::Config {
            path: path.to_string(),
            detail,
        };
        let table: toml::Table = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        let mut env: EnvConfig = root_section(&table, "env").map_err(|e| bad(e.to_string()))?;
        let actor = root_section(&table, "actor").map_err(|e| bad(e.to_string()))?;
        let eval = root_section(&table, "eval").map_err(|e| bad(e.to_string()))?;
        let learner = match table.get("learner") {
            None => return Err(bad("missing [learner.agent]".into())),
            Some(toml::Value::Table(learner)) => LearnerConfig::from_table(learner),
            Some(other) => {
                return Err(bad(format!(
                    "[learner] must be a table, not {}",
                    other.type_str()
                )));
            }
        }
        .map_err(|e| bad(e.to_string()))?;
        // A CoRAL run acts at its paper's per-task repeat (App. A.1) unless the config
        // names one.
        let repeat_set = table
            .get("env")
            .and_then(|e| e.get("wrappers"))
            .and_then(|w| w.get("action_repeat"))
            .is_some();
        if matches!(learner.agent, AgentConfig::Coral(_)) && !repeat_set {
            env.wrappers.action_repeat = crate::wrappers::coral_action_repeat(&env.task);
        }
        let policy = learner.agent.policy();
        let config = ActorRunConfig {
            env,
            actor,
            eval,
            policy,
        };
        if config.actor.envs_per_actor == 0 {
            return Err(bad("actor.envs_per_actor must be at least 1".into()));
        }
        if config.actor.step_send_timeout_s.is_nan() || config.actor.step_send_timeout_s <= 0.0 {
            return Err(bad("actor.step_send_timeout_s must be positive".into()));
        }
        if config.eval.every_versions == 0 || config.eval.episodes == 0 {
            return Err(bad(
                "eval.every_versions and eval.episodes must be at least 1".into(),
            ));
        }
        Ok(config)
    }

    /// Reads a run config file.
    pub fn from_file(path: &Path) -> Result<Self, ProcessError> {
        let text = std::fs::read_to_string(path).map_err(|e| ProcessError::Config {
            path: path.display().to_string(),
            detail: e.to_string(),
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }
}

/// A task's environment with the run's wrappers: actions in [-1, 1], action repeat, frame
/// stack (the stack is what the policy sees; the replay gets single frames).
pub type WrappedEnv = FrameStack<ActionRepeat<NormalizeActions<Box<dyn Env>>>>;

/// Builds the task's environment, wrapped as the run config says.
pub fn make_env(config: &EnvConfig) -> Result<WrappedEnv, EnvError> {
    make_env_for(config, crate::perturb::Split::Train)
}

/// [`make_env`] with the perturbations of `split` (the evaluator uses `Eval`).
pub fn make_env_for(
    config: &EnvConfig,
    split: crate::perturb::Split,
) -> Result<WrappedEnv, EnvError> {
    let perturbed = config.perturb.occlusions.is_some() || config.perturb.background.is_some();
    let base: Box<dyn Env> = if config.task.starts_with("dmc/") && perturbed {
        crate::perturb::perturbed_dmc(&config.task, &config.dmc, &config.perturb.for_split(split))?
    } else if perturbed {
        return Err(EnvError::Config(format!(
            "env.perturb applies to dmc/ tasks only, not {}",
            config.task
        )));
    } else if config.task.starts_with("dmc/") {
        Box::new(DmcEnv::new(&config.task, &config.dmc)?)
    } else if config.task.starts_with("jaco/") {
        // The Jaco tasks take the same render settings and pixels switch.
        let jaco = crate::jaco::JacoConfig {
            render: config.dmc.render.clone(),
            pixels: config.dmc.pixels,
        };
        Box::new(crate::jaco::JacoEnv::new(&config.task, &jaco)?)
    } else {
        let names = crate::dmc::TASKS
            .iter()
            .map(|t| t.name)
            .chain(crate::jaco::TASKS.iter().map(|t| t.name));
        return Err(EnvError::UnknownTask {
            name: config.task.clone(),
            known: names.collect::<Vec<_>>().join(", "),
        });
    };
    let normalized = NormalizeActions::new(base)?;
    let repeated = ActionRepeat::new(normalized, config.wrappers.action_repeat)?;
    FrameStack::new(repeated, config.wrappers.frame_stack)
}

/// The run's wire spec for a config (what `mmrl-actor spec` prints for the launcher).
pub fn wire_spec(config: &EnvConfig) -> Result<EnvSpec, EnvError> {
    Ok(*make_env(config)?.spec())
}

/// One env slot's observation as the policy sees it.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// The actor's frame stack (what feedforward policies see).
    pub stack: &'a [u8],
    /// The newest step: its single frame, proprio and state, and whether it is an
    /// episode's first (CoRAL's filter takes the single frame and resets on first).
    pub step: &'a TimeStep,
    /// The action that led to this step (zeros on an episode's first step).
    pub prev_action: &'a [f32],
}

/// The network behind a [`Policy`] (one per process, so the variants' sizes do not matter).
#[allow(clippy::large_enum_variant)]
enum PolicyKind {
    /// A feedforward `PolicyNet` on frame stacks.
    Feedforward {
        vs: VarStore,
        net: PolicyNet,
        dims: ObsDims,
        exploration: Exploration,
    },
    /// CoRAL's RSSM filter with per-slot state.
    Coral(CoralPolicy),
}

/// The policy the actor runs, on the newest weights it has received.
pub struct Policy {
    kind: PolicyKind,
    action: usize,
    layout_hash: u64,
    parameters: u64,
    /// Version of the loaded weights (0: none yet).
    pub version: u64,
    /// The learner start that published them (`WeightsHeader::learner_start`).
    pub learner_start: u32,
}

impl Policy {
    /// Builds the network (random weights, version 0) on the CPU.
    pub fn new(config: &PolicyConfig, spec: &EnvSpec) -> Result<Self, ProcessError> {
        let action = spec.action_size as usize;
        let (kind, layout_hash, parameters) = match config {
            PolicyConfig::Feedforward {
                network,
                exploration,
            } => {
                let vs = VarStore::new(Device::Cpu);
                let mut dims = ObsDims::from_spec(spec);
                if matches!(exploration, Exploration::TanhGaussian { .. }) {
                    dims.action *= 2;
                }
                let net = PolicyNet::new(&vs.root(), network, &dims)?;
                let layout_hash = mmrl_shared::nets::weights_layout_hash(&vs);
                let parameters = mmrl_shared::nets::parameter_count(&vs) as u64;
                (
                    PolicyKind::Feedforward {
                        vs,
                        net,
                        dims,
                        exploration: exploration.clone(),
                    },
                    layout_hash,
                    parameters,
                )
            }
            PolicyConfig::Coral(coral) => {
                let policy = CoralPolicy::new(coral, spec)?;
                let (hash, parameters) = (policy.layout_hash, policy.parameters);
                (PolicyKind::Coral(policy), hash, parameters)
            }
        };
        Ok(Policy {
            kind,
            action,
            layout_hash,
            parameters,
            version: 0,
            learner_start: 0,
        })
    }

    /// The policy did not act on this step (random actions): a recurrent policy's state
    /// no longer follows the episodes, so each slot restarts from the zero state.
    pub fn skip(&mut self) {
        if let PolicyKind::Coral(coral) = &mut self.kind {
            coral.forget();
        }
    }

    /// Exploring actions in [-1, 1] when the run has taken `run_steps` env steps (the σ
    /// schedule's clock, as the learner's).
    pub fn explore(
        &mut self,
        obs: &[Observation<'_>],
        run_steps: u64,
        rng: &mut RandomState,
    ) -> Result<Vec<Vec<f32>>, ProcessError> {
        let exploration = match &mut self.kind {
            PolicyKind::Coral(coral) => return coral.step(&coral_views(obs), Some(rng)),
            PolicyKind::Feedforward { exploration, .. } => exploration.clone(),
        };
        let outputs = self.outputs(obs)?;
        Ok(outputs
            .iter()
            .map(|out| match &exploration {
                Exploration::Noise(schedule) => {
                    let std = schedule.std_at(run_steps);
                    out.iter()
                        .map(|&m| {
                            (f64::from(m) + std * rng.standard_normal()).clamp(-1.0, 1.0) as f32
                        })
                        .collect()
                }
                Exploration::TanhGaussian {
                    log_std_bounds: (low, high),
                } => {
                    let (mean, log_std) = out.split_at(self.action);
                    mean.iter()
                        .zip(log_std)
                        .map(|(&m, &l)| {
                            let mu = f64::from(m).clamp(-1.0 + 1e-6, 1.0 - 1e-6).atanh();
                            let log_std = (f64::from(l) + 1.0) * 0.5 * (high - low) + low;
                            (mu + log_std.exp() * rng.standard_normal()).tanh() as f32
                        })
                        .collect()
                }
            })
            .collect())
    }

    /// Loads a weight broadcast if it is newer (a later learner start, or a later version
    /// of the same start: a resumed learner's versions are newer than its predecessor's
    /// even where their numbers are not) and matches this network.
    pub fn maybe_load(
        &mut self,
        header: &mmrl_shared::wire::WeightsHeader,
        weights: &[f32],
        env_layout_hash: u64,
    ) -> Result<bool, ProcessError> {
        if !header.is_newer_than(self.learner_start, self.version) {
            return Ok(false);
        }
        check_weights_header(
            header,
            weights.len(),
            self.layout_hash,
            self.parameters,
            env_layout_hash,
        )
        .map_err(|r| {
            ProcessError::Transport(format!("refused weights version {}: {r}", header.version))
        })?;
        let vs = match &mut self.kind {
            PolicyKind::Feedforward { vs, .. } => vs,
            PolicyKind::Coral(coral) => coral.var_store_mut(),
        };
        mmrl_shared::nets::load_flat_weights(vs, header.layout_hash, weights)?;
        self.version = header.version;
        self.learner_start = header.learner_start;
        Ok(true)
    }

    /// Deterministic actions in [-1, 1] for a batch of observations (SAC: `tanh(μ)`;
    /// CoRAL: `tanh(μ)` on the posterior mean, advancing each slot's filter).
    pub fn act(&mut self, obs: &[Observation<'_>]) -> Result<Vec<Vec<f32>>, ProcessError> {
        if let PolicyKind::Coral(coral) = &mut self.kind {
            return coral.step(&coral_views(obs), None);
        }
        let action = self.action;
        Ok(self
            .outputs(obs)?
            .into_iter()
            .map(|mut out| {
                out.truncate(action);
                out
            })
            .collect())
    }

    /// A feedforward network's tanh outputs per observation (|A|, or 2|A| for SAC).
    fn outputs(&self, obs: &[Observation<'_>]) -> Result<Vec<Vec<f32>>, ProcessError> {
        let PolicyKind::Feedforward { net, dims, .. } = &self.kind else {
            return Err(ProcessError::Transport(
                "a recurrent policy has no feedforward outputs".into(),
            ));
        };
        let batch = obs.len() as i64;
        let image = match dims.image {
            Some((c, h, w)) => {
                let flat: Vec<u8> = obs.iter().flat_map(|o| o.stack.iter().copied()).collect();
                Some(Tensor::f_from_slice(&flat)?.view([batch, c, h, w]))
            }
            None => None,
        };
        let vectors =
            |rows: &mut dyn Iterator<Item = &[f32]>, width: i64| -> Result<Tensor, ProcessError> {
                let flat: Vec<f32> = rows.flatten().copied().collect();
                Ok(Tensor::f_from_slice(&flat)?.view([batch, width]))
            };
        let obs_tensors = ObsTensors {
            image,
            proprio: Some(vectors(
                &mut obs.iter().map(|o| o.step.proprio.as_slice()),
                dims.proprio,
            )?),
            state: Some(vectors(
                &mut obs.iter().map(|o| o.step.state.as_slice()),
                dims.state,
            )?),
        };
        let actions = net.act(&obs_tensors)?.to_kind(Kind::Float).contiguous();
        let flat: Vec<f32> = Vec::<f32>::try_from(actions.view([-1]))?;
        Ok(flat
            .chunks(dims.action as usize)
            .map(<[f32]>::to_vec)
            .collect())
    }
}

/// The CoRAL filter's view of the slots: the single newest frame, proprio, the previous
/// action and the first flag.
fn coral_views<'a>(obs: &[Observation<'a>]) -> Vec<SlotObservation<'a>> {
    obs.iter()
        .map(|o| SlotObservation {
            frame: &o.step.frame,
            proprio: &o.step.proprio,
            prev_action: o.prev_action,
            first: o.step.first,
        })
        .collect()
}

/// One environment slot of an actor.
struct Slot {
    env: WrappedEnv,
    last: TimeStep,
    episode: u64,
    step_index: u32,
    episode_return: f64,
    success: bool,
    prev_action: Vec<f32>,
}

/// Seed of episode `episode` of slot `slot` of actor `actor`: distinct per stream and
/// within NumPy's 32-bit range (dm_control seeds a `RandomState`).
pub fn episode_seed(base: u64, actor: u32, slot: usize, episode: u64) -> u64 {
    let mut hash = mmrl_shared::wire::Fnv1a::new();
    for part in [base, u64::from(actor), slot as u64, episode] {
        hash.write(&part.to_le_bytes());
    }
    hash.finish() & 0xffff_ffff
}

/// The run's env steps (all actors together) as one actor knows them: the newest count
/// reported (the replay's stats, or the learner's weights header), plus this actor's own
/// steps since that report times the number of actors (which step at about the same
/// rate). The uniform-action phase and the σ schedule follow it, as the learner's σ
/// follows the replay's count, so that N actors explore as one would.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSteps {
    actors: u64,
    reported: u64,
    local_at_report: u64,
}

impl RunSteps {
    /// No report yet, `actors` actors stepping.
    pub fn new(actors: usize) -> Self {
        RunSteps {
            actors: actors.max(1) as u64,
            reported: 0,
            local_at_report: 0,
        }
    }

    /// A report of `count` run steps, received when this actor had taken `local` steps.
    /// An older (smaller) count than the estimate's base is ignored.
    pub fn report(&mut self, count: u64, local: u64) {
        if count > self.reported {
            self.reported = count;
            self.local_at_report = local;
        }
    }

    /// The estimated run steps when this actor has taken `local` steps.
    pub fn estimate(&self, local: u64) -> u64 {
        self.reported + self.actors * local.saturating_sub(self.local_at_report)
    }
}

/// Command-line identity of an actor process.
#[derive(Debug, Clone)]
pub struct ActorIdentity {
    /// Run id.
    pub run_id: String,
    /// Actor index (evaluators count separately).
    pub index: u32,
    /// Evaluation role.
    pub eval: bool,
    /// Sizes of the run's services.
    pub limits: RunLimits,
    /// Where the eval role writes `videos/eval.gif` (None: no video).
    pub run_dir: Option<std::path::PathBuf>,
    /// How many times this actor's place in the run was started before (restarts after a
    /// crash, resumed runs); mixed into its episode seeds so that a new incarnation does
    /// not replay the first one's episodes. 0: the seeds of `actor.seed` alone.
    pub incarnation: u64,
    /// A resumed run: the evaluator skips its random-policy round (the run has one).
    pub resumed: bool,
}

impl ActorIdentity {
    /// The base of this process's episode seeds: `actor.seed`, mixed with the incarnation.
    fn seed_base(&self, seed: u64) -> u64 {
        if self.incarnation == 0 {
            seed
        } else {
            seed ^ self.incarnation.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        }
    }
}

/// Seconds since this process started (`/proc/self/stat` start time against
/// `/proc/uptime`, 10 ms resolution): what the start-up took, dynamic loading included.
fn process_age_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Field 22 (starttime, clock ticks since boot); fields after the command's last ')'.
    let start_ticks: f64 = stat[stat.rfind(')')? + 1..]
        .split_whitespace()
        .nth(19)?
        .parse()
        .ok()?;
    let uptime: f64 = std::fs::read_to_string("/proc/uptime")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    // SAFETY: sysconf reads a constant of the system; no memory is passed.
    let ticks_per_s = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    (ticks_per_s > 0.0).then(|| (uptime - start_ticks / ticks_per_s).max(0.0))
}

/// Whether the process was told to stop (SIGTERM/SIGINT or the control SHUTDOWN event).
pub type StopFlag = std::sync::Arc<std::sync::atomic::AtomicBool>;

fn stopped(stop: &StopFlag) -> bool {
    stop.load(std::sync::atomic::Ordering::SeqCst)
}

/// How long an actor that stops waits for the replay to confirm its last steps.
const FLUSH_TIMEOUT: Duration = Duration::from_secs(1);

/// The longest an evaluator sleeps between looks at its control events and signals.
const EVAL_IDLE_MAX: Duration = Duration::from_millis(200);

/// Runs the actor until told to stop. Returns the agent steps it took.
pub fn run(
    config: &ActorRunConfig,
    who: &ActorIdentity,
    stop: &StopFlag,
) -> Result<u64, ProcessError> {
    tch::set_num_threads(config.actor.torch_threads.max(1));
    let role = if who.eval { "eval" } else { "actor" };
    let ipc = RunIpc::join(&who.run_id, &format!("{role}-{}", who.index), who.limits)?;
    let split = if who.eval {
        crate::perturb::Split::Eval
    } else {
        crate::perturb::Split::Train
    };
    let first_env = make_env_for(&config.env, split)?;
    let spec = *first_env.spec();
    tracing::info!(
        render_device = ?config.actor.render_device,
        loaded = ?crate::render::loaded_renderers(),
        "actor/renderer: the GL drivers this actor loaded"
    );
    // Weights and the replay's stats (the run's env-step count as the replay and the
    // learner report it) in, episodes out, control; `wake`: the evaluator sleeps on it
    // between rounds, an actor hears its flush answer on it before it exits.
    let ActorPorts {
        weights,
        episodes,
        control,
        replay_stats,
        wake,
    } = ipc.actor_ports()?;
    let mut policy = Policy::new(&config.policy, &spec)?;
    let reported_steps = std::cell::Cell::new(0u64);
    let mut poll = |policy: &mut Policy| -> Result<(), ProcessError> {
        while let Ok(Some(stats)) = replay_stats.receive() {
            reported_steps.set(reported_steps.get().max(stats.inserts));
        }
        let mut shutdown = false;
        control
            .try_wait(|activation| shutdown |= activation.id.as_value() == control_event::SHUTDOWN)
            .map_err(|e| ProcessError::Transport(format!("control: {e:?}")))?;
        if shutdown {
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        }
        while let Some(sample) = weights
            .receive()
            .map_err(|e| ProcessError::Transport(format!("weights: {e:?}")))?
        {
            let first = policy.version == 0;
            if policy.maybe_load(sample.user_header(), sample.payload(), spec.layout_hash)? {
                reported_steps.set(reported_steps.get().max(sample.user_header().env_steps));
                tracing::info!(
                    version = policy.version,
                    learner_start = policy.learner_start,
                    run_env_steps = sample.user_header().env_steps,
                    since_start_s = first.then(process_age_s).flatten(),
                    "loaded policy weights"
                );
            }
        }
        Ok(())
    };
    if who.eval {
        return run_eval(
            config,
            who,
            first_env,
            &mut policy,
            &episodes,
            &mut poll,
            &reported_steps,
            &wake,
            stop,
        );
    }
    let steps_service = ipc.steps(&spec)?;
    let timeout = Duration::from_secs_f64(config.actor.step_send_timeout_s);
    // Each step it delivers wakes the replay server (which sleeps until one comes).
    let publisher = ipc.step_publisher(&steps_service, &spec, timeout)?;
    let layout = spec.step_layout();
    let seed = who.seed_base(config.actor.seed);
    // The steps' episode numbers start at this process's own base, apart from every
    // earlier process of this actor (the replay tells a resent step by them); the seeds
    // and the episode stats use the process's own count.
    let started_unix_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |since| since.as_millis() as u64);
    let first_episode = mmrl_shared::validate::episode_base(started_unix_ms);
    let mut rng =
        RandomState::new((episode_seed(seed, who.index, usize::MAX, 0) & 0xffff_ffff) as u32);
    let mut slots = Vec::new();
    let mut env = Some(first_env);
    for slot in 0..config.actor.envs_per_actor {
        let mut env = match env.take() {
            Some(env) => env,
            None => make_env(&config.env)?,
        };
        let episode = 0;
        let last = env.reset(episode_seed(seed, who.index, slot, episode))?;
        slots.push(Slot {
            env,
            last,
            episode,
            step_index: 0,
            episode_return: 0.0,
            success: false,
            prev_action: vec![0.0; layout.action_len],
        });
    }
    let send = |publisher: &StepSender,
                slot_index: usize,
                slot: &Slot,
                version: u64|
     -> Result<(), ProcessError> {
        let t = &slot.last;
        let header = StepHeader {
            actor: who.index,
            env_slot: slot_index as u32,
            step_index: slot.step_index,
            episode: first_episode.wrapping_add(slot.episode),
            policy_version: version,
            layout_hash: spec.layout_hash,
            reward: t.reward as f32,
            discount: t.discount as f32,
            flags: t.flags(),
            ..StepHeader::versioned()
        };
        let parts = StepParts {
            frame: &t.frame,
            proprio: &t.proprio,
            state: &t.state,
            action: &slot.prev_action,
        };
        // Backpressure: while the replay's rate limiter holds inserts back (a slow
        // learner), the send waits up to `timeout` and then fails without delivering;
        // the same step is sent again until it is taken or the actor is told to stop.
        // A send that reached no subscriber (the replay server not up yet, or restarting)
        // is repeated too: a step is only ever dropped by the replay's own validation.
        let mut waiting_since: Option<std::time::Instant> = None;
        loop {
            let sample = write_step(publisher, &layout, &header, parts)
                .map_err(|e| ProcessError::Transport(e.to_string()))?;
            match sample.send() {
                Ok(0) if !stopped(stop) => {
                    let since = *waiting_since.get_or_insert_with(std::time::Instant::now);
                    if since.elapsed() >= timeout {
                        tracing::warn!(
                            waited_s = timeout.as_secs_f64(),
                            "actor/no_replay_server: no replay server subscribed to the steps; sending again"
                        );
                        waiting_since = Some(std::time::Instant::now());
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                // Ok(0) here: shutting down and the replay server has gone already (it
                // exits first, checkpoint flushed), so this last step has nowhere to go.
                Ok(_) => return Ok(()),
                Err(e) if !stopped(stop) => {
                    tracing::warn!(error = ?e, waited_s = timeout.as_secs_f64(), "actor/backpressure_wait: the replay server holds steps back; sending again");
                }
                Err(e) => {
                    return Err(ProcessError::Transport(format!(
                        "step not delivered at shutdown: {e:?}"
                    )));
                }
            }
        }
    };
    for (index, slot) in slots.iter().enumerate() {
        send(&publisher, index, slot, policy.version)?;
    }
    // How long this start took (a restart's recovery, split in the soak's report).
    tracing::info!(
        since_start_s = process_age_s(),
        policy_version = policy.version,
        "actor/first_step: stepping and publishing"
    );
    let mut agent_steps = 0u64;
    let mut run_steps = RunSteps::new(who.limits.actors);
    let mut exploring = true;
    let started = Instant::now();
    let mut last_log = Instant::now();
    while !stopped(stop) {
        poll(&mut policy)?;
        run_steps.report(reported_steps.get(), agent_steps);
        let global_steps = run_steps.estimate(agent_steps);
        let explore = policy.version == 0 || global_steps < config.actor.exploration_steps;
        if exploring && !explore {
            exploring = false;
            tracing::info!(
                run_env_steps = global_steps,
                agent_steps,
                "actor/exploration_done: the policy acts from now on"
            );
        }
        let actions: Vec<Vec<f32>> = if explore {
            policy.skip();
            slots
                .iter()
                .map(|_| {
                    (0..layout.action_len)
                        .map(|_| rng.uniform(-1.0, 1.0) as f32)
                        .collect()
                })
                .collect()
        } else {
            let stacks: Vec<Vec<u8>> = slots.iter().map(|s| s.env.stacked()).collect();
            let obs: Vec<Observation<'_>> = slots
                .iter()
                .zip(&stacks)
                .map(|(s, stack)| Observation {
                    stack,
                    step: &s.last,
                    prev_action: &s.prev_action,
                })
                .collect();
            policy.explore(&obs, global_steps, &mut rng)?
        };
        for (index, (slot, action)) in slots.iter_mut().zip(actions).enumerate() {
            slot.last = slot.env.step(&action)?;
            slot.step_index += 1;
            slot.prev_action = action;
            slot.episode_return += slot.last.reward;
            slot.success |= slot.last.success;
            agent_steps += 1;
            send(&publisher, index, slot, policy.version)?;
            if slot.last.last() {
                let stats = EpisodeStats {
                    schema_version: SCHEMA_VERSION,
                    actor: who.index,
                    env_slot: index as u32,
                    length: slot.step_index,
                    episode: slot.episode,
                    policy_version: policy.version,
                    actor_env_steps: agent_steps,
                    episode_return: slot.episode_return,
                    success: u8::from(slot.success),
                    eval: 0,
                    truncated: u8::from(slot.last.truncated),
                    ..Default::default()
                };
                episodes
                    .send_copy(stats)
                    .map_err(|e| ProcessError::Transport(format!("episodes: {e:?}")))?;
                slot.episode += 1;
                slot.step_index = 0;
                slot.episode_return = 0.0;
                slot.success = false;
                slot.prev_action.fill(0.0);
                slot.last = slot
                    .env
                    .reset(episode_seed(seed, who.index, index, slot.episode))?;
                send(&publisher, index, slot, policy.version)?;
            }
        }
        if last_log.elapsed() > Duration::from_secs(10) {
            let rate = agent_steps as f64 / started.elapsed().as_secs_f64();
            tracing::info!(
                agent_steps,
                policy_version = policy.version,
                steps_per_s = rate,
                "actor/env_steps_per_s"
            );
            last_log = Instant::now();
        }
    }
    // iceoryx2 drops what a gone publisher had queued: before the publisher goes, hear
    // from the replay that it holds every step sent (at once when it has gone already).
    if !flush_steps(publisher.wake(), &wake, who.index, FLUSH_TIMEOUT)? {
        tracing::warn!(
            waited_s = FLUSH_TIMEOUT.as_secs_f64(),
            "actor/flush_unanswered: the replay did not confirm the last steps (gone, or \
             holding them back); the ones still queued may be lost"
        );
    }
    Ok(agent_steps)
}

#[allow(clippy::too_many_arguments)]
fn run_eval(
    config: &ActorRunConfig,
    who: &ActorIdentity,
    mut env: WrappedEnv,
    policy: &mut Policy,
    episodes: &mmrl_shared::ipc::EpisodePublisher,
    poll: &mut dyn FnMut(&mut Policy) -> Result<(), ProcessError>,
    run_steps: &std::cell::Cell<u64>,
    wake: &WakeListener,
    stop: &StopFlag,
) -> Result<u64, ProcessError> {
    // The last round of trained weights: their start and version, and the run's frames.
    let mut last_round: Option<EvalPoint> = None;
    let repeat = u64::from(config.env.wrappers.action_repeat.max(1));
    let mut steps = 0u64;
    let mut round = 0u64;
    // Round 0 is the uniform random policy (version 0): the baseline the launcher reports.
    let seed = who.seed_base(config.actor.seed);
    let mut rng =
        RandomState::new((episode_seed(seed, who.index, usize::MAX - 1, 0) & 0xffff_ffff) as u32);
    // A resumed run has its random-policy round already (eval.csv's version 0).
    let mut random_done = who.resumed;
    while !stopped(stop) {
        poll(policy)?;
        let random_round = !random_done;
        let run_frames = run_steps.get() * repeat;
        let now = EvalPoint {
            learner_start: policy.learner_start,
            version: policy.version,
            frames: run_frames,
        };
        if !random_round && !config.eval.due(now, last_round) {
            // Asleep until new weights or replay stats (the run's env steps) arrive; the
            // bound is for the control events and signals `poll` looks at.
            wait_events(wake, EVAL_IDLE_MAX)?;
            continue;
        }
        random_done = true;
        let version = if random_round { 0 } else { policy.version };
        if !random_round {
            last_round = Some(now);
        }
        let mut frames = Vec::new();
        for episode in 0..config.eval.episodes {
            let seed = episode_seed(seed ^ 0xe5a1, who.index, episode as usize, round);
            let mut t = env.reset(seed)?;
            let keep_frames =
                episode == 0 && who.run_dir.is_some() && !random_round && env.spec().has_image();
            let (mut total, mut success, mut length) = (0.0, false, 0u32);
            let mut prev_action = vec![0.0f32; env.spec().action_size as usize];
            while !t.last() && !stopped(stop) {
                if keep_frames {
                    frames.push(t.frame.clone());
                }
                let action: Vec<f32> = if random_round {
                    (0..env.spec().action_size)
                        .map(|_| rng.uniform(-1.0, 1.0) as f32)
                        .collect()
                } else {
                    let stack = env.stacked();
                    policy
                        .act(&[Observation {
                            stack: &stack,
                            step: &t,
                            prev_action: &prev_action,
                        }])?
                        .remove(0)
                };
                t = env.step(&action)?;
                prev_action = action;
                total += t.reward;
                success |= t.success;
                length += 1;
                steps += 1;
            }
            if stopped(stop) {
                break;
            }
            let stats = EpisodeStats {
                schema_version: SCHEMA_VERSION,
                actor: who.index,
                length,
                episode: round * u64::from(config.eval.episodes) + u64::from(episode),
                policy_version: version,
                actor_env_steps: steps,
                episode_return: total,
                success: u8::from(success),
                eval: 1,
                truncated: u8::from(t.truncated),
                ..Default::default()
            };
            episodes
                .send_copy(stats)
                .map_err(|e| ProcessError::Transport(format!("episodes: {e:?}")))?;
            tracing::info!(version, episode_return = total, success, "eval/episode");
        }
        if let (Some(dir), false) = (&who.run_dir, frames.is_empty()) {
            // One video per round (`eval-v<version>-f<frames>.gif`), and `eval.gif` the newest.
            let spec = env.spec();
            let run_frames = last_round.map_or(0, |last| last.frames);
            let path = dir
                .join("videos")
                .join(format!("eval-v{version}-f{run_frames}.gif"));
            match write_gif(&path, &frames, spec.image_width, spec.image_height, 4) {
                Ok(()) => {
                    if let Err(e) = std::fs::copy(&path, dir.join("videos").join("eval.gif")) {
                        tracing::warn!(error = %e, "cannot write videos/eval.gif");
                    }
                }
                Err(e) => tracing::warn!(error = %e, "cannot write the eval GIF"),
            }
        }
        round += 1;
    }
    std::thread::sleep(Duration::from_millis(300));
    Ok(steps)
}

/// `mmrl-actor run`: act in a run.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The run's resolved config (TOML: [env], [actor], [eval], [learner.agent]).
    #[arg(long)]
    pub config: std::path::PathBuf,
    /// Run id (namespaces the run's iceoryx2 services).
    #[arg(long)]
    pub run_id: String,
    /// Actor index (0-based; evaluators count separately).
    #[arg(long, default_value_t = 0)]
    pub index: u32,
    /// Evaluation role: the deterministic policy every M versions; publishes no steps.
    #[arg(long)]
    pub eval: bool,
    /// Actor processes of the run (sizes the services).
    #[arg(long)]
    pub actors: usize,
    /// Evaluator processes of the run.
    #[arg(long, default_value_t = 1)]
    pub evaluators: usize,
    /// Run directory (the eval role writes videos/eval.gif there).
    #[arg(long)]
    pub run_dir: Option<std::path::PathBuf>,
    /// Earlier starts of this actor's place in the run (crash restarts, resumed runs):
    /// mixed into the episode seeds.
    #[arg(long, default_value_t = 0)]
    pub incarnation: u64,
    /// The run is resumed: the evaluator skips its random-policy round.
    #[arg(long)]
    pub resumed: bool,
}

/// `mmrl-actor spec`: check the actor's sections of a run config and write the run's
/// EnvSpec file (for the replay server and the learner).
#[derive(Debug, Clone, clap::Args)]
pub struct SpecArgs {
    /// The run config.
    #[arg(long)]
    pub config: std::path::PathBuf,
    /// Where to write the spec TOML.
    #[arg(long)]
    pub out: std::path::PathBuf,
    /// Also write `[env]`, `[actor]` and `[eval]` with every default filled in (TOML) here.
    #[arg(long)]
    pub resolved: Option<std::path::PathBuf>,
}

/// Runs `mmrl-actor run`.
pub fn cli_run(args: &RunArgs) -> Result<u64, ProcessError> {
    let config = ActorRunConfig::from_file(&args.config)?;
    // SAFETY: the process is still single-threaded here (config parsed; no IPC node, no
    // renderer, no libtorch pool yet), so nothing reads the environment concurrently.
    unsafe { std::env::set_var("LP_NUM_THREADS", config.actor.render_threads.to_string()) };
    crate::render::select_render_device(config.actor.render_device).map_err(|detail| {
        ProcessError::Config {
            path: args.config.display().to_string(),
            detail,
        }
    })?;
    let stop = mmrl_shared::signals::stop_flag()
        .map_err(|e| ProcessError::Transport(format!("cannot install the signal handlers: {e}")))?;
    let who = ActorIdentity {
        run_id: args.run_id.clone(),
        index: args.index,
        eval: args.eval,
        limits: RunLimits {
            actors: args.actors,
            evaluators: args.evaluators,
        },
        run_dir: args.run_dir.clone(),
        incarnation: args.incarnation,
        resumed: args.resumed,
    };
    run(&config, &who, &stop)
}

/// Runs `mmrl-actor spec`.
pub fn cli_spec(args: &SpecArgs) -> Result<EnvSpec, ProcessError> {
    let config = ActorRunConfig::from_file(&args.config)?;
    let spec = wire_spec(&config.env)?;
    Policy::new(&config.policy, &spec)?;
    mmrl_shared::spec_file::SpecFile::write(&spec, config.env.wrappers.action_repeat, &args.out)
        .map_err(|e| ProcessError::Config {
            path: args.out.display().to_string(),
            detail: e.to_string(),
        })?;
    if let Some(path) = &args.resolved {
        let bad = |detail: String| ProcessError::Config {
            path: path.display().to_string(),
            detail,
        };
        let mut sections = toml::Table::new();
        for (name, value) in [
            ("env", toml::Value::try_from(&config.env)),
            ("actor", toml::Value::try_from(&config.actor)),
            ("eval", toml::Value::try_from(&config.eval)),
        ] {
            sections.insert(name.to_string(), value.map_err(|e| bad(e.to_string()))?);
        }
        let text = toml::to_string(&sections).map_err(|e| bad(e.to_string()))?;
        std::fs::write(path, text).map_err(|e| bad(e.to_string()))?;
    }
    Ok(spec)
}

/// Writes CHW frames as an animated GIF (`delay_cs` hundredths of a second per frame).
pub fn write_gif(
    path: &Path,
    frames_chw: &[Vec<u8>],
    width: u32,
    height: u32,
    delay_cs: u16,
) -> Result<(), ProcessError> {
    let io = |e: String| ProcessError::Config {
        path: path.display().to_string(),
        detail: e,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| io(e.to_string()))?;
    }
    let file = std::fs::File::create(path).map_err(|e| io(e.to_string()))?;
    let mut encoder = gif::Encoder::new(
        std::io::BufWriter::new(file),
        width as u16,
        height as u16,
        &[],
    )
    .map_err(|e| io(e.to_string()))?;
    encoder
        .set_repeat(gif::Repeat::Infinite)
        .map_err(|e| io(e.to_string()))?;
    for chw in frames_chw {
        let rgb = crate::render::chw_to_hwc(chw, height as usize, width as usize);
        let mut frame = gif::Frame::from_rgb_speed(width as u16, height as u16, &rgb, 10);
        frame.delay = delay_cs.max(2);
        encoder.write_frame(&frame).map_err(|e| io(e.to_string()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const CONFIG: &str = r#"
[env]
task = "dmc/cartpole-swingup"
[env.dmc.render]
height = 32
width = 32
[actor]
envs_per_actor = 2
exploration_steps = 10
[learner.agent]
kind = "merl"
[learner.agent.network]
modalities = ["image", "proprio"]
"#;

    #[test]
    fn a_coral_run_acts_at_its_paper_s_action_repeat_unless_the_config_names_one() {
        let base = "[env]\ntask = \"dmc/reacher-easy\"\n[learner.agent]\nkind = \"coral\"\n";
        let config = ActorRunConfig::from_toml(base, "t").unwrap();
        assert_eq!(
            config.env.wrappers.action_repeat, 4,
            "CoRAL App. A.1: reacher 4"
        );
        let walker =
            ActorRunConfig::from_toml(&base.replace("reacher-easy", "walker-walk"), "t").unwrap();
        assert_eq!(walker.env.wrappers.action_repeat, 2);
        let named = "[env]\ntask = \"dmc/reacher-easy\"\n[env.wrappers]\naction_repeat = 1\n[learner.agent]\nkind = \"coral\"\n";
        let named = ActorRunConfig::from_toml(named, "t").unwrap();
        assert_eq!(named.env.wrappers.action_repeat, 1);
        let merl = ActorRunConfig::from_toml(&base.replace("coral", "merl"), "t").unwrap();
        assert_eq!(
            merl.env.wrappers.action_repeat, 1,
            "MERL keeps the wrappers' default"
        );
    }

    #[test]
    fn two_actors_count_the_run_s_steps_not_their_own() {
        // Two actors, exploration over 400 run steps: each actor ends its uniform phase
        // after about 200 of its own steps, not 400.
        let mut steps = RunSteps::new(2);
        assert_eq!(steps.estimate(150), 300);
        assert!(steps.estimate(199) < 400 && steps.estimate(200) >= 400);
        // The replay's count arrives: it replaces the estimate's base.
        steps.report(350, 160);
        assert_eq!(steps.estimate(160), 350);
        assert_eq!(steps.estimate(185), 400);
        // An older report changes nothing.
        steps.report(300, 170);
        assert_eq!(steps.estimate(185), 400);
        assert_eq!(RunSteps::new(0).estimate(5), 5, "at least one actor");
    }

    #[test]
    fn config_sections_parse_and_bad_ones_are_named() {
        let config = ActorRunConfig::from_toml(CONFIG, "test.toml").unwrap();
        assert_eq!(config.actor.envs_per_actor, 2);
        assert_eq!(config.eval, EvalConfig::default());
        let bad = CONFIG.replace("exploration_steps = 10", "exploration_stepz = 10");
        let err = ActorRunConfig::from_toml(&bad, "test.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("actor.exploration_stepz"), "{err}");
        let other = CONFIG.replace("kind = \"merl\"", "kind = \"ppo\"");
        assert!(
            ActorRunConfig::from_toml(&other, "t")
                .unwrap_err()
                .to_string()
                .contains("ppo")
        );
        let zero = CONFIG.replace("envs_per_actor = 2", "envs_per_actor = 0");
        assert!(ActorRunConfig::from_toml(&zero, "t").is_err());
    }

    #[test]
    fn perturbations_come_from_the_config_and_only_for_dmc() {
        let occluded = CONFIG.replace("[actor]", "[env.perturb.occlusions]\ndisks = 3\n[actor]");
        let config = ActorRunConfig::from_toml(&occluded, "t").unwrap();
        assert_eq!(
            config.env.perturb.occlusions.as_ref().map(|o| o.disks),
            Some(3)
        );
        let mut plain = make_env(&ActorRunConfig::from_toml(CONFIG, "t").unwrap().env).unwrap();
        let mut with_disks = make_env(&config.env).unwrap();
        let (a, b) = (plain.reset(5).unwrap(), with_disks.reset(5).unwrap());
        assert_eq!(a.proprio, b.proprio, "occluders change pixels only");
        assert_ne!(a.frame, b.frame, "the occluders are drawn");
        let mut jaco = config.env.clone();
        jaco.task = "jaco/reach-duplo".into();
        let err = make_env(&jaco)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("dmc/ tasks only"), "{err}");
    }

    #[test]
    fn evaluation_rounds_follow_versions_or_env_frames() {
        let by_versions = EvalConfig {
            every_versions: 10,
            every_frames: 0,
            episodes: 1,
        };
        let at = |learner_start, version, frames| EvalPoint {
            learner_start,
            version,
            frames,
        };
        assert!(
            !by_versions.due(at(1, 0, 0), None),
            "no trained weights yet"
        );
        assert!(
            by_versions.due(at(1, 3, 100), None),
            "the first trained weights at once"
        );
        assert!(!by_versions.due(at(1, 12, 9_000), Some(at(1, 3, 100))));
        assert!(by_versions.due(at(1, 13, 200), Some(at(1, 3, 100))));
        // A restarted learner's first weights, under a number below the last round's.
        assert!(
            by_versions.due(at(2, 8, 9_500), Some(at(1, 13, 200))),
            "another learner start at once"
        );
        assert!(!by_versions.due(at(2, 17, 9_600), Some(at(2, 8, 9_500))));
        let by_frames = EvalConfig {
            every_versions: 10,
            every_frames: 10_000,
            episodes: 1,
        };
        assert!(
            !by_frames.due(at(1, 50, 10_099), Some(at(1, 3, 100))),
            "versions do not count"
        );
        assert!(
            !by_frames.due(at(2, 50, 10_099), Some(at(1, 3, 100))),
            "nor learner starts"
        );
        assert!(by_frames.due(at(1, 4, 10_100), Some(at(1, 3, 100))));
        let toml = "[env]\ntask = \"dmc/cartpole-swingup\"\n[eval]\nevery_frames = 5000\n[learner.agent]\nkind = \"merl\"\n";
        let config = ActorRunConfig::from_toml(toml, "t").unwrap();
        assert_eq!(config.eval.every_frames, 5000);
    }

    #[test]
    fn sac_state_policies_act_deterministically_in_eval_and_explore_in_bounds() {
        let sac = "[env]\ntask = \"dmc/cartpole-swingup\"\n[env.dmc]\npixels = false\n[learner.agent]\nkind = \"sac_state\"\n";
        let config = ActorRunConfig::from_toml(sac, "t").unwrap();
        assert!(matches!(
            config.policy,
            PolicyConfig::Feedforward {
                exploration: Exploration::TanhGaussian { .. },
                ..
            }
        ));
        let env = make_env(&config.env).unwrap();
        let spec = *env.spec();
        assert!(!spec.has_image(), "pixels off: no image modality");
        let mut policy = Policy::new(&config.policy, &spec).unwrap();
        let (stack, step) = (env_stack(&spec), time_step(&spec, 0.3, 0.1));
        assert!(stack.is_empty() && step.frame.is_empty());
        let prev = vec![0.0; spec.action_size as usize];
        let obs = [Observation {
            stack: &stack,
            step: &step,
            prev_action: &prev,
        }];
        let act = policy.act(&obs).unwrap();
        assert_eq!(act[0].len(), spec.action_size as usize);
        assert_eq!(
            act,
            policy.act(&obs).unwrap(),
            "eval actions are deterministic"
        );
        let mut rng = RandomState::new(3);
        let a = policy.explore(&obs, 0, &mut rng).unwrap();
        let b = policy.explore(&obs, 0, &mut rng).unwrap();
        assert_eq!(a[0].len(), spec.action_size as usize);
        assert_ne!(a, b, "exploration samples");
        assert!(
            a.iter()
                .chain(&b)
                .flatten()
                .all(|v| (-1.0..=1.0).contains(v))
        );
    }

    /// A tiny CoRAL agent on 68×68 renders with the frame stack of 3 left on.
    const CORAL: &str = r#"
[env]
task = "dmc/cartpole-swingup"
[env.dmc.render]
height = 68
width = 68
[actor]
envs_per_actor = 2
[learner.agent]
kind = "coral"
[learner.agent.network.encoder]
conv_depth = 2
vector_layers = 1
vector_hidden_dim = 8
[learner.agent.network.rssm]
deter_dim = 6
stoch_dim = 3
hidden_dim = 8
hidden_layers = 1
[learner.agent.network.actor]
layers = 1
hidden_dim = 8
"#;

    #[test]
    fn coral_policies_filter_single_frames_load_learner_weights_and_name_bad_config() {
        let config = ActorRunConfig::from_toml(CORAL, "t").unwrap();
        let PolicyConfig::Coral(coral) = &config.policy else {
            panic!("coral kind gives the coral policy")
        };
        assert_eq!(
            coral.exploration,
            mmrl_shared::config::learner::CoralExploration::Sac
        );
        let mut env = make_env(&config.env).unwrap();
        let spec = *env.spec();
        assert_eq!(spec.frame_stack, 3);
        let mut policy = Policy::new(&config.policy, &spec).unwrap();
        // The learner's policy VarStore: CoralPolicyNet at the root for one frame's channels.
        let learner_vs = VarStore::new(Device::Cpu);
        let dims = ObsDims {
            image: Some((i64::from(spec.image_channels), 68, 68)),
            ..ObsDims::from_spec(&spec)
        };
        mmrl_shared::nets::rssm::CoralPolicyNet::new(&learner_vs.root(), &coral.network, &dims)
            .unwrap();
        let weights = mmrl_shared::nets::flat_weights(&learner_vs).unwrap();
        let header = mmrl_shared::wire::WeightsHeader {
            schema_version: SCHEMA_VERSION,
            version: 2,
            parameter_count: weights.len() as u64,
            layout_hash: mmrl_shared::nets::weights_layout_hash(&learner_vs),
            env_layout_hash: spec.layout_hash,
            ..Default::default()
        };
        assert!(
            policy
                .maybe_load(&header, &weights, spec.layout_hash)
                .unwrap(),
            "learner-layout weights load"
        );
        // Acting on a real episode: the newest single frame, the previous action, first flags.
        let mut step = env.reset(3).unwrap();
        assert!(step.first);
        let mut prev = vec![0.0f32; spec.action_size as usize];
        let mut rng = RandomState::new(1);
        for t in 0..5 {
            let stack = env.stacked();
            assert_eq!(stack.len(), 3 * step.frame.len());
            let obs = [Observation {
                stack: &stack,
                step: &step,
                prev_action: &prev,
            }];
            let action = if t % 2 == 0 {
                policy.explore(&obs, 0, &mut rng).unwrap()
            } else {
                policy.act(&obs).unwrap()
            };
            assert_eq!(action[0].len(), spec.action_size as usize);
            assert!(action[0].iter().all(|a| (-1.0..=1.0).contains(a)));
            step = env.step(&action[0]).unwrap();
            prev = action.into_iter().next().unwrap();
        }
        for (set, named) in [
            ("kind = \"coral\"\nbehavior = \"planning\"", "planning"),
            (
                "kind = \"coral\"\nbehavior = \"imagination\"\nimagination = { exploration_std = nan }",
                "exploration_std",
            ),
        ] {
            let bad = CORAL.replace("kind = \"coral\"", set);
            let err = ActorRunConfig::from_toml(&bad, "t")
                .unwrap_err()
                .to_string();
            assert!(err.contains(named), "{set}: {err}");
        }
        let small = CORAL.replace("height = 68\nwidth = 68", "height = 48\nwidth = 48");
        let config = ActorRunConfig::from_toml(&small, "t").unwrap();
        let spec = *make_env(&config.env).unwrap().spec();
        let err = Policy::new(&config.policy, &spec)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("env.dmc.render"), "{err}");
    }

    #[test]
    fn episode_seeds_differ_per_stream_and_fit_32_bits() {
        let a = episode_seed(1, 0, 0, 0);
        assert_ne!(a, episode_seed(1, 1, 0, 0));
        assert_ne!(a, episode_seed(1, 0, 1, 0));
        assert_ne!(a, episode_seed(1, 0, 0, 1));
        assert!(a <= u64::from(u32::MAX));
    }

    #[test]
    fn the_process_age_is_measured_from_its_start() {
        let age = process_age_s().expect("/proc is readable");
        let busy = std::time::Instant::now();
        while busy.elapsed() < Duration::from_millis(50) {}
        let later = process_age_s().expect("/proc is readable");
        // The test binary has run for at least as long as this test; ticks are 10 ms.
        assert!(age >= 0.0 && later >= age + 0.03, "{age} then {later}");
        assert!(later < 24.0 * 3600.0, "{later} s");
    }

    #[test]
    fn the_policy_acts_in_bounds_and_loads_only_matching_newer_weights() {
        let config = ActorRunConfig::from_toml(CONFIG, "t").unwrap();
        let env = make_env(&config.env).unwrap();
        let spec = *env.spec();
        assert_eq!(spec.low(), &[-1.0]);
        let mut policy = Policy::new(&config.policy, &spec).unwrap();
        let (stack, step) = (env_stack(&spec), time_step(&spec, 0.1, 0.0));
        let prev = vec![0.0; spec.action_size as usize];
        let obs = [Observation {
            stack: &stack,
            step: &step,
            prev_action: &prev,
        }; 2];
        let actions = policy.act(&obs).unwrap();
        assert_eq!(actions.len(), 2);
        assert!(actions.iter().flatten().all(|a| (-1.0..=1.0).contains(a)));

        let weights = vec![0.0f32; policy.parameters as usize];
        let header = mmrl_shared::wire::WeightsHeader {
            schema_version: SCHEMA_VERSION,
            version: 3,
            parameter_count: policy.parameters,
            layout_hash: policy.layout_hash,
            env_layout_hash: spec.layout_hash,
            ..Default::default()
        };
        assert!(
            policy
                .maybe_load(&header, &weights, spec.layout_hash)
                .unwrap()
        );
        assert_eq!(policy.version, 3);
        // All-zero weights: the action is tanh(0) = 0.
        let actions = policy.act(&obs).unwrap();
        assert!(actions.iter().flatten().all(|&a| a == 0.0));
        // An older version is ignored; another layout is refused.
        assert!(
            !policy
                .maybe_load(&header, &weights, spec.layout_hash)
                .unwrap()
        );
        let other = mmrl_shared::wire::WeightsHeader {
            version: 4,
            layout_hash: 1,
            ..header
        };
        assert!(
            policy
                .maybe_load(&other, &weights, spec.layout_hash)
                .is_err()
        );
        assert_eq!(policy.version, 3);
        // A restarted learner goes on from its checkpoint: its version 2 comes after the
        // first start's version 3 (other weights under a number already seen) ...
        let ones = vec![1.0f32; policy.parameters as usize];
        let resumed = mmrl_shared::wire::WeightsHeader {
            learner_start: 2,
            version: 2,
            ..header
        };
        assert!(
            policy
                .maybe_load(&resumed, &ones, spec.layout_hash)
                .unwrap(),
            "the resumed learner's weights"
        );
        assert_eq!((policy.learner_start, policy.version), (2, 2));
        assert!(
            policy
                .act(&obs)
                .unwrap()
                .iter()
                .flatten()
                .all(|&a| a != 0.0)
        );
        // ... and the first start's weights, arriving late, no longer replace them.
        let late = mmrl_shared::wire::WeightsHeader {
            learner_start: 1,
            version: 9,
            ..header
        };
        assert!(
            !policy
                .maybe_load(&late, &weights, spec.layout_hash)
                .unwrap()
        );
        assert_eq!((policy.learner_start, policy.version), (2, 2));
    }

    /// A step with constant proprio and state values and a grey frame.
    fn time_step(spec: &EnvSpec, proprio: f32, state: f32) -> TimeStep {
        TimeStep {
            reward: 0.0,
            discount: 1.0,
            first: true,
            terminal: false,
            truncated: false,
            success: false,
            frame: vec![
                128u8;
                (spec.image_channels * spec.image_height * spec.image_width) as usize
            ],
            proprio: vec![proprio; spec.proprio_size as usize],
            state: vec![state; spec.state_size as usize],
        }
    }

    fn env_stack(spec: &EnvSpec) -> Vec<u8> {
        vec![
            128u8;
            (spec.frame_stack * spec.image_channels * spec.image_height * spec.image_width) as usize
        ]
    }
}
