//! CoRAL's model-based behaviour: latent imagination (Becker et al., Appendix B.4 and
//! Table 4, following Dreamer, Hafner et al. 2020; 2021; 2023). Used by
//! [`crate::agents::coral::CoralAgent`] when `behavior = imagination`, after its representation
//! step, on the detached posterior states of the same batch.
//!
//! From every posterior state `x_0 = (h, s)` of the batch (`B·L` starts) the actor and the
//! RSSM's prior dynamics imagine `H` steps: `a_t = tanh(μ + σ·ε)` from the published actor
//! head ([`CoralPolicyNet::actor_distribution`] on `[h_t, mean of s_t]`; the imagined policy
//! is stochastic as Dreamer's tanh-Gaussian, while the actor processes act with `tanh(μ)` plus
//! the constant exploration noise), `h_{t+1} = GRU(ψ_det(s_t, a_t), h_t)`,
//! `s_{t+1} ~ p(s | h_{t+1})`. The reward head predicts `r_{t+1}` from `[h_{t+1}, s_{t+1}]`
//! (its training input, posterior samples), the value nets read `[h_t, mean of s_t]` (the
//! prior's mean in imagination, the posterior's at the start and when acting).
//!
//! - λ-returns ([`lambda_returns`]) bootstrap with the slow value net (or the value net
//!   itself, `slow_value_target = false`), constant discount γ (no continuation head: DMC
//!   has no terminals), weighted by `γ^t` as Dreamer does.
//! - Actor: maximise the weighted λ-returns by backpropagation through the dynamics, the
//!   reward head and the value net (plus an optional entropy bonus, 0 by default: the paper lists none). The
//!   representation, reward head and value weights are frozen (`requires_grad = false`)
//!   for that backward pass, so it computes no gradient for them and moves none of them.
//! - Value: `0.5·γ^t·((v − sg(R^λ))² + reg·(v − sg(v_slow))²)` on the detached imagined
//!   states (DreamerV3's regulariser towards the slow net); only the value weights move.
//! - Slow value: `slow ← decay·slow + (1 − decay)·value` every `slow_value_update_every`
//!   updates.

use mmrl_shared::nets::rssm::{CoralPolicyNet, RssmState};
use mmrl_shared::nets::{self, Mlp, NetError};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::agent::{AgentError, Metrics, Part};
use crate::config::ImaginationConfig;
use crate::core::optim::{Adam, polyak_update};
use crate::core::sac_core::tanh_gaussian_sample;

/// λ-returns of an imagined trajectory. `rewards[t]` is `r_{t+1}` and `next_values[t]` is
/// `v(x_{t+1})` for `t = 0..H−1` (`[H, N]` each); returns `R_0..R_{H−1}` (`[H, N]`) with
/// `R_{H−1} = r_H + γ·v_H` and `R_t = r_{t+1} + γ·((1 − λ)·v_{t+1} + λ·R_{t+1})`.
pub fn lambda_returns(
    rewards: &Tensor,
    next_values: &Tensor,
    discount: f64,
    lambda: f64,
) -> Tensor {
    let horizon = rewards.size()[0];
    let mut next = next_values.get(horizon - 1);
    let mut returns = Vec::with_capacity(horizon as usize);
    for t in (0..horizon).rev() {
        let v = next_values.get(t);
        let ret = rewards.get(t) + ((&v * (1.0 - lambda)) + &next * lambda) * discount;
        returns.push(ret.shallow_clone());
        next = ret;
    }
    returns.reverse();
    Tensor::stack(&returns, 0)
}

/// An imagined trajectory from `N` start states, `H` steps.
#[derive(Debug)]
pub struct Imagined {
    /// The actor's and value nets' inputs `[h_t, mean of s_t]`, `[H + 1, N, deter + stoch]`;
    /// row 0 is the start.
    pub features: Tensor,
    /// The reward head's inputs `[h_t, s_t]` (samples), `[H + 1, N, deter + stoch]`.
    pub latents: Tensor,
    /// `a_0..a_{H−1}`, `[H, N, A]`.
    pub actions: Tensor,
    /// `log π(a_t | x_t)`, `[H, N]`.
    pub log_probs: Tensor,
    /// `σ` of the actor's Gaussian (before the tanh), averaged.
    pub action_std: Tensor,
}

/// Imagines `horizon` steps from `start` (`[N, ..]`; its features `[N, deter + stoch]`)
/// with the policy's actor and its RSSM's prior, sampling actions and prior states with
/// fresh noise from the global generator. The graph reaches the actor through every
/// action.
pub fn imagine(
    policy: &CoralPolicyNet,
    start: &RssmState,
    start_features: &Tensor,
    horizon: usize,
) -> Result<Imagined, NetError> {
    if policy.proprio_projection.is_some() {
        return Err(NetError::BadConfig(
            "latent imagination has no proprio to append (concat_proprio)",
        ));
    }
    let mut state = start.shallow_clone();
    let mut features = vec![start_features.shallow_clone()];
    let mut latents = vec![start.latent()];
    let (mut actions, mut log_probs, mut stds) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..horizon {
        let current = features
            .last()
            .map(Tensor::shallow_clone)
            .unwrap_or_default();
        let (action, log_prob, log_std) = tanh_gaussian_sample(policy, &current, None)?;
        let deter = policy.rssm.deter_step(&state, &action);
        let prior = policy.rssm.prior(&deter);
        let stoch = prior.sample(Some(&prior.mean.randn_like()));
        features.push(Tensor::cat(&[&deter, &prior.mean], -1));
        state = RssmState { deter, stoch };
        latents.push(state.latent());
        actions.push(action);
        log_probs.push(log_prob);
        stds.push(log_std.exp().mean(Kind::Float));
    }
    Ok(Imagined {
        features: Tensor::stack(&features, 0),
        latents: Tensor::stack(&latents, 0),
        actions: Tensor::stack(&actions, 0),
        log_probs: Tensor::stack(&log_probs, 0),
        action_std: Tensor::stack(&stds, 0).mean(Kind::Float),
    })
}

/// Sets `requires_grad` of every tensor (VarStore variables share it with their shallow
/// clones).
fn set_requires_grad(params: &[Tensor], requires_grad: bool) {
    for param in params {
        let _ = param.set_requires_grad(requires_grad);
    }
}

/// What one actor step hands to the value step.
#[derive(Debug)]
pub struct ActorStep {
    /// The imagined states' features `[H, N, F]` (`x_0..x_{H−1}`), detached.
    pub features: Tensor,
    /// Their λ-returns `[H, N]`, detached.
    pub returns: Tensor,
    /// The actor step's metrics.
    pub metrics: Metrics,
}

/// The value net, its slow copy and the actor's and value's optimisers.
#[derive(Debug)]
pub struct Imagination {
    config: ImaginationConfig,
    value_vs: VarStore,
    value: Mlp,
    slow_vs: VarStore,
    slow_value: Mlp,
    actor_opt: Adam,
    value_opt: Adam,
}

impl Imagination {
    /// Builds the value nets for features of `latent_dim` (the slow one a copy) and the
    /// actor's optimiser over `actor_params` (the policy's actor head).
    pub fn new(
        config: &ImaginationConfig,
        latent_dim: i64,
        actor_params: Vec<(String, Tensor)>,
        device: Device,
    ) -> Result<Self, AgentError> {
        let value_vs = VarStore::new(device);
        let value = Mlp::head(&(value_vs.root() / "value"), &config.value, latent_dim, 1)?;
        let mut slow_vs = VarStore::new(device);
        let slow_value = Mlp::head(&(slow_vs.root() / "value"), &config.value, latent_dim, 1)?;
        slow_vs.copy(&value_vs)?;
        slow_vs.freeze();
        let adam = |params, lr| Adam::new(params, lr, 0.9, 0.999, 1e-8);
        Ok(Imagination {
            config: config.clone(),
            actor_opt: adam(actor_params, config.actor_lr),
            value_opt: adam(nets::sorted_variables(&value_vs), config.value_lr),
            value_vs,
            value,
            slow_vs,
            slow_value,
        })
    }

    /// The value net.
    pub fn value_vs(&self) -> &VarStore {
        &self.value_vs
    }

    /// The slow value net.
    pub fn slow_value_vs(&self) -> &VarStore {
        &self.slow_vs
    }

    /// `γ^t`, `[H, 1]`.
    fn weights(&self, device: Device) -> Tensor {
        let gamma = f64::from(self.config.discount);
        let weights: Vec<f32> = (0..self.config.horizon)
            .map(|t| gamma.powi(t as i32) as f32)
            .collect();
        Tensor::from_slice(&weights).to_device(device).unsqueeze(-1)
    }

    /// One actor step: imagine from `start`, λ-returns, backprop through the dynamics.
    /// `frozen` are the weights the actor's loss must not reach (representation, reward
    /// head); they and the value nets take no gradient from it.
    pub fn actor_step(
        &mut self,
        policy: &CoralPolicyNet,
        reward_head: &Mlp,
        frozen: &[Tensor],
        start: &RssmState,
        start_features: &Tensor,
    ) -> Result<ActorStep, AgentError> {
        let c = self.config.clone();
        let value_params: Vec<Tensor> = self
            .value_opt
            .params()
            .iter()
            .map(|(_, p)| p.shallow_clone())
            .collect();
        set_requires_grad(frozen, false);
        set_requires_grad(&value_params, false);
        let result = (|| -> Result<ActorStep, AgentError> {
            let imagined = imagine(policy, start, start_features, c.horizon)?;
            let h = c.horizon as i64;
            let rewards = reward_head
                .forward(&imagined.latents.narrow(0, 1, h))
                .squeeze_dim(-1);
            let bootstrap = if c.slow_value_target {
                &self.slow_value
            } else {
                &self.value
            };
            let next_values = bootstrap
                .forward(&imagined.features.narrow(0, 1, h))
                .squeeze_dim(-1);
            let returns = lambda_returns(&rewards, &next_values, f64::from(c.discount), c.lambda);
            let weights = self.weights(returns.device());
            let objective = &returns - &imagined.log_probs * c.actor_entropy;
            let actor_loss = -(&weights * objective).mean(Kind::Float);
            self.actor_opt.zero_grad();
            actor_loss.backward();
            let grad_norm = self.actor_opt.clip_grad_norm(Some(c.actor_grad_clip));
            self.actor_opt.step();
            let metrics = vec![
                ("losses/actor_loss", actor_loss.double_value(&[])),
                (
                    "train/imagined_return_mean",
                    returns.mean(Kind::Float).double_value(&[]),
                ),
                (
                    "train/imagined_reward_mean",
                    rewards.mean(Kind::Float).double_value(&[]),
                ),
                (
                    "train/entropy",
                    -imagined.log_probs.mean(Kind::Float).double_value(&[]),
                ),
                (
                    "train/imagined_action_std",
                    imagined.action_std.double_value(&[]),
                ),
                ("train/actor_grad_norm", grad_norm),
            ];
            Ok(ActorStep {
                features: imagined.features.narrow(0, 0, h).detach(),
                returns: returns.detach(),
                metrics,
            })
        })();
        set_requires_grad(&value_params, true);
        set_requires_grad(frozen, true);
        result
    }

    /// One value step on an actor step's detached states and returns, then the slow
    /// net's average when `update_index + 1` is a multiple of `slow_value_update_every`.
    pub fn value_step(&mut self, step: &ActorStep, update_index: u64) -> Metrics {
        let c = &self.config;
        let value = self.value.forward(&step.features).squeeze_dim(-1);
        let slow = tch::no_grad(|| self.slow_value.forward(&step.features).squeeze_dim(-1));
        let weights = self.weights(value.device());
        let fit = (&value - &step.returns).square();
        let pull = (&value - &slow).square();
        let value_loss =
            (&weights * (&fit + &pull * c.slow_value_regularizer)).mean(Kind::Float) * 0.5;
        self.value_opt.zero_grad();
        value_loss.backward();
        let grad_norm = self.value_opt.clip_grad_norm(Some(c.value_grad_clip));
        self.value_opt.step();
        if (update_index + 1).is_multiple_of(c.slow_value_update_every) {
            polyak_update(&self.slow_vs, &self.value_vs, 1.0 - c.slow_value_decay);
        }
        vec![
            ("losses/value_loss", value_loss.double_value(&[])),
            (
                "train/value_fit",
                fit.mean(Kind::Float).double_value(&[]) * 0.5,
            ),
            (
                "train/value_mean",
                value.mean(Kind::Float).double_value(&[]),
            ),
            (
                "train/slow_value_mean",
                slow.mean(Kind::Float).double_value(&[]),
            ),
            ("train/value_grad_norm", grad_norm),
        ]
    }

    /// Actor step, value step, slow update; the model weights in `frozen` stay put.
    pub fn update(
        &mut self,
        policy: &CoralPolicyNet,
        reward_head: &Mlp,
        frozen: &[Tensor],
        start: &RssmState,
        start_features: &Tensor,
        update_index: u64,
    ) -> Result<Metrics, AgentError> {
        let step = self.actor_step(policy, reward_head, frozen, start, start_features)?;
        let mut metrics = self.value_step(&step, update_index);
        metrics.extend(step.metrics);
        Ok(metrics)
    }

    /// Its checkpoint parts: `value/`, `slow_value/`, and the optimisers (`actor`,
    /// `value`, moments under `imag_actor_opt/`, `value_opt/`).
    pub fn parts(&self) -> Vec<Part<'_>> {
        vec![
            Part::Vars("value/", &self.value_vs),
            Part::Vars("slow_value/", &self.slow_vs),
            Part::Optimiser("actor", "imag_actor_opt/", &self.actor_opt),
            Part::Optimiser("value", "value_opt/", &self.value_opt),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::Agent;
    use crate::agents::coral::CoralAgent;
    use crate::agents::test_support::{changed, snapshot};
    use crate::config::{CoralBehavior, CoralConfig};
    use crate::data::sequences::{SequenceBatch, random_sequences};
    use mmrl_shared::nets::rssm::RssmConfig;
    use mmrl_shared::nets::{Modality, ObsDims};

    #[test]
    fn lambda_returns_match_a_hand_computation() {
        // H = 3, one start: r = (1, 2, 3), v(x_1..x_3) = (10, 20, 30), γ = 0.5, λ = 0.8.
        let rewards = Tensor::from_slice(&[1.0f32, 2.0, 3.0]).view([3, 1]);
        let values = Tensor::from_slice(&[10.0f32, 20.0, 30.0]).view([3, 1]);
        let got: Vec<f32> =
            Vec::try_from(&lambda_returns(&rewards, &values, 0.5, 0.8).flatten(0, -1)).unwrap();
        let r2 = 3.0 + 0.5 * 30.0; // 18
        let r1 = 2.0 + 0.5 * (0.2 * 20.0 + 0.8 * r2); // 11.2
        let r0 = 1.0 + 0.5 * (0.2 * 10.0 + 0.8 * r1); // 6.48
        for (g, w) in got.iter().zip([r0, r1, r2]) {
            assert!(
                (f64::from(*g) - w).abs() < 1e-5,
                "{got:?} vs {:?}",
                [r0, r1, r2]
            );
        }
        // λ = 0: one-step TD targets; λ = 1: the discounted sum bootstrapped at the end.
        let td: Vec<f32> =
            Vec::try_from(&lambda_returns(&rewards, &values, 0.5, 0.0).flatten(0, -1)).unwrap();
        assert_eq!(td, vec![6.0, 12.0, 18.0]);
        let mc: Vec<f32> =
            Vec::try_from(&lambda_returns(&rewards, &values, 0.5, 1.0).flatten(0, -1)).unwrap();
        assert_eq!(
            mc,
            vec![
                1.0 + 0.5 * 2.0 + 0.25 * 3.0 + 0.125 * 30.0,
                2.0 + 0.5 * 3.0 + 0.25 * 30.0,
                18.0
            ]
        );
    }

    fn small() -> CoralConfig {
        let mut config = CoralConfig {
            behavior: CoralBehavior::Imagination,
            ..Default::default()
        };
        let n = &mut config.network;
        n.encoder.conv_depth = 4;
        n.encoder.vector_hidden_dim = 32;
        n.encoder.vector_layers = 2;
        n.rssm = RssmConfig {
            deter_dim: 24,
            stoch_dim: 6,
            hidden_dim: 32,
            hidden_layers: 2,
            min_std: 0.1,
        };
        n.actor.hidden_dim = 32;
        n.actor.layers = 2;
        config.contrastive.state_hidden_dim = 32;
        config.heads.proprio_decoder_hidden_dim = 32;
        config.heads.reward_hidden_dim = 16;
        config.imagination.value.hidden_dim = 32;
        config.imagination.value.layers = 2;
        config.imagination.horizon = 4;
        // Large enough that one step visibly moves the actor and value weights.
        config.imagination.actor_lr = 1e-3;
        config.imagination.value_lr = 1e-3;
        config.batch_size = 3;
        config.sequence_len = 4;
        config
    }

    fn dims() -> ObsDims {
        ObsDims {
            image: Some((3, 64, 64)),
            proprio: 3,
            state: 2,
            action: 2,
        }
    }

    fn agent(config: &CoralConfig, seed: u64) -> CoralAgent {
        tch::set_num_threads(1);
        CoralAgent::new(config, &dims(), Device::Cpu, seed).unwrap()
    }

    fn batch(seed: i64) -> SequenceBatch {
        tch::manual_seed(seed);
        random_sequences(&dims(), 3, 4)
    }

    #[test]
    fn imagination_rollout_has_the_documented_shapes() {
        let agent = agent(&small(), 1);
        let (rollout, _) = agent.rollout(&batch(2), false, true).unwrap();
        let (start, features) = crate::agents::coral::imagination_start(&rollout);
        assert_eq!(start.deter.size(), vec![12, 24]);
        let imagined = imagine(agent.policy(), &start, &features, 4).unwrap();
        assert_eq!(imagined.features.size(), vec![5, 12, 30]);
        assert_eq!(imagined.latents.size(), vec![5, 12, 30]);
        assert_eq!(imagined.actions.size(), vec![4, 12, 2]);
        assert_eq!(imagined.log_probs.size(), vec![4, 12]);
        assert!(
            imagined.features.get(0).equal(&features),
            "row 0 is the start"
        );
        let actions = imagined.actions.abs().max().double_value(&[]);
        assert!(actions <= 1.0, "tanh-squashed actions, max |a| = {actions}");
        // The imagined states move away from the start (the dynamics act).
        assert!(!imagined.features.get(1).equal(&imagined.features.get(0)));
        // The trajectory is differentiable in the actor's weights.
        assert!(imagined.features.requires_grad());
    }

    #[test]
    fn actor_and_value_losses_change_only_their_own_weights() {
        let mut agent = agent(&small(), 3);
        let batch = batch(4);
        let (_, rollout) = agent.update_model_rollout(&batch).unwrap();
        let (start, features) = crate::agents::coral::imagination_start(&rollout);
        let policy0 = snapshot(agent.policy_vs());
        let model0 = snapshot(agent.model_vs());
        let value0 = snapshot(agent.imagination().unwrap().value_vs());
        let slow0 = snapshot(agent.imagination().unwrap().slow_value_vs());
        let rssm_grad = |a: &CoralAgent| {
            a.policy_vs().variables()["rssm.prior.fc0.weight"]
                .grad()
                .copy()
        };
        let grad0 = rssm_grad(&agent);
        let step = agent.imagination_actor_step(&start, &features).unwrap();
        let policy_changed = changed(&policy0, agent.policy_vs());
        assert!(!policy_changed.is_empty(), "the actor step moved no weight");
        assert!(
            policy_changed.iter().all(|n| n.starts_with("actor.")),
            "the actor loss changed {policy_changed:?}"
        );
        assert!(
            changed(&model0, agent.model_vs()).is_empty(),
            "the actor loss changed the reward head"
        );
        let imagination = agent.imagination().unwrap();
        assert!(
            changed(&value0, imagination.value_vs()).is_empty(),
            "the actor loss changed the value net"
        );
        assert!(changed(&slow0, imagination.slow_value_vs()).is_empty());
        // No gradient reached the frozen weights (their grads are the model step's), and
        // they train again after.
        assert!(
            rssm_grad(&agent).equal(&grad0),
            "the actor loss left a gradient on the RSSM"
        );
        assert!(agent.policy_vs().variables()["rssm.prior.fc0.weight"].requires_grad());

        let policy1 = snapshot(agent.policy_vs());
        let model1 = snapshot(agent.model_vs());
        let value1 = snapshot(imagination.value_vs());
        let slow1 = snapshot(imagination.slow_value_vs());
        let metrics = agent.imagination_mut().unwrap().value_step(&step, 0);
        assert!(metrics.iter().all(|(_, v)| v.is_finite()), "{metrics:?}");
        assert!(
            changed(&policy1, agent.policy_vs()).is_empty(),
            "the value loss changed the policy"
        );
        assert!(
            changed(&model1, agent.model_vs()).is_empty(),
            "the value loss changed the model heads"
        );
        let imagination = agent.imagination().unwrap();
        assert_eq!(
            changed(&value1, imagination.value_vs()).len(),
            imagination.value_vs().variables().len(),
            "every value weight moves"
        );
        // The slow net follows by 1 − decay of the gap.
        let (name, slow_after) = imagination
            .slow_value_vs()
            .variables()
            .into_iter()
            .next()
            .unwrap();
        let value_after = &imagination.value_vs().variables()[&name];
        let want = &slow1[&name] * 0.98 + value_after * 0.02;
        assert!((slow_after - want).abs().max().double_value(&[]) < 1e-6);
    }

    #[test]
    fn variants_run_imagination_and_concat_is_refused() {
        let base = small();
        let mut predictive = base.clone();
        predictive.objective = crate::config::CoralObjective::Predictive;
        let mut recon = base.clone();
        recon.image_loss = crate::config::ModalityLoss::Reconstruction;
        let mut same = base.clone();
        same.proprio_loss = crate::config::ModalityLoss::Contrastive;
        let mut image_only = base.clone();
        image_only.network.modalities = vec![Modality::Image];
        for config in [&base, &predictive, &recon, &same, &image_only] {
            let mut a = agent(config, 2);
            let metrics = a.update_sequences(&batch(5)).unwrap();
            assert!(metrics.iter().all(|(_, v)| v.is_finite()), "{metrics:?}");
            assert!(metrics.iter().any(|(k, _)| *k == "losses/actor_loss"));
            assert!(
                !metrics
                    .iter()
                    .any(|(k, _)| *k == "losses/critic_loss" || *k == "train/alpha"),
                "no SAC update in imagination mode: {metrics:?}"
            );
            assert!(
                a.critic_vs().is_none(),
                "no SAC critics in imagination mode"
            );
        }
        let mut concat = image_only.clone();
        concat.network.concat_proprio = true;
        let err = concat.validate().unwrap_err();
        assert!(err.to_string().contains("concat_proprio"), "{err}");
        assert!(CoralAgent::new(&concat, &dims(), Device::Cpu, 1).is_err());
    }

    #[test]
    fn resume_equals_uninterrupted() {
        let config = small();
        let batches: Vec<SequenceBatch> = (0..4).map(|i| batch(80 + i)).collect();
        let mut straight = agent(&config, 9);
        batches
            .iter()
            .for_each(|b| drop(straight.update_sequences(b).unwrap()));
        let mut first = agent(&config, 9);
        batches[..2]
            .iter()
            .for_each(|b| drop(first.update_sequences(b).unwrap()));
        let dir = std::env::temp_dir().join(format!(
            "mmrl-coral-imagination-resume-{}",
            std::process::id()
        ));
        first.save(&dir).unwrap();
        drop(first);
        let mut resumed = agent(&config, 77);
        resumed.load(&dir).unwrap();
        assert_eq!(resumed.updates(), 2);
        batches[2..]
            .iter()
            .for_each(|b| drop(resumed.update_sequences(b).unwrap()));
        let (want, got) = (straight.checkpoint_tensors(), resumed.checkpoint_tensors());
        assert_eq!(want.len(), got.len());
        assert!(want.iter().any(|(n, _)| n.starts_with("slow_value/")));
        assert!(want.iter().any(|(n, _)| n.starts_with("value_opt/")));
        for ((name, w), (name2, g)) in want.iter().zip(&got) {
            assert_eq!(name, name2);
            assert!(w.equal(g), "{name} differs after resume");
        }
        // A model-free agent of the same networks refuses the model-based checkpoint.
        let mut model_free = config.clone();
        model_free.behavior = CoralBehavior::Sac;
        let err = agent(&model_free, 1).load(&dir).unwrap_err();
        assert!(matches!(err, AgentError::Checkpoint { .. }), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
        let _ = std::fs::remove_dir_all(format!("{}.previous", dir.display()));
    }
}
