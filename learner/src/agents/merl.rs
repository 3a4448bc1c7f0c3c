//! MERL (`papers/merl.md`): DDPG with clipped double Q and n-step returns on a
//! multimodal latent, with random-shift augmentation, and every ablation of the paper as
//! a config switch, so that the same file is also the DrQ-v2 (image only) and
//! DDPG-state baselines (`learner/configs/`).
//!
//! Networks and who trains them (Algorithm 1):
//! - policy VarStore (what the actors load): encoders `f_ξ`, `g_ζ`; the actor fusion
//!   `h_ψactor` (or the shared fusion); the actor `π_θ`.
//! - critic VarStore: the critic fusion `h_ψcritic` (decoupled) and the twin Q MLPs.
//! - target VarStore: Polyak copies of the Q MLPs (and of the critic fusion when
//!   `target_includes_fusion`, DrQ-v2).
//!
//! The critic optimiser owns the encoders, the shared fusion (if any), and the critic
//! VarStore; the actor optimiser owns the actor fusion and the actor. The actor loss
//! sees detached encoder features, so only the critic's gradients reach the encoders.
//! The noisy actions of the TD target and the actor loss are clamped to [−1, 1] with a
//! straight-through gradient, as DrQ-v2's `TruncatedNormal` ([`noisy_action`]).
//!
//! Randomness: each update reseeds libtorch's generator from `(seed, update index)`, so
//! a resumed run draws the same augmentation shifts and noise as an uninterrupted one.

use mmrl_shared::nets::{
    self, FusionArchitecture, Latent, Modality, ObsDims, ObsTensors, PolicyNet, augment,
};
use tch::nn::VarStore;
use tch::{Device, Kind, Reduction, Tensor};

use crate::agent::{
    Agent, AgentError, Checkpoint, Metrics, Part, Progress, agent_state_accessors, update_seed,
};
use crate::config::MerlConfig;
use crate::core::critic::TwinQ;
use crate::core::optim::{Adam, polyak_update};
use crate::data::batch::TransitionBatch;
use crate::data::source::{Batch, Sampling};

/// The MERL agent.
#[derive(Debug)]
pub struct MerlAgent {
    config: MerlConfig,
    device: Device,
    /// Updates, env steps and the run seed (checkpointed).
    progress: Progress,
    policy_vs: VarStore,
    /// Encoders, actor fusion (or shared fusion), actor.
    pub policy: PolicyNet,
    critic_vs: VarStore,
    /// The critic fusion (decoupled) or None (shared / concatenation use the policy's).
    critic_latent: Option<Latent>,
    /// The twin Q.
    pub critic: TwinQ,
    target_vs: VarStore,
    target_latent: Option<Latent>,
    target: TwinQ,
    critic_opt: Adam,
    actor_opt: Adam,
}

/// `x` clamped to [−1, 1] in value, with the identity's gradient: `x − sg(x) + sg(clamp(x))`
/// (DrQ-v2's `TruncatedNormal._clamp`, `utils.py`). A plain clamp has zero gradient
/// wherever `x` is outside the bounds, which would cut the actor off from the critic for
/// every sample whose noise pushes the action past a bound.
pub fn clamp_straight_through(x: &Tensor) -> Tensor {
    let clamped = x.detach().clamp(-1.0, 1.0);
    x - x.detach() + clamped
}

/// The smoothed action of DDPG's target and actor loss (MERL §4.2, DrQ-v2's
/// `dist.sample(clip = stddev_clip)`): `μ + clip(N(0, σ²), −c, c)`, clamped to [−1, 1]
/// with a straight-through gradient ([`clamp_straight_through`]).
pub fn noisy_action(mean: &Tensor, std: f64, clip: f64) -> Tensor {
    let noise = (mean.randn_like() * std).clamp(-clip, clip);
    clamp_straight_through(&(mean + noise))
}

fn named(vs: &VarStore, keep: impl Fn(&str) -> bool) -> Vec<(String, Tensor)> {
    nets::sorted_variables(vs)
        .into_iter()
        .filter(|(name, _)| keep(name))
        .collect()
}

fn is_encoder(name: &str) -> bool {
    ["image_encoder.", "proprio_encoder.", "state_encoder."]
        .iter()
        .any(|p| name.starts_with(p))
}

impl MerlAgent {
    /// Builds the networks for `dims` on `device`, initialised from `seed`.
    pub fn new(
        config: &MerlConfig,
        dims: &ObsDims,
        device: Device,
        seed: u64,
    ) -> Result<Self, AgentError> {
        tch::manual_seed(update_seed(seed, u64::MAX) & 0x7fff_ffff);
        let network = &config.network;
        let policy_vs = VarStore::new(device);
        let policy = PolicyNet::new(&policy_vs.root(), network, dims)?;
        let feature_dims = policy.encoders.output_dims();
        let critic_vs = VarStore::new(device);
        let target_vs = VarStore::new(device);
        let decoupled = network.fusion.architecture == FusionArchitecture::Decoupled;
        let critic_latent = if decoupled {
            Some(Latent::new(
                &(critic_vs.root() / "critic_fusion"),
                &network.fusion,
                &feature_dims,
            )?)
        } else {
            None
        };
        let latent_dim = critic_latent
            .as_ref()
            .map_or(policy.latent.output_dim(), Latent::output_dim);
        let critic = TwinQ::new(&critic_vs.root(), &network.mlp, latent_dim, dims.action)?;
        let target_latent = if decoupled && config.ddpg.target_includes_fusion {
            Some(Latent::new(
                &(target_vs.root() / "critic_fusion"),
                &network.fusion,
                &feature_dims,
            )?)
        } else {
            None
        };
        let target = TwinQ::new(&target_vs.root(), &network.mlp, latent_dim, dims.action)?;
        let mut target_vs = target_vs;
        // The target store is the critic's or a subset of it (no fusion): copy by name.
        target_vs.copy(&critic_vs)?;
        let shared = network.fusion.architecture == FusionArchitecture::Shared;
        let mut critic_params = named(&policy_vs, |name| {
            is_encoder(name) || (shared && name.starts_with("fusion."))
        });
        critic_params.extend(nets::sorted_variables(&critic_vs));
        let actor_params = named(&policy_vs, |name| {
            name.starts_with("actor.") || name.starts_with("actor_fusion.")
        });
        let optim = &config.optim;
        let critic_opt = Adam::new(
            critic_params,
            optim.critic_lr,
            optim.beta1,
            optim.beta2,
            optim.eps,
        );
        let actor_opt = Adam::new(
            actor_params,
            optim.actor_lr,
            optim.beta1,
            optim.beta2,
            optim.eps,
        );
        Ok(MerlAgent {
            config: config.clone(),
            device,
            progress: Progress {
                seed,
                ..Progress::default()
            },
            policy_vs,
            policy,
            critic_vs,
            critic_latent,
            critic,
            target_vs,
            target_latent,
            target,
            critic_opt,
            actor_opt,
        })
    }

    /// The critic VarStore (critic fusion and twin Q).
    pub fn critic_vs(&self) -> &VarStore {
        &self.critic_vs
    }

    /// The target VarStore.
    pub fn target_vs(&self) -> &VarStore {
        &self.target_vs
    }

    /// Names of the parameters each optimiser updates: (critic, actor).
    pub fn optimiser_params(&self) -> (Vec<String>, Vec<String>) {
        let names = |opt: &Adam| opt.params().iter().map(|(n, _)| n.clone()).collect();
        (names(&self.critic_opt), names(&self.actor_opt))
    }

    fn critic_latent(&self, features: &[Tensor]) -> Tensor {
        match &self.critic_latent {
            Some(latent) => latent.forward(features),
            None => self.policy.latent.forward(features),
        }
    }

    fn target_latent(&self, features: &[Tensor]) -> Tensor {
        match &self.target_latent {
            Some(latent) => latent.forward(features),
            None => self.critic_latent(features),
        }
    }

    fn std(&self) -> f64 {
        self.config
            .ddpg
            .std_schedule
            .std_at(self.progress.env_steps)
    }

    /// `μ + clip(N(0, σ²), −c, c)` clamped to [−1, 1] with a straight-through gradient
    /// ([`noisy_action`]).
    fn noisy(&self, mean: &Tensor) -> Tensor {
        noisy_action(mean, self.std(), self.config.ddpg.std_clip)
    }

    fn augmented(&self, obs: &ObsTensors) -> ObsTensors {
        let pad = self.config.augmentation.pad;
        obs.with_image(
            obs.image
                .as_ref()
                .map(|image| augment::random_shift(image, pad)),
        )
    }

    /// The n-step TD target `y = R + D · min(Q̄1, Q̄2)(r̄_{t+n}, a_{t+n})`, with
    /// `a_{t+n} = π(r^a_{t+n}) + clipped noise`, on encoded next features.
    pub fn td_target(
        &self,
        next_features: &[Tensor],
        reward: &Tensor,
        discount: &Tensor,
    ) -> Tensor {
        tch::no_grad(|| {
            let next_action = self.noisy(&self.policy.actor_mean(next_features));
            let (q1, q2) = self
                .target
                .forward(&self.target_latent(next_features), &next_action);
            reward + discount * q1.minimum(&q2)
        })
    }

    /// Critic step; returns (loss, Q1 mean, Q2 mean, target mean, grad norm) and the
    /// encoded (augmented) features of `o_t` for the actor step.
    fn update_critic(
        &mut self,
        batch: &TransitionBatch,
    ) -> Result<([f64; 5], Vec<Tensor>), AgentError> {
        let obs = self.augmented(&batch.obs);
        let next_obs = self.augmented(&batch.next_obs);
        let features = self.policy.encoders.forward(&obs)?;
        let next_features = tch::no_grad(|| self.policy.encoders.forward(&next_obs))?;
        let target = self.td_target(&next_features, &batch.reward, &batch.discount);
        let (q1, q2) = self
            .critic
            .forward(&self.critic_latent(&features), &batch.action);
        let loss = q1.mse_loss(&target, Reduction::Mean) + q2.mse_loss(&target, Reduction::Mean);
        self.critic_opt.zero_grad();
        loss.backward();
        let grad_norm = self.critic_opt.grad_norm();
        self.critic_opt.step();
        let scalars = [
            loss.double_value(&[]),
            q1.mean(Kind::Float).double_value(&[]),
            q2.mean(Kind::Float).double_value(&[]),
            target.mean(Kind::Float).double_value(&[]),
            grad_norm,
        ];
        Ok((scalars, features.iter().map(Tensor::detach).collect()))
    }

    /// Actor step on detached features: `−min(Q1, Q2)(r^c_t, π(r^a_t) + noise)`.
    fn update_actor(&mut self, features: &[Tensor]) -> [f64; 2] {
        let action = self.noisy(&self.policy.actor_mean(features));
        let latent = tch::no_grad(|| self.critic_latent(features));
        let (q1, q2) = self.critic.forward(&latent, &action);
        let loss = -q1.minimum(&q2).mean(Kind::Float);
        self.actor_opt.zero_grad();
        loss.backward();
        let grad_norm = self.actor_opt.grad_norm();
        self.actor_opt.step();
        [loss.double_value(&[]), grad_norm]
    }

    fn check_batch(&self, batch: &TransitionBatch) -> Result<(), AgentError> {
        for modality in &self.config.network.modalities {
            let (first, next, name) = match modality {
                Modality::Image => (&batch.obs.image, &batch.next_obs.image, "obs"),
                Modality::Proprio => (&batch.obs.proprio, &batch.next_obs.proprio, "proprio"),
                Modality::State => (&batch.obs.state, &batch.next_obs.state, "state"),
            };
            if first.is_none() || next.is_none() {
                return Err(AgentError::BatchMissing(name));
            }
        }
        Ok(())
    }
}

impl MerlAgent {
    /// One DDPG update (critic, target, actor) on a batch of n-step transitions.
    pub fn update_transitions(&mut self, batch: &TransitionBatch) -> Result<Metrics, AgentError> {
        self.check_batch(batch)?;
        tch::manual_seed(update_seed(self.progress.seed, self.progress.updates));
        let batch = batch.to_device(self.device);
        let ([critic_loss, q1, q2, target_q, critic_grad], features) =
            self.update_critic(&batch)?;
        polyak_update(&self.target_vs, &self.critic_vs, self.config.ddpg.tau);
        let [actor_loss, actor_grad] = self.update_actor(&features);
        self.progress.updates += 1;
        Ok(vec![
            ("losses/critic_loss", critic_loss),
            ("losses/actor_loss", actor_loss),
            ("train/q1_mean", q1),
            ("train/q2_mean", q2),
            ("train/target_q_mean", target_q),
            ("train/critic_grad_norm", critic_grad),
            ("train/actor_grad_norm", actor_grad),
            (
                "train/reward_mean",
                batch.reward.mean(Kind::Float).double_value(&[]),
            ),
            ("train/exploration_std", self.std()),
        ])
    }
}

impl Agent for MerlAgent {
    fn sampling(&self) -> Sampling {
        self.config.sampling()
    }

    fn update(&mut self, batch: &Batch) -> Result<Metrics, AgentError> {
        self.update_transitions(batch.transitions()?)
    }

    agent_state_accessors!();

    fn act(&self, obs: &ObsTensors) -> Result<Tensor, AgentError> {
        let obs = obs.with_image(obs.image.as_ref().map(|t| t.to_device(self.device)));
        let obs = ObsTensors {
            proprio: obs.proprio.as_ref().map(|t| t.to_device(self.device)),
            state: obs.state.as_ref().map(|t| t.to_device(self.device)),
            image: obs.image,
        };
        Ok(self.policy.act(&obs)?)
    }

    fn checkpoint(&self) -> Checkpoint<'_> {
        Checkpoint {
            agent: "merl",
            parts: vec![
                Part::Vars("policy/", &self.policy_vs),
                Part::Vars("critic/", &self.critic_vs),
                Part::Vars("target/", &self.target_vs),
                Part::Optimiser("critic", "critic_opt/", &self.critic_opt),
                Part::Optimiser("actor", "actor_opt/", &self.actor_opt),
            ],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::test_support::{changed, snapshot};
    use crate::data::synthetic::random_batch;
    use mmrl_shared::nets::{StdSchedule, VectorEncoderKind};

    fn dims() -> ObsDims {
        ObsDims {
            image: Some((6, 20, 20)),
            proprio: 5,
            state: 4,
            action: 3,
        }
    }

    fn small() -> MerlConfig {
        let mut config = MerlConfig::default();
        config.network.mlp.hidden_dim = 32;
        config.network.mlp.layers = 3;
        config.network.fusion.latent_dim = 16;
        config.augmentation.pad = 2;
        config.optim.critic_lr = 1e-3;
        config.optim.actor_lr = 1e-3;
        config
    }

    fn agent(config: &MerlConfig, seed: u64) -> MerlAgent {
        tch::set_num_threads(1);
        MerlAgent::new(config, &dims(), Device::Cpu, seed).unwrap()
    }

    fn batch(config: &MerlConfig, size: i64) -> TransitionBatch {
        random_batch(&dims(), size, &config.network.modalities)
    }

    fn param_count(vs: &VarStore) -> i64 {
        nets::parameter_count(vs) as i64
    }

    #[test]
    fn gradients_reach_only_their_owners() {
        let config = small();
        let mut agent = agent(&config, 1);
        let batch = batch(&config, 8);
        let (policy0, critic0) = (snapshot(&agent.policy_vs), snapshot(&agent.critic_vs));
        tch::manual_seed(5);
        let (_, features) = agent.update_critic(&batch).unwrap();
        let policy_changed = changed(&policy0, &agent.policy_vs);
        assert!(
            policy_changed
                .iter()
                .any(|n| n.starts_with("image_encoder.")),
            "{policy_changed:?}"
        );
        assert!(
            policy_changed
                .iter()
                .any(|n| n.starts_with("proprio_encoder."))
                || config.network.vector_encoder.kind == VectorEncoderKind::Identity
        );
        assert!(
            policy_changed
                .iter()
                .all(|n| !n.starts_with("actor.") && !n.starts_with("actor_fusion.")),
            "critic step changed {policy_changed:?}"
        );
        assert_eq!(
            changed(&critic0, &agent.critic_vs).len(),
            agent.critic_vs.variables().len(),
            "every critic weight moves"
        );

        let (policy1, critic1) = (snapshot(&agent.policy_vs), snapshot(&agent.critic_vs));
        agent.update_actor(&features);
        let policy_changed = changed(&policy1, &agent.policy_vs);
        assert!(policy_changed.iter().any(|n| n.starts_with("actor.")));
        assert!(
            policy_changed
                .iter()
                .any(|n| n.starts_with("actor_fusion."))
        );
        assert!(
            policy_changed.iter().all(|n| !is_encoder(n)),
            "actor step changed encoders: {policy_changed:?}"
        );
        assert!(
            changed(&critic1, &agent.critic_vs).is_empty(),
            "actor step changed the critic"
        );
    }

    #[test]
    fn shared_fusion_is_trained_by_the_critic_only() {
        let mut config = small();
        config.network.fusion.architecture = FusionArchitecture::Shared;
        let mut agent = agent(&config, 2);
        let (critic_names, actor_names) = agent.optimiser_params();
        assert!(critic_names.iter().any(|n| n.starts_with("fusion.")));
        assert!(
            actor_names.iter().all(|n| n.starts_with("actor.")),
            "{actor_names:?}"
        );
        let (_, features) = agent.update_critic(&batch(&config, 8)).unwrap();
        let before = snapshot(&agent.policy_vs);
        agent.update_actor(&features);
        assert!(
            changed(&before, &agent.policy_vs)
                .iter()
                .all(|n| n.starts_with("actor."))
        );
    }

    #[test]
    fn target_moves_by_exactly_tau() {
        let config = small();
        let mut agent = agent(&config, 3);
        // Make target and critic differ first.
        for _ in 0..2 {
            agent.update_transitions(&batch(&config, 8)).unwrap();
        }
        let target0 = snapshot(&agent.target_vs);
        agent.update_transitions(&batch(&config, 8)).unwrap();
        let critic = agent.critic_vs.variables();
        for (name, after) in agent.target_vs.variables() {
            let expected =
                &target0[&name] * (1.0 - config.ddpg.tau) + &critic[&name] * config.ddpg.tau;
            let err = (&after - expected).abs().max().double_value(&[]);
            assert!(err < 1e-6, "{name}: off by {err}");
            assert!(!after.equal(&target0[&name]), "{name} did not move");
        }
        assert!(
            !agent
                .target_vs
                .variables()
                .keys()
                .any(|n| n.starts_with("critic_fusion")),
            "MERL: no target fusion"
        );
    }

    #[test]
    fn n_step_target_on_a_hand_made_batch() {
        let mut config = small();
        config.ddpg.std_schedule = StdSchedule::Fixed { std: 0.0 };
        let agent = agent(&config, 4);
        // Target Q1 ≡ 2, Q2 ≡ 3: zero output weights, constant biases.
        tch::no_grad(|| {
            for (name, mut var) in agent.target_vs.variables() {
                match name.as_str() {
                    "q1.out.weight" | "q2.out.weight" => {
                        let _ = var.zero_();
                    }
                    "q1.out.bias" => {
                        let _ = var.fill_(2.0);
                    }
                    "q2.out.bias" => {
                        let _ = var.fill_(3.0);
                    }
                    _ => {}
                }
            }
        });
        let b = batch(&config, 3);
        let next_features = agent.policy.encoders.forward(&b.next_obs).unwrap();
        let reward = Tensor::from_slice(&[1.0f32, 0.5, 0.0]);
        let gamma3 = 0.99f32.powi(3);
        let discount = Tensor::from_slice(&[gamma3, 0.0, 0.5]);
        let y: Vec<f32> =
            Vec::try_from(&agent.td_target(&next_features, &reward, &discount)).unwrap();
        let expected = [1.0 + gamma3 * 2.0, 0.5, 1.0];
        for (got, want) in y.iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{y:?} vs {expected:?}");
        }
    }

    #[test]
    fn config_switches_build_the_ablation_networks() {
        let base = small();
        let names = |vs: &VarStore| vs.variables().into_keys().collect::<Vec<_>>();
        // decoupled: actor and critic fusion
        let a = agent(&base, 1);
        assert!(
            names(&a.policy_vs)
                .iter()
                .any(|n| n.starts_with("actor_fusion."))
        );
        assert!(
            names(&a.critic_vs)
                .iter()
                .any(|n| n.starts_with("critic_fusion."))
        );
        // shared: one fusion in the policy, none in the critic
        let mut shared = base.clone();
        shared.network.fusion.architecture = FusionArchitecture::Shared;
        let s = agent(&shared, 1);
        assert!(names(&s.policy_vs).iter().any(|n| n.starts_with("fusion.")));
        assert!(!names(&s.critic_vs).iter().any(|n| n.contains("fusion")));
        let critic_fusion = a
            .critic_vs
            .variables()
            .iter()
            .filter(|(n, _)| n.starts_with("critic_fusion."))
            .map(|(_, t)| t.numel() as i64)
            .sum::<i64>();
        assert!(critic_fusion > 0);
        assert_eq!(
            param_count(&s.policy_vs),
            param_count(&a.policy_vs),
            "same fusion, other name"
        );
        assert_eq!(
            param_count(&s.critic_vs),
            param_count(&a.critic_vs) - critic_fusion
        );
        // d ∈ {64, 128, 256}: per-modality widths d/2, Q input d + A
        for d in [64i64, 128, 256] {
            let mut config = base.clone();
            config.network.fusion.latent_dim = d;
            let agent = agent(&config, 1);
            let policy = agent.policy_vs.variables();
            assert_eq!(
                policy["actor_fusion.m0.linear.weight"].size(),
                vec![d / 2, 288]
            );
            assert_eq!(
                policy["actor_fusion.m1.linear.weight"].size(),
                vec![d / 2, 5]
            );
            assert_eq!(policy["actor.fc0.weight"].size(), vec![32, d]);
            assert_eq!(
                agent.critic_vs.variables()["q1.fc0.weight"].size(),
                vec![32, d + 3]
            );
        }
        // LayerNorm off in fusion and in the MLPs
        let mut no_norm = base.clone();
        no_norm.network.fusion.layer_norm = false;
        no_norm.network.mlp.layer_norm = false;
        let n = agent(&no_norm, 1);
        assert!(
            !names(&n.policy_vs)
                .iter()
                .chain(&names(&n.critic_vs))
                .any(|name| name.contains("norm"))
        );
        // MLP proprio encoder: two Linears of 256
        let mut mlp = base.clone();
        mlp.network.vector_encoder.kind = VectorEncoderKind::Mlp;
        let m = agent(&mlp, 1);
        let policy = m.policy_vs.variables();
        assert_eq!(policy["proprio_encoder.fc0.weight"].size(), vec![256, 5]);
        assert_eq!(policy["proprio_encoder.fc1.weight"].size(), vec![256, 256]);
        assert_eq!(policy["actor_fusion.m1.linear.weight"].size(), vec![8, 256]);
        // modality sets: state-based DDPG has no image encoder and no fusion
        let mut state = base.clone();
        state.network.modalities = vec![Modality::Proprio, Modality::State];
        state.network.fusion.architecture = FusionArchitecture::None;
        let st = agent(&state, 1);
        assert!(names(&st.policy_vs).iter().all(|n| n.starts_with("actor.")));
        assert_eq!(
            st.policy_vs.variables()["actor.fc0.weight"].size(),
            vec![32, 5 + 4]
        );
        let mut image_only = base.clone();
        image_only.network.modalities = vec![Modality::Image];
        let io = agent(&image_only, 1);
        assert_eq!(
            io.policy_vs.variables()["actor_fusion.m0.linear.weight"].size(),
            vec![16, 288]
        );
        assert!(
            !names(&io.policy_vs)
                .iter()
                .any(|n| n.starts_with("proprio"))
        );
        // DrQ-v2's target keeps a fusion copy
        let mut drq = image_only.clone();
        drq.ddpg.target_includes_fusion = true;
        let dq = agent(&drq, 1);
        assert_eq!(param_count(&dq.target_vs), param_count(&dq.critic_vs));
    }

    #[test]
    fn the_paper_network_has_the_paper_size() {
        tch::set_num_threads(1);
        let dims = ObsDims {
            image: Some((9, 84, 84)),
            proprio: 27,
            state: 0,
            action: 9,
        };
        let agent = MerlAgent::new(&MerlConfig::default(), &dims, Device::Cpu, 1).unwrap();
        let encoder = (9 * 32 * 9 + 32) + 3 * (32 * 32 * 9 + 32);
        let fusion = (39200 * 64 + 64 + 128) + (27 * 64 + 64 + 128);
        let mlp = |input: i64, output: i64| {
            (input * 1024 + 1024 + 2048) + 4 * (1024 * 1024 + 1024 + 2048) + 1024 * output + output
        };
        assert_eq!(
            param_count(&agent.policy_vs),
            encoder + fusion + mlp(128, 9)
        );
        assert_eq!(param_count(&agent.critic_vs), fusion + 2 * mlp(128 + 9, 1));
        assert_eq!(param_count(&agent.target_vs), 2 * mlp(128 + 9, 1));
    }

    #[test]
    fn resume_equals_uninterrupted() {
        let config = small();
        let batches: Vec<TransitionBatch> = (0..6)
            .map(|i| {
                tch::manual_seed(100 + i);
                batch(&config, 8)
            })
            .collect();
        let mut straight = agent(&config, 9);
        for b in &batches {
            straight.update_transitions(b).unwrap();
        }
        let mut first = agent(&config, 9);
        for b in &batches[..3] {
            first.update_transitions(b).unwrap();
        }
        let dir = std::env::temp_dir().join(format!("mmrl-merl-resume-{}", std::process::id()));
        first.save(&dir).unwrap();
        drop(first);
        let mut resumed = agent(&config, 77);
        resumed.load(&dir).unwrap();
        assert_eq!(resumed.updates(), 3);
        for b in &batches[3..] {
            resumed.update_transitions(b).unwrap();
        }
        let all = |a: &MerlAgent| {
            a.tensors()
                .into_iter()
                .map(|(n, t)| (n, t.detach().copy()))
                .collect::<Vec<_>>()
        };
        let (want, got) = (all(&straight), all(&resumed));
        assert_eq!(want.len(), got.len());
        for ((name, w), (name2, g)) in want.iter().zip(&got) {
            assert_eq!(name, name2);
            assert!(w.equal(g), "{name} differs after resume");
        }
        assert_eq!(straight.critic_opt.steps(), resumed.critic_opt.steps());
        // A checkpoint of another network is refused.
        let mut other_config = config.clone();
        other_config.network.fusion.latent_dim = 32;
        let mut other = agent(&other_config, 1);
        assert!(matches!(
            other.load(&dir),
            Err(AgentError::Checkpoint { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_modalities_and_scheduled_std() {
        let mut config = small();
        config.ddpg.std_schedule = StdSchedule::Linear {
            initial: 1.0,
            final_std: 0.1,
            duration: 100,
        };
        let mut agent = agent(&config, 1);
        let mut b = batch(&config, 4);
        b.next_obs.proprio = None;
        assert!(matches!(
            agent.update_transitions(&b),
            Err(AgentError::BatchMissing("proprio"))
        ));
        let metrics = agent.update_transitions(&batch(&config, 4)).unwrap();
        assert_eq!(
            metrics
                .iter()
                .find(|(k, _)| *k == "train/exploration_std")
                .unwrap()
                .1,
            1.0
        );
        agent.set_env_steps(100);
        let metrics = agent.update_transitions(&batch(&config, 4)).unwrap();
        assert!(
            (metrics
                .iter()
                .find(|(k, _)| *k == "train/exploration_std")
                .unwrap()
                .1
                - 0.1)
                .abs()
                < 1e-12
        );
        assert!(metrics.iter().all(|(_, v)| v.is_finite()));
    }

    #[test]
    fn the_bound_clamp_passes_the_actor_gradient_through() {
        tch::manual_seed(21);
        // A mean at 0.99 and noise that is almost surely ±c: every sample with +c lands at
        // 1.29 and is clamped to 1. DrQ-v2's straight-through clamp keeps dy/dμ = 1 there;
        // a plain clamp gives 0 and the actor learns nothing from those samples.
        let mean = Tensor::full([64, 3], 0.99, (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let action = noisy_action(&mean, 1e3, 0.3);
        let values: Vec<f32> = Vec::try_from(&action.detach().flatten(0, -1)).unwrap();
        assert!(
            values.iter().all(|v| (-1.0..=1.0).contains(v)),
            "values stay in [-1, 1]"
        );
        let clamped = values.iter().filter(|&&v| v == 1.0).count();
        assert!(clamped > 20, "noise pushed {clamped} of 192 past 1");
        action.sum(Kind::Float).backward();
        let grad: Vec<f32> = Vec::try_from(&mean.grad().flatten(0, -1)).unwrap();
        assert!(
            grad.iter().all(|&g| (g - 1.0).abs() < 1e-6),
            "straight-through gradient: {grad:?}"
        );

        // Through the agent: an actor whose mean sits at 0.99 on every dimension still gets
        // a gradient from the samples pushed past 1 (the actor loss's own noise is random,
        // so the check is on dQ/dμ of the clamped samples alone).
        let agent = agent(&small(), 5);
        let features = agent
            .policy
            .encoders
            .forward(&batch(&small(), 8).obs)
            .unwrap();
        let features: Vec<Tensor> = features.iter().map(Tensor::detach).collect();
        let latent = tch::no_grad(|| agent.critic_latent(&features));
        let mean = Tensor::full([8, 3], 0.99, (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let past = clamp_straight_through(&(&mean + 0.3));
        let (q1, q2) = agent.critic.forward(&latent, &past);
        q1.minimum(&q2).sum(Kind::Float).backward();
        let norm = mean.grad().abs().sum(Kind::Float).double_value(&[]);
        assert!(
            norm > 0.0,
            "no gradient reaches an action pushed past the bound"
        );
    }

    #[test]
    fn the_drqv2_preset_has_drqv2s_modules() {
        // drqv2.py: Encoder (4 convs) → Actor.trunk / Critic.trunk (Linear → LayerNorm →
        // tanh, 50) → policy / Q1, Q2 (Linear 1024, ReLU, Linear 1024, ReLU, Linear), and a
        // critic_target that copies the whole critic, trunk included.
        tch::set_num_threads(1);
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/drqv2.toml");
        let crate::config::AgentConfig::Merl(config) =
            crate::config::LearnerConfig::from_file(&path)
                .unwrap()
                .agent
        else {
            panic!("drqv2.toml is not merl")
        };
        let dims = ObsDims {
            image: Some((9, 84, 84)),
            proprio: 0,
            state: 0,
            action: 6,
        };
        let agent = MerlAgent::new(&config, &dims, Device::Cpu, 1).unwrap();
        let encoder = (9 * 32 * 9 + 32) + 3 * (32 * 32 * 9 + 32);
        let trunk = 39200 * 50 + 50 + 2 * 50;
        let mlp = |input: i64, output: i64| {
            (input * 1024 + 1024) + (1024 * 1024 + 1024) + (1024 * output + output)
        };
        assert_eq!(param_count(&agent.policy_vs), encoder + trunk + mlp(50, 6));
        assert_eq!(param_count(&agent.critic_vs), trunk + 2 * mlp(50 + 6, 1));
        let names = |vs: &VarStore| {
            let mut names: Vec<String> = vs.variables().into_keys().collect();
            names.sort();
            names
        };
        assert_eq!(
            names(&agent.target_vs),
            names(&agent.critic_vs),
            "the target is the whole critic"
        );
        assert!(
            names(&agent.critic_vs)
                .iter()
                .any(|n| n == "critic_fusion.m0.norm.weight"),
            "critic trunk with LayerNorm"
        );
        assert!(
            names(&agent.policy_vs)
                .iter()
                .any(|n| n == "actor_fusion.m0.norm.weight"),
            "actor trunk with LayerNorm"
        );
        assert!(
            !names(&agent.policy_vs)
                .iter()
                .any(|n| n.starts_with("actor.norm")),
            "no LayerNorm in the MLPs"
        );
        // The actor's trunk is trained by the actor, the critic's by the critic, the encoder by the critic only.
        let (critic_params, actor_params) = agent.optimiser_params();
        assert!(
            critic_params
                .iter()
                .any(|n| n.starts_with("image_encoder."))
                && critic_params
                    .iter()
                    .any(|n| n.starts_with("critic_fusion."))
        );
        assert!(
            actor_params
                .iter()
                .all(|n| n.starts_with("actor.") || n.starts_with("actor_fusion.")),
            "{actor_params:?}"
        );
    }
}
