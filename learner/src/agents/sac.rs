//! SAC-state (Haarnoja et al. 2018b), the MERL paper's "SAC State" baseline: twin Q with
//! Polyak targets, a tanh-squashed diagonal Gaussian actor, and a learned temperature α
//! with target entropy `target_entropy_per_dim × |A|`, on the concatenated proprio and
//! privileged state (no images, no fusion). The same agent on proprio alone with CoRAL's
//! Table 3 heads (3 × 1024, ELU actor, tanh critics, α₀ 0.1, gradient clips 10 / 100) is
//! CoRAL's ProprioSAC (`learner/configs/proprio-sac.toml`): the actor's and the critics'
//! activations are `mlp.activation` and `critic_mlp.activation` (ReLU by default).
//!
//! The actor is a [`PolicyNet`] with `2|A|` outputs, so the actors load it like any other
//! policy: after the net's tanh, the first `|A|` outputs are the deterministic action
//! `tanh(μ)` and the last `|A|` are `tanh(raw log σ)`, which map to
//! `log σ = lo + (hi − lo)(x + 1)/2` (CleanRL / SAC+AE bounds).
//!
//! Randomness is reseeded per update from `(seed, update index)`, as in [`crate::agents::merl`].

use mmrl_shared::nets::{self, Modality, NetError, ObsDims, ObsTensors, PolicyNet};
use tch::nn::VarStore;
use tch::{Device, Tensor};

use crate::agent::{
    Agent, AgentError, Checkpoint, Metrics, Part, Progress, agent_state_accessors, update_seed,
};
use crate::config::SacConfig;
use crate::core::critic::TwinQ;
use crate::core::sac_core::{SacBatch, SacCore, SacSettings, tanh_gaussian};
use crate::data::batch::TransitionBatch;
use crate::data::source::{Batch, Sampling};

/// The SAC agent.
#[derive(Debug)]
pub struct SacAgent {
    config: SacConfig,
    action_dim: i64,
    device: Device,
    /// Updates, env steps and the run seed (checkpointed).
    progress: Progress,
    policy_vs: VarStore,
    policy: PolicyNet,
    /// Critics, targets, α and the optimisers.
    pub sac: SacCore,
}

impl SacAgent {
    /// Builds the agent for `dims` on `device`, initialised from `seed`.
    pub fn new(
        config: &SacConfig,
        dims: &ObsDims,
        device: Device,
        seed: u64,
    ) -> Result<Self, AgentError> {
        if config.modalities.contains(&Modality::Image) {
            return Err(AgentError::Net(nets::NetError::BadConfig(
                "sac_state takes no image modality",
            )));
        }
        tch::manual_seed(update_seed(seed, u64::MAX) & 0x7fff_ffff);
        let network = config.policy_network();
        let policy_vs = VarStore::new(device);
        let policy = PolicyNet::new(
            &policy_vs.root(),
            &network,
            &ObsDims {
                action: 2 * dims.action,
                ..*dims
            },
        )?;
        let latent_dim = policy.latent.output_dim();
        let critic_mlp = config.effective_critic_mlp();
        let settings = SacSettings {
            critic_lr: config.lr,
            actor_lr: config.lr,
            alpha_lr: config.lr,
            initial_temperature: config.initial_temperature,
            target_entropy_per_dim: config.target_entropy_per_dim,
            tau: config.tau,
            critic_grad_clip: config.critic_grad_clip,
            actor_grad_clip: config.actor_grad_clip,
        };
        let sac = SacCore::new(
            settings,
            dims.action,
            nets::sorted_variables(&policy_vs),
            device,
            |vs| TwinQ::new(&vs.root(), critic_mlp, latent_dim, dims.action),
        )?;
        Ok(SacAgent {
            config: config.clone(),
            action_dim: dims.action,
            device,
            progress: Progress {
                seed,
                ..Progress::default()
            },
            policy_vs,
            policy,
            sac,
        })
    }

    /// Current temperature α.
    pub fn alpha(&self) -> f64 {
        self.sac.alpha()
    }

    /// The critic VarStore.
    pub fn critic_vs(&self) -> &VarStore {
        self.sac.critic_vs()
    }
}

/// A reparameterised sample `(a, log π(a|s))` of `policy` on a latent: the actor's first
/// `|A|` outputs are μ, the last `|A|` map to log σ within `(lo, hi)`.
fn sample_policy(
    policy: &PolicyNet,
    action_dim: i64,
    (lo, hi): (f64, f64),
    latent: &Tensor,
) -> (Tensor, Tensor) {
    let out = policy.actor.forward(latent);
    let mean = out.narrow(1, 0, action_dim);
    let log_std = (out.narrow(1, action_dim, action_dim).tanh() + 1.0) * (0.5 * (hi - lo)) + lo;
    tanh_gaussian(&mean, &log_std)
}

impl SacAgent {
    /// One SAC update on a batch of n-step transitions.
    pub fn update_transitions(&mut self, batch: &TransitionBatch) -> Result<Metrics, AgentError> {
        tch::manual_seed(update_seed(self.progress.seed, self.progress.updates));
        let batch = batch.to_device(self.device);
        let encode = |obs| -> Result<Tensor, NetError> {
            Ok(self
                .policy
                .latent
                .forward(&self.policy.encoders.forward(obs)?))
        };
        let latent = encode(&batch.obs)?;
        let next_latent = encode(&batch.next_obs)?;
        let sac_batch = SacBatch {
            features: &latent,
            next_features: &next_latent,
            proprio: None,
            next_proprio: None,
            action: &batch.action,
            reward: &batch.reward,
            discount: &batch.discount,
        };
        let policy = &self.policy;
        let (action_dim, log_std_bounds) = (self.action_dim, self.config.log_std_bounds);
        let sample = |latent: &Tensor, _: Option<&Tensor>| {
            Ok(sample_policy(policy, action_dim, log_std_bounds, latent))
        };
        let stats = self.sac.update(&sac_batch, sample)?;
        self.progress.updates += 1;
        Ok(stats.metrics())
    }
}

impl Agent for SacAgent {
    fn sampling(&self) -> Sampling {
        self.config.sampling()
    }

    fn update(&mut self, batch: &Batch) -> Result<Metrics, AgentError> {
        self.update_transitions(batch.transitions()?)
    }

    agent_state_accessors!();

    fn act(&self, obs: &ObsTensors) -> Result<Tensor, AgentError> {
        let obs = ObsTensors {
            image: None,
            proprio: obs.proprio.as_ref().map(|t| t.to_device(self.device)),
            state: obs.state.as_ref().map(|t| t.to_device(self.device)),
        };
        Ok(self.policy.act(&obs)?.narrow(1, 0, self.action_dim))
    }

    fn checkpoint(&self) -> Checkpoint<'_> {
        let mut parts = vec![Part::Vars("policy/", &self.policy_vs)];
        parts.extend(self.sac.parts());
        Checkpoint {
            agent: "sac_state",
            parts,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::test_support::snapshot;
    use crate::core::optim::Adam;
    use crate::data::synthetic::random_batch;
    use mmrl_shared::nets::MlpConfig;
    use tch::Kind;

    fn dims() -> ObsDims {
        ObsDims {
            image: None,
            proprio: 2,
            state: 3,
            action: 2,
        }
    }

    fn small() -> SacConfig {
        let mut config = SacConfig::default();
        config.mlp.hidden_dim = 64;
        config.lr = 1e-3;
        config.batch_size = 64;
        config
    }

    #[test]
    fn shapes_targets_and_temperature() {
        tch::set_num_threads(1);
        let config = small();
        let mut agent = SacAgent::new(&config, &dims(), Device::Cpu, 1).unwrap();
        let policy = agent.policy_vs.variables();
        assert_eq!(policy["actor.fc0.weight"].size(), vec![64, 5]);
        assert_eq!(
            policy["actor.out.weight"].size(),
            vec![4, 64],
            "mean and log σ"
        );
        assert_eq!(
            agent.sac.critic_vs().variables()["q1.fc0.weight"].size(),
            vec![64, 5 + 2]
        );
        assert!((agent.alpha() - 1.0).abs() < 1e-6);
        let batch = random_batch(&dims(), 16, &config.modalities);
        agent.update_transitions(&batch).unwrap();
        let target0 = snapshot(agent.sac.target_vs());
        let metrics = agent.update_transitions(&batch).unwrap();
        let critic = agent.sac.critic_vs().variables();
        for (name, after) in agent.sac.target_vs().variables() {
            let expected = &target0[&name] * (1.0 - config.tau) + &critic[&name] * config.tau;
            assert!(
                (&after - expected).abs().max().double_value(&[]) < 1e-6,
                "{name}"
            );
        }
        // Entropy of a near-uniform tanh-Gaussian is far above −|A|, so α must fall.
        assert!(agent.alpha() < 1.0, "alpha {}", agent.alpha());
        assert!(metrics.iter().all(|(_, v)| v.is_finite()), "{metrics:?}");
        let action = agent.act(&batch.obs).unwrap();
        assert_eq!(action.size(), vec![16, 2]);
        assert!(
            SacAgent::new(
                &SacConfig {
                    modalities: vec![Modality::Image],
                    ..config
                },
                &dims(),
                Device::Cpu,
                1
            )
            .is_err()
        );
    }

    #[test]
    fn resume_equals_uninterrupted() {
        tch::set_num_threads(1);
        let config = small();
        let batches: Vec<TransitionBatch> = (0..4)
            .map(|i| {
                tch::manual_seed(50 + i);
                random_batch(&dims(), 16, &config.modalities)
            })
            .collect();
        let mut straight = SacAgent::new(&config, &dims(), Device::Cpu, 4).unwrap();
        batches
            .iter()
            .for_each(|b| drop(straight.update_transitions(b).unwrap()));
        let mut first = SacAgent::new(&config, &dims(), Device::Cpu, 4).unwrap();
        batches[..2]
            .iter()
            .for_each(|b| drop(first.update_transitions(b).unwrap()));
        let dir = std::env::temp_dir().join(format!("mmrl-sac-resume-{}", std::process::id()));
        first.save(&dir).unwrap();
        let mut resumed = SacAgent::new(&config, &dims(), Device::Cpu, 5).unwrap();
        resumed.load(&dir).unwrap();
        batches[2..]
            .iter()
            .for_each(|b| drop(resumed.update_transitions(b).unwrap()));
        for ((name, a), (_, b)) in straight.tensors().iter().zip(&resumed.tensors()) {
            assert!(a.equal(b), "{name} differs");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn learns_a_state_bandit() {
        // reward = exp(−‖a − s‖² / 0.08) for state s ∈ [−0.5, 0.5]²: the best action copies
        // the state; random actions earn ≈ 0.06.
        tch::set_num_threads(1);
        let config = small();
        let mut agent = SacAgent::new(&config, &dims(), Device::Cpu, 2).unwrap();
        let reward = |state: &Tensor, action: &Tensor| {
            ((action - state.narrow(1, 0, 2)).square().sum_dim_intlist(
                [1i64].as_slice(),
                false,
                Kind::Float,
            ) / -0.08)
                .exp()
        };
        let options = (Kind::Float, Device::Cpu);
        for step in 0..2000 {
            tch::manual_seed(7000 + step);
            let state = Tensor::rand([64, 3], options) - 0.5;
            let action = Tensor::rand([64, 2], options) * 2.0 - 1.0;
            let obs = ObsTensors {
                image: None,
                proprio: Some(Tensor::zeros([64, 2], options)),
                state: Some(state.shallow_clone()),
            };
            let batch = TransitionBatch {
                next_obs: obs.with_image(None),
                reward: reward(&state, &action),
                obs,
                action,
                discount: Tensor::zeros([64], options),
            };
            agent.update_transitions(&batch).unwrap();
        }
        tch::manual_seed(1);
        let state = Tensor::rand([500, 3], options) - 0.5;
        let obs = ObsTensors {
            image: None,
            proprio: Some(Tensor::zeros([500, 2], options)),
            state: Some(state.shallow_clone()),
        };
        let earned = reward(&state, &agent.act(&obs).unwrap())
            .mean(Kind::Float)
            .double_value(&[]);
        assert!(earned > 0.5, "SAC earned {earned}");
    }

    fn proprio_sac_preset() -> SacConfig {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/proprio-sac.toml");
        match crate::config::LearnerConfig::from_file(&path)
            .unwrap()
            .agent
        {
            crate::config::AgentConfig::SacState(sac) => sac,
            other => panic!("proprio-sac.toml builds {other:?}"),
        }
    }

    #[test]
    fn proprio_sac_preset_builds_coral_table_3_heads_and_updates() {
        use mmrl_shared::nets::rssm::Activation;
        tch::set_num_threads(1);
        let config = proprio_sac_preset();
        assert_eq!(config.modalities, vec![Modality::Proprio]);
        let dims = ObsDims {
            image: None,
            proprio: 6,
            state: 0,
            action: 2,
        };
        let mut agent = SacAgent::new(&config, &dims, Device::Cpu, 3).unwrap();
        // 3 × 1024 hidden layers each, ELU actor, tanh critics, α₀ 0.1.
        assert_eq!(agent.policy.actor.activation(), Activation::Elu);
        assert_eq!(
            (
                agent.sac.critic.q1.activation(),
                agent.sac.critic.q2.activation()
            ),
            (Activation::Tanh, Activation::Tanh)
        );
        assert_eq!(agent.sac.target.q1.activation(), Activation::Tanh);
        let policy = agent.policy_vs.variables();
        assert_eq!(policy["actor.fc0.weight"].size(), vec![1024, 6]);
        assert_eq!(policy["actor.fc2.weight"].size(), vec![1024, 1024]);
        assert!(
            !policy.contains_key("actor.fc3.weight"),
            "three hidden layers"
        );
        assert_eq!(policy["actor.out.weight"].size(), vec![4, 1024]);
        assert_eq!(
            agent.sac.critic_vs().variables()["q1.fc2.weight"].size(),
            vec![1024, 1024]
        );
        assert!(
            (agent.alpha() - 0.1).abs() < 1e-6,
            "alpha {}",
            agent.alpha()
        );
        // The same seed with ReLU heads has the same weights but acts otherwise.
        let relu = SacConfig {
            mlp: MlpConfig {
                activation: Activation::Relu,
                ..config.mlp.clone()
            },
            critic_mlp: None,
            ..config.clone()
        };
        let relu_agent = SacAgent::new(&relu, &dims, Device::Cpu, 3).unwrap();
        assert_eq!(relu_agent.policy.actor.activation(), Activation::Relu);
        assert_eq!(
            relu_agent.sac.critic.q1.activation(),
            Activation::Relu,
            "critic_mlp absent: the actor's"
        );
        let batch = random_batch(&dims, 32, &config.modalities);
        let weights = |a: &SacAgent| nets::flat_weights(&a.policy_vs).unwrap();
        assert_eq!(weights(&agent), weights(&relu_agent));
        let gap = (agent.act(&batch.obs).unwrap() - relu_agent.act(&batch.obs).unwrap())
            .abs()
            .max()
            .double_value(&[]);
        assert!(gap > 1e-4, "ELU and ReLU actors act alike (gap {gap})");
        let metrics = agent.update_transitions(&batch).unwrap();
        assert!(metrics.iter().all(|(_, v)| v.is_finite()), "{metrics:?}");
        assert_eq!(agent.updates(), 1);
    }

    #[test]
    fn gradient_clips_bound_the_gradients_they_report() {
        let x = Tensor::ones([4], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let opt = Adam::new(vec![("x".into(), x.shallow_clone())], 0.1, 0.9, 0.999, 1e-8);
        (&x * 3.0).sum(Kind::Float).backward();
        assert!(
            (opt.clip_grad_norm(None) - 6.0).abs() < 1e-5,
            "no clip: the norm, untouched"
        );
        assert!((opt.grad_norm() - 6.0).abs() < 1e-5);
        assert!(
            (opt.clip_grad_norm(Some(1.5)) - 6.0).abs() < 1e-5,
            "the norm before clipping"
        );
        assert!(
            (opt.grad_norm() - 1.5).abs() < 1e-4,
            "clipped to 1.5: {}",
            opt.grad_norm()
        );
        let bad = "[agent]\nkind = \"sac_state\"\nactor_grad_clip = 0.0\n";
        let err = crate::config::LearnerConfig::from_toml(bad).unwrap_err();
        assert!(err.to_string().contains("actor_grad_clip"), "{err}");
    }
}
