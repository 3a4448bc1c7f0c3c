//! The actor side of CoRAL (`learner.agent.kind = "coral"`): the RSSM filter run online,
//! one recurrent state per env slot, and the actor head on `[h_t, mean of s_t]`.
//!
//! The network is [`CoralPolicyNet`] from `mmrl-shared`, built from
//! `[learner.agent.network]` (the [`CoralPolicyConfig`] that
//! `mmrl_shared::config::learner::AgentConfig::policy` gives, from the one config model the
//! learner reads too) for one frame's channels — the
//! same layout as the learner's `policy` VarStore, so its flat weights load here (the
//! weights' layout hash says whether they do). The filter sees the newest single frame
//! (the replay's sequences carry single frames, never stacks), centre-cropped to the
//! encoder's 64×64, the proprio vector and the action that led to the step, and resets its
//! state at an episode's first step. A slot whose filter did not run on its previous step
//! (random actions before the first weights or during `actor.exploration_steps`) restarts from
//! the zero state, as the learner's sub-sequences that begin mid-episode do.
//!
//! Acting: during collection the model-free agent (`behavior` absent or `"sac"`) samples
//! its tanh-Gaussian and the posterior state; the model-based contract (`behavior =
//! "imagination"`) acts with `tanh(mean)` plus Gaussian noise of std
//! `[learner.agent.imagination].exploration_std` (0.3), clipped to [-1, 1]. Evaluation
//! is deterministic: `tanh(mean)` on the posterior mean.

use mmrl_shared::config::learner::{CoralExploration, CoralPolicyConfig};
use mmrl_shared::nets::rssm::{CoralPolicyNet, RssmState};
use mmrl_shared::nets::{Modality, ObsDims, ObsTensors};
use mmrl_shared::wire::EnvSpec;
use tch::{Device, Kind, Tensor, nn::VarStore};

use crate::error::ProcessError;
use crate::rng::RandomState;

/// One env slot's input to a filter step.
#[derive(Debug, Clone, Copy)]
pub struct SlotObservation<'a> {
    /// The newest frame, `C × H × W` bytes (not the stack).
    pub frame: &'a [u8],
    /// The proprio vector.
    pub proprio: &'a [f32],
    /// The action that led to this step (zeros on an episode's first step).
    pub prev_action: &'a [f32],
    /// This is an episode's first step: the state resets.
    pub first: bool,
}

/// The CoRAL policy of one actor process: the network and the per-slot filter state.
pub struct CoralPolicy {
    vs: VarStore,
    net: CoralPolicyNet,
    exploration: CoralExploration,
    frame: (i64, i64, i64),
    proprio: i64,
    action: usize,
    uses_image: bool,
    uses_proprio: bool,
    /// `[E, ..]` state of the slots after their last filter step.
    state: Option<RssmState>,
    /// Per slot: the filter ran on the slot's previous step, so `state` is its belief.
    tracked: Vec<bool>,
    /// Layout hash of the VarStore (what the learner's weights must carry).
    pub layout_hash: u64,
    /// Parameters of the VarStore.
    pub parameters: u64,
}

impl std::fmt::Debug for CoralPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CoralPolicy")
            .field("exploration", &self.exploration)
            .field("frame", &self.frame)
            .field("layout_hash", &self.layout_hash)
            .field("parameters", &self.parameters)
            .finish_non_exhaustive()
    }
}

impl CoralPolicy {
    /// Builds the network (random weights) on the CPU for `spec`.
    pub fn new(config: &CoralPolicyConfig, spec: &EnvSpec) -> Result<Self, ProcessError> {
        let dims = ObsDims::one_frame(spec);
        let network = &config.network;
        let uses_image = network.modalities.contains(&Modality::Image);
        let size = network.encoder.image_size;
        if uses_image && (i64::from(spec.image_height) < size || i64::from(spec.image_width) < size)
        {
            return Err(ProcessError::Config {
                path: "[env.dmc.render]".into(),
                detail: format!(
                    "coral's conv encoder takes {size}×{size} crops; the task renders {}×{} (set env.dmc.render.height/width to at least {size}: 76 for contrastive image losses, 64 for reconstruction)",
                    spec.image_height, spec.image_width
                ),
            });
        }
        let vs = VarStore::new(Device::Cpu);
        let net = CoralPolicyNet::new(&vs.root(), network, &dims)?;
        let layout_hash = mmrl_shared::nets::weights_layout_hash(&vs);
        let parameters = mmrl_shared::nets::parameter_count(&vs) as u64;
        Ok(CoralPolicy {
            vs,
            net,
            exploration: config.exploration.clone(),
            frame: dims.image.unwrap_or((0, 0, 0)),
            proprio: dims.proprio,
            action: spec.action_size as usize,
            uses_image,
            uses_proprio: network.observed_modalities().contains(&Modality::Proprio),
            state: None,
            tracked: Vec::new(),
            layout_hash,
            parameters,
        })
    }

    /// The VarStore the learner's weights load into.
    pub fn var_store_mut(&mut self) -> &mut VarStore {
        &mut self.vs
    }

    /// How it explores.
    pub fn exploration(&self) -> &CoralExploration {
        &self.exploration
    }

    /// Forgets every slot's state (the policy did not act on this step): each slot's next
    /// filter step starts from the zero state.
    pub fn forget(&mut self) {
        self.tracked.fill(false);
    }

    /// Whether slot `slot`'s filter state follows its episode.
    pub fn tracks(&self, slot: usize) -> bool {
        self.tracked.get(slot).copied().unwrap_or(false)
    }

    /// One filter step and action for every slot (slot i = `slots[i]`). `rng`: collection
    /// (the posterior sampled, the behavior's exploration); None: evaluation (posterior
    /// mean, `tanh(mean)`). Actions are in [-1, 1].
    pub fn step(
        &mut self,
        slots: &[SlotObservation<'_>],
        rng: Option<&mut RandomState>,
    ) -> Result<Vec<Vec<f32>>, ProcessError> {
        let n = slots.len();
        if n == 0 {
            return Ok(Vec::new());
        }
        if self.tracked.len() != n {
            self.tracked = vec![false; n];
            self.state = None;
        }
        let (c, h, w) = self.frame;
        let batch = n as i64;
        let first: Vec<f32> = slots
            .iter()
            .zip(&self.tracked)
            .map(|(s, &t)| if s.first || !t { 1.0 } else { 0.0 })
            .collect();
        let check = |what: &str, got: usize, want: usize| -> Result<(), ProcessError> {
            if got == want {
                Ok(())
            } else {
                Err(ProcessError::Transport(format!(
                    "coral policy: {what} has {got} values, the network takes {want}"
                )))
            }
        };
        let mut frames = Vec::with_capacity(if self.uses_image {
            n * (c * h * w) as usize
        } else {
            0
        });
        let (mut proprio, mut prev_action) = (
            Vec::with_capacity(n * self.proprio as usize),
            Vec::with_capacity(n * self.action),
        );
        for slot in slots {
            if self.uses_image {
                check("a frame", slot.frame.len(), (c * h * w) as usize)?;
                frames.extend_from_slice(slot.frame);
            }
            check(
                "a proprio vector",
                slot.proprio.len(),
                self.proprio as usize,
            )?;
            check("a previous action", slot.prev_action.len(), self.action)?;
            proprio.extend_from_slice(slot.proprio);
            prev_action.extend_from_slice(slot.prev_action);
        }
        let obs = ObsTensors {
            image: if self.uses_image {
                Some(Tensor::f_from_slice(&frames)?.view([batch, c, h, w]))
            } else {
                None
            },
            proprio: if self.uses_proprio {
                Some(Tensor::f_from_slice(&proprio)?.view([batch, self.proprio]))
            } else {
                None
            },
            state: None,
        };
        let prev_action = Tensor::f_from_slice(&prev_action)?.view([batch, self.action as i64]);
        let first = Tensor::f_from_slice(&first)?;
        let prev = match &self.state {
            Some(state) => state.shallow_clone(),
            None => self.net.rssm.initial(batch, Device::Cpu),
        };
        let a = self.action as i64;
        let gaussians = |rng: &mut RandomState, count: i64| -> Result<Tensor, ProcessError> {
            let values: Vec<f32> = (0..count).map(|_| rng.standard_normal() as f32).collect();
            Ok(Tensor::f_from_slice(&values)?)
        };
        let (state_noise, action_noise, added) = match (rng, &self.exploration) {
            (None, _) => (None, None, None),
            (Some(rng), CoralExploration::Sac) => {
                let state = gaussians(rng, batch * self.net.rssm.stoch_dim)?
                    .view([batch, self.net.rssm.stoch_dim]);
                (
                    Some(state),
                    Some(gaussians(rng, batch * a)?.view([batch, a])),
                    None,
                )
            }
            (Some(rng), CoralExploration::Imagination { exploration_std }) => {
                let state = gaussians(rng, batch * self.net.rssm.stoch_dim)?
                    .view([batch, self.net.rssm.stoch_dim]);
                let noise = gaussians(rng, batch * a)?.view([batch, a]) * *exploration_std;
                (Some(state), None, Some(noise))
            }
        };
        let (state, action) = tch::no_grad(|| {
            self.net.act_step(
                &prev,
                &prev_action,
                &obs,
                &first,
                state_noise.as_ref(),
                action_noise.as_ref(),
            )
        })?;
        let action = match added {
            Some(noise) => (action + noise).clamp(-1.0, 1.0),
            None => action,
        };
        self.state = Some(state);
        self.tracked.fill(true);
        let flat: Vec<f32> =
            Vec::<f32>::try_from(action.to_kind(Kind::Float).contiguous().view([-1]))?;
        Ok(flat.chunks(self.action).map(<[f32]>::to_vec).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mmrl_shared::wire::EnvSpecParams;

    /// One recorded step of a slot: frame, proprio, previous action, first flag.
    type Recorded = (Vec<u8>, Vec<f32>, Vec<f32>, bool);

    /// A small network (the paper's structure, tiny sizes).
    const AGENT: &str = r#"
kind = "coral"
[network.encoder]
conv_depth = 2
vector_layers = 1
vector_hidden_dim = 8
[network.rssm]
deter_dim = 6
stoch_dim = 3
hidden_dim = 8
hidden_layers = 1
[network.actor]
layers = 1
hidden_dim = 8
"#;

    fn agent(extra: &str) -> toml::Value {
        toml::Value::Table(toml::from_str(&format!("{extra}\n{AGENT}")).unwrap())
    }

    /// The actor's policy of a `[learner.agent]` table, as the actor reads it (through the
    /// learner's config model).
    fn coral_config(
        agent: &toml::Value,
    ) -> Result<CoralPolicyConfig, mmrl_shared::config::ConfigError> {
        let mut learner = toml::Table::new();
        learner.insert("agent".into(), agent.clone());
        match mmrl_shared::config::learner::LearnerConfig::from_table(&learner)?
            .agent
            .policy()
        {
            mmrl_shared::config::learner::PolicyConfig::Coral(coral) => Ok(coral),
            other => panic!("not a CoRAL policy: {other:?}"),
        }
    }

    fn spec(frame_stack: u32) -> EnvSpec {
        EnvSpec::new(&EnvSpecParams {
            task: "t",
            image: (3, 70, 68),
            proprio_size: 2,
            state_size: 3,
            action_low: &[-1.0; 2],
            action_high: &[1.0; 2],
            frame_stack,
        })
        .unwrap()
    }

    /// A deterministic pseudo-random observation of slot `slot` at step `t`.
    fn observation(spec: &EnvSpec, slot: usize, t: usize) -> (Vec<u8>, Vec<f32>, Vec<f32>) {
        let n = (spec.image_channels * spec.image_height * spec.image_width) as usize;
        let frame = (0..n)
            .map(|i| ((i * 7 + slot * 31 + t * 13) % 251) as u8)
            .collect();
        let proprio = (0..2)
            .map(|i| ((slot + 1) as f32 * 0.3 + t as f32 * 0.1 + i as f32).sin())
            .collect();
        let action = (0..2)
            .map(|i| ((slot * 5 + t * 3 + i) as f32 * 0.7).cos() * 0.9)
            .collect();
        (frame, proprio, action)
    }

    #[test]
    fn config_defaults_behaviors_and_bad_values_are_named() {
        let config = coral_config(&toml::Value::Table(
            toml::from_str("kind = \"coral\"").unwrap(),
        ))
        .unwrap();
        assert_eq!(
            config.network,
            mmrl_shared::nets::rssm::CoralNetworkConfig::default(),
            "the learner's defaults"
        );
        assert_eq!(config.exploration, CoralExploration::Sac);
        assert_eq!(
            coral_config(&agent("behavior = \"sac\""))
                .unwrap()
                .exploration,
            CoralExploration::Sac
        );
        let imagination = coral_config(&agent("behavior = \"imagination\"")).unwrap();
        assert_eq!(
            imagination.exploration,
            CoralExploration::Imagination {
                exploration_std: 0.3
            }
        );
        let set = agent(
            "behavior = \"imagination\"\nimagination = { exploration_std = 0.5, horizon = 15 }",
        );
        assert_eq!(
            coral_config(&set).unwrap().exploration,
            CoralExploration::Imagination {
                exploration_std: 0.5
            }
        );
        for (extra, named) in [
            ("behavior = \"dreamer\"", "dreamer"),
            ("behavior = 3", "behavior"),
            (
                "behavior = \"imagination\"\nimagination = { exploration_std = -1.0 }",
                "exploration_std",
            ),
            (
                "behavior = \"imagination\"\nimagination = { exploration_std = \"x\" }",
                "exploration_std",
            ),
            (
                "behavior = \"imagination\"\nimagination = 2",
                "learner.agent.imagination",
            ),
        ] {
            let err = coral_config(&agent(extra)).unwrap_err().to_string();
            assert!(err.contains(named), "{extra}: {err}");
        }
        let typo = agent("").as_table().unwrap().clone();
        let mut typo = typo;
        typo["network"]
            .as_table_mut()
            .unwrap()
            .insert("stoch".into(), toml::Value::Integer(3));
        let err = coral_config(&toml::Value::Table(typo))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("learner.agent.network") && err.contains("stoch"),
            "{err}"
        );
        // Concat with proprio still in the RSSM's modalities.
        let mut concat = agent("").as_table().unwrap().clone();
        concat["network"]
            .as_table_mut()
            .unwrap()
            .insert("concat_proprio".into(), toml::Value::Boolean(true));
        let err = coral_config(&toml::Value::Table(concat))
            .unwrap_err()
            .to_string();
        assert!(err.contains("concat_proprio"), "{err}");
    }

    #[test]
    fn frames_smaller_than_the_encoder_are_refused_with_the_render_key() {
        let config = coral_config(&agent("")).unwrap();
        let small = EnvSpec::new(&EnvSpecParams {
            task: "t",
            image: (3, 48, 48),
            proprio_size: 2,
            state_size: 3,
            action_low: &[-1.0; 2],
            action_high: &[1.0; 2],
            frame_stack: 1,
        })
        .unwrap();
        let err = CoralPolicy::new(&config, &small).unwrap_err().to_string();
        assert!(
            err.contains("env.dmc.render") && err.contains("48×48"),
            "{err}"
        );
    }

    #[test]
    fn learner_layout_weights_load_whatever_the_frame_stack() {
        // The learner builds its `policy` VarStore as CoralPolicyNet at the root, for one
        // frame's channels (its build_agent divides the stacked channels by frame_stack).
        let config = coral_config(&agent("")).unwrap();
        let spec = spec(3);
        let stacked = ObsDims::from_spec(&spec);
        let (channels, h, w) = stacked.image.unwrap();
        let learner_dims = ObsDims {
            image: Some((channels / i64::from(spec.frame_stack), h, w)),
            ..stacked
        };
        tch::manual_seed(11);
        let learner_vs = VarStore::new(Device::Cpu);
        CoralPolicyNet::new(&learner_vs.root(), &config.network, &learner_dims).unwrap();
        let weights = mmrl_shared::nets::flat_weights(&learner_vs).unwrap();
        let hash = mmrl_shared::nets::weights_layout_hash(&learner_vs);
        let mut policy = CoralPolicy::new(&config, &spec).unwrap();
        assert_eq!(
            policy.layout_hash, hash,
            "the actor's layout is the learner's"
        );
        assert_eq!(policy.parameters as usize, weights.len());
        mmrl_shared::nets::load_flat_weights(policy.var_store_mut(), hash, &weights).unwrap();
        assert_eq!(
            mmrl_shared::nets::flat_weights(&policy.vs).unwrap(),
            weights
        );
        // Another layout (Img-Only) is refused.
        let mut img_only = config.clone();
        img_only.network.modalities = vec![Modality::Image];
        let mut other = CoralPolicy::new(&img_only, &spec).unwrap();
        assert_ne!(other.layout_hash, hash);
        assert!(
            mmrl_shared::nets::load_flat_weights(other.var_store_mut(), hash, &weights).is_err()
        );
    }

    /// The learner-style batched pass over one slot's steps: `observe` over `[1, L]` from
    /// the zero state with the first flags, then the actor's `tanh(mean)` per step.
    fn batched_actions(policy: &CoralPolicy, steps: &[Recorded]) -> Vec<Vec<f32>> {
        let (c, h, w) = policy.frame;
        let l = steps.len() as i64;
        let frames: Vec<u8> = steps.iter().flat_map(|s| s.0.clone()).collect();
        let proprio: Vec<f32> = steps.iter().flat_map(|s| s.1.clone()).collect();
        let actions: Vec<f32> = steps.iter().flat_map(|s| s.2.clone()).collect();
        let first: Vec<f32> = steps.iter().map(|s| if s.3 { 1.0 } else { 0.0 }).collect();
        let frames = Tensor::from_slice(&frames).view([1, l, c, h, w]);
        let cropped = mmrl_shared::nets::rssm::crop_sequences(&frames, 64, None).unwrap();
        let proprio = Tensor::from_slice(&proprio).view([1, l, 2]);
        let obs = ObsTensors {
            image: Some(cropped.view([l, c, 64, 64])),
            proprio: Some(proprio.view([l, 2])),
            state: None,
        };
        let embed = Tensor::cat(&policy.net.encoders.forward(&obs).unwrap(), -1).view([1, l, -1]);
        let rollout = policy.net.rssm.observe(
            &embed,
            &Tensor::from_slice(&actions).view([1, l, 2]),
            &Tensor::from_slice(&first).view([1, l]),
            None,
            None,
        );
        let (mean, _) = policy.net.actor_distribution(&rollout.features());
        let flat = Vec::<f32>::try_from(mean.tanh().contiguous().view([-1])).unwrap();
        flat.chunks(2).map(<[f32]>::to_vec).collect()
    }

    #[test]
    fn the_per_slot_filter_equals_the_batched_pass_and_resets_on_first_and_after_random_steps() {
        tch::manual_seed(5);
        let config = coral_config(&agent("")).unwrap();
        let spec = spec(1);
        let mut policy = CoralPolicy::new(&config, &spec).unwrap();
        // Two slots over 9 steps: slot 0's episode restarts at step 4; slot 1's runs on.
        // Step 6 is a random-action step (the policy does not act; both slots forget).
        let (steps, restart, random) = (9usize, 4usize, 6usize);
        let mut history: [Vec<Recorded>; 2] = Default::default();
        let mut got: [Vec<Vec<f32>>; 2] = Default::default();
        for t in 0..steps {
            let obs: Vec<_> = (0..2)
                .map(|slot| {
                    let (frame, proprio, mut action) = observation(&spec, slot, t);
                    let first = t == 0 || (slot == 0 && t == restart);
                    if first {
                        action.fill(0.0);
                    }
                    (frame, proprio, action, first)
                })
                .collect();
            if t == random {
                policy.forget();
                assert!(!policy.tracks(0) && !policy.tracks(1));
                for (slot, o) in obs.into_iter().enumerate() {
                    // A fresh sub-sequence starts after the gap, as the learner's do.
                    history[slot].push(o);
                }
                continue;
            }
            let views: Vec<SlotObservation<'_>> = obs
                .iter()
                .map(|o| SlotObservation {
                    frame: &o.0,
                    proprio: &o.1,
                    prev_action: &o.2,
                    first: o.3,
                })
                .collect();
            let actions = policy.step(&views, None).unwrap();
            for (slot, (o, a)) in obs.into_iter().zip(actions).enumerate() {
                history[slot].push(o);
                got[slot].push(a);
            }
        }
        for slot in 0..2 {
            // Reference: the batched pass over each stretch the filter followed without a
            // gap (the gap at `random`, the restart at `restart` for slot 0 is a first flag).
            let mut expected = Vec::new();
            let before: Vec<_> = history[slot][..random].to_vec();
            expected.extend(batched_actions(&policy, &before));
            let mut after: Vec<_> = history[slot][random + 1..].to_vec();
            after[0].3 = true;
            expected.extend(batched_actions(&policy, &after));
            assert_eq!(got[slot].len(), expected.len());
            for (t, (g, e)) in got[slot].iter().zip(&expected).enumerate() {
                for (x, y) in g.iter().zip(e) {
                    assert!((x - y).abs() < 1e-5, "slot {slot} step {t}: {g:?} vs {e:?}");
                }
            }
        }
        // The reset is real: without slot 0's first flag at `restart` the actions differ.
        let mut no_reset: Vec<_> = history[0][..random].to_vec();
        no_reset[restart].3 = false;
        let differs = batched_actions(&policy, &no_reset)[restart..]
            .iter()
            .zip(&got[0][restart..random])
            .any(|(a, b)| a.iter().zip(b).any(|(x, y)| (x - y).abs() > 1e-5));
        assert!(
            differs,
            "the first flag changed nothing: the test cannot see a reset"
        );
    }

    #[test]
    fn collection_explores_in_bounds_and_evaluation_is_deterministic() {
        tch::manual_seed(9);
        let spec = spec(1);
        let (frame, proprio, action) = observation(&spec, 0, 0);
        // On a first step the actor's input is [h, posterior mean] of the reset state, so
        // the sampled posterior does not move this action: collection − evaluation is the
        // behavior's action noise alone.
        let view = [SlotObservation {
            frame: &frame,
            proprio: &proprio,
            prev_action: &action,
            first: true,
        }];
        for extra in [
            "",
            "behavior = \"imagination\"\nimagination = { exploration_std = 0.2 }",
            "behavior = \"imagination\"\nimagination = { exploration_std = 0.0 }",
        ] {
            let config = coral_config(&agent(extra)).unwrap();
            let mut policy = CoralPolicy::new(&config, &spec).unwrap();
            let eval = policy.step(&view, None).unwrap();
            assert_eq!(
                eval,
                policy.step(&view, None).unwrap(),
                "{extra}: evaluation is deterministic"
            );
            let mut rng = RandomState::new(4);
            let samples: Vec<Vec<f32>> = (0..250)
                .map(|_| policy.step(&view, Some(&mut rng)).unwrap().remove(0))
                .collect();
            assert!(
                samples.iter().flatten().all(|v| (-1.0..=1.0).contains(v)),
                "{extra}: out of bounds"
            );
            let diffs: Vec<f64> = samples
                .iter()
                .flat_map(|a| a.iter().zip(&eval[0]).map(|(x, m)| f64::from(x - m)))
                .collect();
            let std = (diffs.iter().map(|d| d * d).sum::<f64>() / diffs.len() as f64).sqrt();
            match &config.exploration {
                CoralExploration::Imagination { exploration_std } if *exploration_std == 0.0 => {
                    assert_eq!(std, 0.0, "no noise: collection acts with tanh(mean)");
                }
                CoralExploration::Imagination { exploration_std } => {
                    assert!(
                        (std - exploration_std).abs() < 0.03,
                        "noise std {std}, configured {exploration_std}"
                    );
                }
                CoralExploration::Sac => {
                    // tanh(μ + σ ε): the samples' (atanh(a) − μ) / σ are standard normal.
                    let (c, h, w) = policy.frame;
                    let obs = ObsTensors {
                        image: Some(
                            Tensor::from_slice(&frame)
                                .view([1, c, h, w])
                                .narrow(2, (h - 64) / 2, 64)
                                .narrow(3, (w - 64) / 2, 64),
                        ),
                        proprio: Some(Tensor::from_slice(&proprio).view([1, 2])),
                        state: None,
                    };
                    let embed = Tensor::cat(&policy.net.encoders.forward(&obs).unwrap(), -1);
                    let zero = policy.net.rssm.initial(1, Device::Cpu);
                    let (next, posterior) = policy.net.rssm.filter_step(
                        &zero,
                        &Tensor::zeros([1, 2], (Kind::Float, Device::Cpu)),
                        &embed,
                        &Tensor::ones([1], (Kind::Float, Device::Cpu)),
                        None,
                    );
                    let (mean, log_std) = policy
                        .net
                        .actor_distribution(&Tensor::cat(&[&next.deter, &posterior.mean], -1));
                    let (mean, std_dev) = (
                        Vec::<f32>::try_from(mean.view([-1])).unwrap(),
                        Vec::<f32>::try_from(log_std.exp().view([-1])).unwrap(),
                    );
                    let z: Vec<f64> = samples
                        .iter()
                        .flat_map(|a| {
                            a.iter().enumerate().map(|(i, &x)| {
                                (f64::from(x).atanh() - f64::from(mean[i])) / f64::from(std_dev[i])
                            })
                        })
                        .collect();
                    let z_mean = z.iter().sum::<f64>() / z.len() as f64;
                    let z_std = (z.iter().map(|v| (v - z_mean).powi(2)).sum::<f64>()
                        / z.len() as f64)
                        .sqrt();
                    assert!(
                        z_mean.abs() < 0.15 && (z_std - 1.0).abs() < 0.1,
                        "SAC noise: mean {z_mean}, std {z_std} (want 0, 1)"
                    );
                }
            }
        }
    }
}
