//! The one SAC update (Haarnoja et al. 2018b; CleanRL's `sac_continuous_action.py`),
//! shared by SAC-state / ProprioSAC ([`crate::agents::sac`]) and CoRAL's model-free behaviour
//! ([`crate::agents::coral`]): twin Q with Polyak targets, a tanh-squashed Gaussian actor and a
//! learned temperature α with target entropy `target_entropy_per_dim × |A|`.
//!
//! ```text
//! y      = r + D · (min(Q̄1, Q̄2)(x', a') − α log π(a'|x')),   a' ~ π(·|x')
//! L_Q    = Σ_i (Q_i(x, a) − y)²
//! L_π    = α log π(ã|x) − min(Q1, Q2)(x, ã),                   ã ~ π(·|x)
//! L_α    = −log α · (log π(ã|x) + H̄)
//! ```
//! D is the bootstrap weight the caller gives (γⁿ times the episode's discounts). The
//! agent owns the actor (its parameters go to the core's actor optimiser) and hands the
//! core a reparameterised sampler; the core owns the critics, targets, α and the three
//! optimisers, and their checkpoint part.

use mmrl_shared::nets::rssm::CoralPolicyNet;
use mmrl_shared::nets::{self, NetError};
use tch::nn::VarStore;
use tch::{Device, Kind, Reduction, Tensor};

use crate::agent::{AgentError, Metrics, Part};
use crate::core::critic::TwinQ;
use crate::core::optim::{Adam, polyak_update};

/// A reparameterised sample of a tanh-squashed diagonal Gaussian with mean `mean` and
/// log σ `log_std`: `(a, log π(a))`, `a = tanh(μ + σ ε)`, the log-density summed over the
/// last dimension with the squash's correction `log(1 − a² + 1e−6)`.
pub fn tanh_gaussian(mean: &Tensor, log_std: &Tensor) -> (Tensor, Tensor) {
    let eps = mean.randn_like();
    let action = (mean + log_std.exp() * &eps).tanh();
    let gaussian = (eps.square() * -0.5 - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
        .sum_dim_intlist([-1i64].as_slice(), false, Kind::Float);
    let squash = (-action.square() + 1.0 + 1e-6).log().sum_dim_intlist(
        [-1i64].as_slice(),
        false,
        Kind::Float,
    );
    (action, gaussian - squash)
}

/// A reparameterised tanh-Gaussian sample of CoRAL's actor on `features` (with the
/// projected proprio for Concat): `(a, log π(a|x), log σ)`.
pub fn tanh_gaussian_sample(
    policy: &CoralPolicyNet,
    features: &Tensor,
    proprio: Option<&Tensor>,
) -> Result<(Tensor, Tensor, Tensor), NetError> {
    let input = policy.actor_input(features, proprio)?;
    let (mean, log_std) = policy.actor_distribution(&input);
    let (action, log_prob) = tanh_gaussian(&mean, &log_std);
    Ok((action, log_prob, log_std))
}

/// The settings of one SAC core (each agent's config section maps to them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SacSettings {
    /// Critic learning rate.
    pub critic_lr: f64,
    /// Actor learning rate.
    pub actor_lr: f64,
    /// Temperature learning rate.
    pub alpha_lr: f64,
    /// Initial temperature α.
    pub initial_temperature: f64,
    /// Target entropy: this × the action size.
    pub target_entropy_per_dim: f64,
    /// Polyak rate of the target critics.
    pub tau: f64,
    /// Gradient-norm clip of the critics, if any.
    pub critic_grad_clip: Option<f64>,
    /// Gradient-norm clip of the actor, if any.
    pub actor_grad_clip: Option<f64>,
}

/// One SAC batch: `x`, `a`, `r`, `D`, `x'` (the features the critics and the actor see,
/// with the proprioception for a critic that projects it).
#[derive(Debug)]
pub struct SacBatch<'a> {
    /// Features at t.
    pub features: &'a Tensor,
    /// Features at t + n.
    pub next_features: &'a Tensor,
    /// Proprio at t (critics with a projection).
    pub proprio: Option<&'a Tensor>,
    /// Proprio at t + n.
    pub next_proprio: Option<&'a Tensor>,
    /// The action taken at t.
    pub action: &'a Tensor,
    /// The (n-step) reward.
    pub reward: &'a Tensor,
    /// The bootstrap weight D.
    pub discount: &'a Tensor,
}

/// What one SAC step measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SacStats {
    /// L_Q.
    pub critic_loss: f64,
    /// L_π.
    pub actor_loss: f64,
    /// Mean Q1 on the batch.
    pub q1_mean: f64,
    /// Mean Q2 on the batch.
    pub q2_mean: f64,
    /// Mean TD target y.
    pub target_q_mean: f64,
    /// The critics' gradient norm before clipping.
    pub critic_grad_norm: f64,
    /// The actor's gradient norm before clipping.
    pub actor_grad_norm: f64,
    /// −mean log π(ã|x).
    pub entropy: f64,
    /// α after the step.
    pub alpha: f64,
    /// Mean reward of the batch.
    pub reward_mean: f64,
}

impl SacStats {
    /// The stats under the run's metric names (the same for SAC-state and CoRAL).
    pub fn metrics(&self) -> Metrics {
        vec![
            ("losses/critic_loss", self.critic_loss),
            ("losses/actor_loss", self.actor_loss),
            ("train/q1_mean", self.q1_mean),
            ("train/q2_mean", self.q2_mean),
            ("train/target_q_mean", self.target_q_mean),
            ("train/critic_grad_norm", self.critic_grad_norm),
            ("train/actor_grad_norm", self.actor_grad_norm),
            ("train/entropy", self.entropy),
            ("train/alpha", self.alpha),
            ("train/reward_mean", self.reward_mean),
        ]
    }
}

/// The critics, their targets, α and the optimisers of one SAC learner.
#[derive(Debug)]
pub struct SacCore {
    settings: SacSettings,
    action_dim: i64,
    critic_vs: VarStore,
    /// The twin critics.
    pub critic: TwinQ,
    target_vs: VarStore,
    /// The target critics.
    pub target: TwinQ,
    log_alpha: Tensor,
    critic_opt: Adam,
    actor_opt: Adam,
    alpha_opt: Adam,
}

impl SacCore {
    /// Builds the critics with `build` (twice: critic, then target, which starts as a
    /// copy), α and the optimisers; `actor` are the actor's parameters.
    pub fn new(
        settings: SacSettings,
        action_dim: i64,
        actor: Vec<(String, Tensor)>,
        device: Device,
        build: impl Fn(&VarStore) -> Result<TwinQ, NetError>,
    ) -> Result<Self, AgentError> {
        let critic_vs = VarStore::new(device);
        let critic = build(&critic_vs)?;
        let mut target_vs = VarStore::new(device);
        let target = build(&target_vs)?;
        target_vs.copy(&critic_vs)?;
        let log_alpha = Tensor::from_slice(&[settings.initial_temperature.ln() as f32])
            .to_device(device)
            .set_requires_grad(true);
        let adam = |params, lr| Adam::new(params, lr, 0.9, 0.999, 1e-8);
        let critic_opt = adam(nets::sorted_variables(&critic_vs), settings.critic_lr);
        let actor_opt = adam(actor, settings.actor_lr);
        let alpha_opt = adam(
            vec![("log_alpha".to_string(), log_alpha.shallow_clone())],
            settings.alpha_lr,
        );
        Ok(SacCore {
            settings,
            action_dim,
            critic_vs,
            critic,
            target_vs,
            target,
            log_alpha,
            critic_opt,
            actor_opt,
            alpha_opt,
        })
    }

    /// The current temperature α.
    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp().double_value(&[0])
    }

    /// The critics' VarStore.
    pub fn critic_vs(&self) -> &VarStore {
        &self.critic_vs
    }

    /// The target critics' VarStore.
    pub fn target_vs(&self) -> &VarStore {
        &self.target_vs
    }

    /// One step of critics, actor, temperature and targets (the module doc's losses);
    /// `sample` draws `(a, log π(a|x))` from the actor on features and proprio.
    pub fn update(
        &mut self,
        batch: &SacBatch<'_>,
        sample: impl Fn(&Tensor, Option<&Tensor>) -> Result<(Tensor, Tensor), NetError>,
    ) -> Result<SacStats, AgentError> {
        let s = self.settings;
        let alpha = self.log_alpha.exp().detach();
        let target = tch::no_grad(|| -> Result<Tensor, NetError> {
            let (next_action, next_log_prob) = sample(batch.next_features, batch.next_proprio)?;
            let (q1, q2) = self.target.forward_with_proprio(
                batch.next_features,
                batch.next_proprio,
                &next_action,
            )?;
            Ok(batch.reward + batch.discount * (q1.minimum(&q2) - &alpha * next_log_prob))
        })?;
        let (q1, q2) =
            self.critic
                .forward_with_proprio(batch.features, batch.proprio, batch.action)?;
        let critic_loss =
            q1.mse_loss(&target, Reduction::Mean) + q2.mse_loss(&target, Reduction::Mean);
        self.critic_opt.zero_grad();
        critic_loss.backward();
        let critic_grad_norm = self.critic_opt.clip_grad_norm(s.critic_grad_clip);
        self.critic_opt.step();
        let (action, log_prob) = sample(batch.features, batch.proprio)?;
        let (pq1, pq2) =
            self.critic
                .forward_with_proprio(batch.features, batch.proprio, &action)?;
        let actor_loss = (&alpha * &log_prob - pq1.minimum(&pq2)).mean(Kind::Float);
        self.actor_opt.zero_grad();
        actor_loss.backward();
        let actor_grad_norm = self.actor_opt.clip_grad_norm(s.actor_grad_clip);
        self.actor_opt.step();
        let target_entropy = s.target_entropy_per_dim * self.action_dim as f64;
        let alpha_loss =
            -(&self.log_alpha * (log_prob.detach() + target_entropy)).mean(Kind::Float);
        self.alpha_opt.zero_grad();
        alpha_loss.backward();
        self.alpha_opt.step();
        polyak_update(&self.target_vs, &self.critic_vs, s.tau);
        let mean = |t: &Tensor| t.mean(Kind::Float).double_value(&[]);
        Ok(SacStats {
            critic_loss: critic_loss.double_value(&[]),
            actor_loss: actor_loss.double_value(&[]),
            q1_mean: mean(&q1),
            q2_mean: mean(&q2),
            target_q_mean: mean(&target),
            critic_grad_norm,
            actor_grad_norm,
            entropy: -mean(&log_prob),
            alpha: self.alpha(),
            reward_mean: mean(batch.reward),
        })
    }

    /// Its checkpoint parts: `critic/…`, `target/…`, `log_alpha`, and the optimisers
    /// (`critic`, `actor`, `alpha`, moments under `critic_opt/`, `actor_opt/`,
    /// `alpha_opt/`).
    pub fn parts(&self) -> Vec<Part<'_>> {
        vec![
            Part::Vars("critic/", &self.critic_vs),
            Part::Vars("target/", &self.target_vs),
            Part::Tensor("log_alpha", &self.log_alpha),
            Part::Optimiser("critic", "critic_opt/", &self.critic_opt),
            Part::Optimiser("actor", "actor_opt/", &self.actor_opt),
            Part::Optimiser("alpha", "alpha_opt/", &self.alpha_opt),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tanh_gaussian_log_density_is_the_change_of_variables_of_its_action() {
        tch::manual_seed(3);
        let mean = Tensor::from_slice(&[0.3f64, -1.2, 0.0, 2.0]).view([2, 2]);
        let log_std = Tensor::from_slice(&[-0.5f64, 0.2, -1.0, -2.0]).view([2, 2]);
        let (action, log_prob) = tanh_gaussian(&mean, &log_std);
        assert_eq!(action.size(), vec![2, 2]);
        assert_eq!(log_prob.size(), vec![2]);
        // p(a) = N(atanh a; μ, σ) / (1 − a²), from the action alone.
        let x = action.atanh();
        let std = log_std.exp();
        let normal = ((&x - &mean) / &std).square() * -0.5
            - &log_std
            - 0.5 * (2.0 * std::f64::consts::PI).ln();
        let jacobian = (-action.square() + 1.0).log();
        let expected = (normal - jacobian).sum_dim_intlist([-1i64].as_slice(), false, Kind::Double);
        let gap = (&log_prob - &expected).abs().max().double_value(&[]);
        assert!(gap < 1e-3, "log π off by {gap}");
        assert!(action.abs().max().double_value(&[]) < 1.0);
    }
}
