//! CoRAL, model-free (Becker et al., "Combining Reconstruction and Contrastive Methods for
//! Multimodal Representations in RL", §3 and Appendix B): an RSSM
//! ([`mmrl_shared::nets::rssm`]) trained on sub-sequences with one self-supervised loss
//! per modality (Gaussian reconstruction or symmetric InfoNCE), a reward head and a KL
//! term, and SAC on `[h_t, mean of s_t]` with the representation cut from the actor's and
//! critics' graphs.
//!
//! Each update, in the paper's alternating order: (1) the representation — V-CoRAL
//! scores/decodes the posterior sample of step t (equation 3) with KL balancing and free
//! nats, P-CoRAL the prior sample of step t, i.e. a one-step prediction from `z_{t−1}`
//! (equation 4), with β·KL; (2) the critics on the steps `t → t+1` of the sub-sequences
//! (reward and discount of step t+1, the action stored with step t+1); (3) the actor and
//! the temperature; (4) the Polyak target. Gradient norms are clipped per optimiser.
//!
//! With `behavior = imagination` steps (2)–(4) are latent imagination instead
//! ([`crate::agents::coral_imagination`]): the actor and a value net learn from imagined
//! trajectories that start at the batch's detached posterior states.
//!
//! VarStores: `policy` (the actor-side [`CoralPolicyNet`]: encoders, RSSM, Concat
//! projection, actor — its flat weights go to the actors), `model` (decoders, InfoNCE
//! projections and temperatures, reward head), and per behaviour either `critic` and
//! `target` (SAC: twin tanh MLPs, Concat projection) or the value net and its slow copy
//! (imagination). Randomness is reseeded per update from `(seed, update index)`.

use mmrl_shared::nets::rssm::{
    ConvDecoder, CoralPolicyNet, Gaussian, Rollout, RssmState, crop_sequences,
};
use mmrl_shared::nets::{self, Mlp, Modality, NetError, ObsDims, ObsTensors};
use tch::nn::{self, Module, VarStore};
use tch::{Device, Kind, Tensor};

use crate::agent::{
    Agent, AgentError, Checkpoint, Metrics, Part, Progress, agent_state_accessors, prefixed_vars,
    update_seed,
};
use crate::agents::coral_imagination::{ActorStep, Imagination};
use crate::config::{CoralBehavior, CoralConfig, CoralObjective, KlConfig, ModalityLoss};
use crate::core::critic::TwinQ;
use crate::core::optim::Adam;
use crate::core::sac_core::{SacBatch, SacCore, SacSettings, tanh_gaussian_sample};
use crate::data::sequences::SequenceBatch;
use crate::data::source::{Batch, Sampling};

/// The symmetric InfoNCE loss of `N` pairs: `0.5·(CE(S, I) + CE(Sᵀ, I))` with scores
/// `S = obs · stateᵀ / temperature` (`[N, D]` each), i.e. the negative of the paper's
/// bound averaged over the pairs; every other pair of the batch is a negative.
pub fn info_nce(obs: &Tensor, state: &Tensor, temperature: &Tensor) -> Tensor {
    let logits = obs.matmul(&state.transpose(0, 1)) / temperature;
    let n = logits.size()[0];
    let labels = Tensor::arange(n, (Kind::Int64, logits.device()));
    let rows = logits.cross_entropy_for_logits(&labels);
    let cols = logits.transpose(0, 1).cross_entropy_for_logits(&labels);
    (rows + cols) * 0.5
}

/// The KL term: `scale·(α·mean(max(KL(sg(q) ‖ p), free)) + (1 − α)·mean(max(KL(q ‖ sg(p)),
/// free)))`, the clip per step (free bits: no gradient below `free_nats`). Returns the
/// loss and the mean unclipped KL.
pub fn kl_loss(posterior: &Gaussian, prior: &Gaussian, config: &KlConfig) -> (Tensor, Tensor) {
    let lhs = posterior.detach().kl(prior);
    let rhs = posterior.kl(&prior.detach());
    let raw = lhs.detach().mean(Kind::Float);
    let free = config.free_nats;
    let loss = (lhs.clamp_min(free).mean(Kind::Float) * config.balance
        + rhs.clamp_min(free).mean(Kind::Float) * (1.0 - config.balance))
        * config.scale;
    (loss, raw)
}

/// One modality's InfoNCE score function: ρ_o (one Linear + LayerNorm) on the embedding,
/// ρ_z (an ELU MLP + LayerNorm) on the latent state, and a learnable λ (log-parametrised).
#[derive(Debug)]
struct Contrastive {
    obs_projection: nn::Linear,
    obs_norm: nn::LayerNorm,
    state_projection: Mlp,
    state_norm: nn::LayerNorm,
    log_temperature: Tensor,
}

impl Contrastive {
    fn new(
        path: &nn::Path<'_>,
        config: &CoralConfig,
        embed_dim: i64,
        latent_dim: i64,
    ) -> Result<Self, NetError> {
        let c = &config.contrastive;
        let d = c.projection_dim;
        Ok(Contrastive {
            obs_projection: nn::linear(path / "obs_projection", embed_dim, d, Default::default()),
            obs_norm: nn::layer_norm(path / "obs_norm", vec![d], Default::default()),
            state_projection: Mlp::dense(
                &(path / "state_projection"),
                latent_dim,
                c.state_layers,
                c.state_hidden_dim,
                Some(d),
                nets::rssm::Activation::Elu,
                false,
            )?,
            state_norm: nn::layer_norm(path / "state_norm", vec![d], Default::default()),
            log_temperature: path.var(
                "log_temperature",
                &[1],
                nn::Init::Const(c.initial_temperature.ln()),
            ),
        })
    }

    fn loss(&self, embed: &Tensor, latent: &Tensor) -> Tensor {
        let obs = self.obs_norm.forward(&self.obs_projection.forward(embed));
        let state = self
            .state_norm
            .forward(&self.state_projection.forward(latent));
        info_nce(&obs, &state, &self.log_temperature.exp())
    }
}

/// What one modality is trained with.
#[derive(Debug)]
enum ModalityHead {
    ImageDecoder(ConvDecoder),
    ProprioDecoder(Mlp),
    Contrastive(Box<Contrastive>),
}

/// Detached SAC inputs of one batch, `[B·(L−1), ..]`: steps t and t+1.
#[derive(Debug)]
pub struct SacInputs {
    /// `[h_t, mean s_t]`.
    pub features: Tensor,
    /// `[h_{t+1}, mean s_{t+1}]`.
    pub next_features: Tensor,
    /// Proprio at t (Concat).
    pub proprio: Option<Tensor>,
    /// Proprio at t+1 (Concat).
    pub next_proprio: Option<Tensor>,
    /// `a_t` (stored with step t+1).
    pub action: Tensor,
    /// `r_{t+1}`.
    pub reward: Tensor,
    /// Env discount of step t+1.
    pub discount: Tensor,
}

/// The CoRAL agent.
#[derive(Debug)]
pub struct CoralAgent {
    config: CoralConfig,
    kl: KlConfig,
    dims: ObsDims,
    device: Device,
    /// Updates, env steps and the run seed (checkpointed).
    progress: Progress,
    policy_vs: VarStore,
    policy: CoralPolicyNet,
    model_vs: VarStore,
    heads: Vec<(Modality, ModalityHead)>,
    reward_head: Mlp,
    model_opt: Adam,
    behavior: Behavior,
}

/// What trains the actor on the representation.
#[derive(Debug)]
enum Behavior {
    Sac(Box<SacCore>),
    Imagination(Box<Imagination>),
}

/// Imagination's start states from a rollout: every posterior state `[B·L, ..]`
/// (`h_t` and the posterior sample) and its features `[h_t, posterior mean]`, detached.
pub fn imagination_start(rollout: &Rollout) -> (RssmState, Tensor) {
    let flat = |t: &Tensor| t.detach().flatten(0, 1);
    let start = RssmState {
        deter: flat(&rollout.deter),
        stoch: flat(&rollout.posterior_sample),
    };
    (start, flat(&rollout.features()))
}

/// True for the policy variables the representation owns (encoders and RSSM).
pub fn is_representation(name: &str) -> bool {
    name.starts_with("image_encoder.")
        || name.starts_with("proprio_encoder.")
        || name.starts_with("rssm.")
}

impl CoralAgent {
    /// Builds the agent for `dims` (`image` is one frame `(C, H, W)`, at least 64×64) on
    /// `device`, initialised from `seed`.
    pub fn new(
        config: &CoralConfig,
        dims: &ObsDims,
        device: Device,
        seed: u64,
    ) -> Result<Self, AgentError> {
        config.validate().map_err(|_| {
            AgentError::Net(NetError::BadConfig(
                "invalid coral config (see config check)",
            ))
        })?;
        tch::manual_seed(update_seed(seed, u64::MAX) & 0x7fff_ffff);
        let policy_vs = VarStore::new(device);
        let policy = CoralPolicyNet::new(&policy_vs.root(), &config.network, dims)?;
        let latent_dim = config.network.latent_dim();
        let embed_dims = policy.encoders.output_dims();
        let model_vs = VarStore::new(device);
        let root = model_vs.root();
        let mut heads = Vec::new();
        for (modality, embed_dim) in config.network.modalities.iter().zip(&embed_dims) {
            let loss = match modality {
                Modality::Image => config.image_loss,
                _ => config.proprio_loss,
            };
            let head = match (modality, loss) {
                (_, ModalityLoss::Contrastive) => {
                    let name = if *modality == Modality::Image {
                        "image_nce"
                    } else {
                        "proprio_nce"
                    };
                    ModalityHead::Contrastive(Box::new(Contrastive::new(
                        &(&root / name),
                        config,
                        *embed_dim,
                        latent_dim,
                    )?))
                }
                (Modality::Image, ModalityLoss::Reconstruction) => {
                    let channels = dims.image.map_or(3, |(c, _, _)| c);
                    ModalityHead::ImageDecoder(ConvDecoder::new(
                        &(&root / "image_decoder"),
                        latent_dim,
                        channels,
                        config.network.encoder.conv_depth,
                    ))
                }
                (_, ModalityLoss::Reconstruction) => ModalityHead::ProprioDecoder(Mlp::dense(
                    &(&root / "proprio_decoder"),
                    latent_dim,
                    config.heads.proprio_decoder_layers,
                    config.heads.proprio_decoder_hidden_dim,
                    Some(dims.proprio),
                    nets::rssm::Activation::Elu,
                    false,
                )?),
            };
            heads.push((*modality, head));
        }
        let reward_head = Mlp::dense(
            &(&root / "reward"),
            latent_dim,
            config.heads.reward_layers,
            config.heads.reward_hidden_dim,
            Some(1),
            nets::rssm::Activation::Elu,
            false,
        )?;
        let policy_vars = nets::sorted_variables(&policy_vs);
        let (representation, actor): (Vec<_>, Vec<_>) = policy_vars
            .into_iter()
            .partition(|(name, _)| is_representation(name));
        let mut model_params = representation;
        model_params.extend(prefixed_vars(&model_vs, "model."));
        let m = &config.model_optim;
        let model_opt = Adam::new(model_params, m.lr, m.beta1, m.beta2, m.eps);
        let behavior = match config.behavior {
            CoralBehavior::Sac => Behavior::Sac(Box::new(sac_core(config, dims, actor, device)?)),
            CoralBehavior::Imagination => Behavior::Imagination(Box::new(Imagination::new(
                &config.imagination,
                latent_dim,
                actor,
                device,
            )?)),
        };
        Ok(CoralAgent {
            config: config.clone(),
            kl: config.kl(),
            dims: *dims,
            device,
            progress: Progress {
                seed,
                ..Progress::default()
            },
            policy_vs,
            policy,
            model_vs,
            heads,
            reward_head,
            model_opt,
            behavior,
        })
    }

    /// The representation's heads (decoders, InfoNCE projections, reward).
    pub fn model_vs(&self) -> &VarStore {
        &self.model_vs
    }

    /// The critics (SAC only).
    pub fn critic_vs(&self) -> Option<&VarStore> {
        match &self.behavior {
            Behavior::Sac(sac) => Some(sac.critic_vs()),
            Behavior::Imagination(_) => None,
        }
    }

    /// The value nets and their optimisers (imagination only).
    pub fn imagination(&self) -> Option<&Imagination> {
        match &self.behavior {
            Behavior::Imagination(imagination) => Some(imagination),
            Behavior::Sac(_) => None,
        }
    }

    /// The same, mutable.
    pub fn imagination_mut(&mut self) -> Option<&mut Imagination> {
        match &mut self.behavior {
            Behavior::Imagination(imagination) => Some(imagination),
            Behavior::Sac(_) => None,
        }
    }

    /// The actor-side network.
    pub fn policy(&self) -> &CoralPolicyNet {
        &self.policy
    }

    /// Current SAC temperature α (None in imagination mode).
    pub fn alpha(&self) -> Option<f64> {
        match &self.behavior {
            Behavior::Sac(sac) => Some(sac.alpha()),
            Behavior::Imagination(_) => None,
        }
    }

    fn contrastive_images(&self) -> bool {
        self.config.network.modalities.contains(&Modality::Image)
            && self.config.image_loss == ModalityLoss::Contrastive
    }

    /// Frames cropped for the encoder: a random window per sub-sequence (the same for all
    /// its steps) when `augment` and the image loss is contrastive, else the centre.
    fn crop(&self, frames: &Tensor, augment: bool) -> Result<Tensor, NetError> {
        let size = self.policy.image_size();
        let dims = frames.size();
        let (h, w) = (dims[3], dims[4]);
        if augment && self.contrastive_images() && (h > size || w > size) {
            let b = dims[0];
            let tops = Vec::<i64>::try_from(&Tensor::randint(
                h - size + 1,
                [b],
                (Kind::Int64, Device::Cpu),
            ))?;
            let lefts = Vec::<i64>::try_from(&Tensor::randint(
                w - size + 1,
                [b],
                (Kind::Int64, Device::Cpu),
            ))?;
            let offsets: Vec<(i64, i64)> = tops.into_iter().zip(lefts).collect();
            crop_sequences(frames, size, Some(&offsets))
        } else {
            crop_sequences(frames, size, None)
        }
    }

    /// Per-modality embeddings `[B·L, E_k]` of a batch (frames cropped).
    fn embed(&self, batch: &SequenceBatch, augment: bool) -> Result<Vec<Tensor>, AgentError> {
        let flat = |t: &Tensor| t.flatten(0, 1);
        let uses = |m| self.config.network.modalities.contains(&m);
        let image = match (&batch.frames, uses(Modality::Image)) {
            (Some(frames), true) => Some(flat(&self.crop(frames, augment)?)),
            (None, true) => return Err(AgentError::BatchMissing("frames")),
            _ => None,
        };
        let proprio = match (&batch.proprio, uses(Modality::Proprio)) {
            (Some(p), true) => Some(flat(p)),
            (None, true) => return Err(AgentError::BatchMissing("proprio")),
            _ => None,
        };
        Ok(self.policy.encoders.forward(&ObsTensors {
            image,
            proprio,
            state: None,
        })?)
    }

    /// The RSSM over a batch: posterior and prior noise drawn when `noise`, else means.
    pub fn rollout(
        &self,
        batch: &SequenceBatch,
        augment: bool,
        noise: bool,
    ) -> Result<(Rollout, Vec<Tensor>), AgentError> {
        let (b, l) = (batch.batch_size(), batch.len());
        let embeds = self.embed(batch, augment)?;
        let embed = Tensor::cat(&embeds, -1).view([b, l, -1]);
        let s = self.config.network.rssm.stoch_dim;
        let options = (Kind::Float, self.device);
        let posterior_noise = noise.then(|| Tensor::randn([b, l, s], options));
        let prior_noise = noise.then(|| Tensor::randn([b, l, s], options));
        let rollout = self.policy.rssm.observe(
            &embed,
            &batch.action,
            &batch.first,
            posterior_noise.as_ref(),
            prior_noise.as_ref(),
        );
        Ok((rollout, embeds))
    }

    /// The representation losses of a batch (total, metrics), without a step.
    fn model_losses(
        &self,
        batch: &SequenceBatch,
    ) -> Result<(Tensor, Metrics, Rollout), AgentError> {
        let (rollout, embeds) = self.rollout(batch, true, true)?;
        let flat = |t: &Tensor| t.flatten(0, 1);
        let posterior_latent = flat(&Tensor::cat(
            &[&rollout.deter, &rollout.posterior_sample],
            -1,
        ));
        let objective_latent = match self.config.objective {
            CoralObjective::Variational => posterior_latent.shallow_clone(),
            CoralObjective::Predictive => {
                flat(&Tensor::cat(&[&rollout.deter, &rollout.prior_sample], -1))
            }
        };
        let mut metrics: Metrics = Vec::new();
        let mut total = Tensor::zeros([], (Kind::Float, self.device));
        for ((modality, head), embed) in self.heads.iter().zip(&embeds) {
            let loss = match head {
                ModalityHead::Contrastive(nce) => nce.loss(embed, &objective_latent),
                ModalityHead::ImageDecoder(decoder) => {
                    let frames = batch
                        .frames
                        .as_ref()
                        .ok_or(AgentError::BatchMissing("frames"))?;
                    let target =
                        flat(&self.crop(frames, false)?).to_kind(Kind::Float) / 255.0 - 0.5;
                    gaussian_nll(&decoder.forward(&objective_latent), &target)
                }
                ModalityHead::ProprioDecoder(decoder) => {
                    let target = flat(
                        batch
                            .proprio
                            .as_ref()
                            .ok_or(AgentError::BatchMissing("proprio"))?,
                    );
                    gaussian_nll(&decoder.forward(&objective_latent), &target)
                }
            };
            metrics.push((metric_name(*modality, head), loss.double_value(&[])));
            total += &loss;
        }
        let reward = flat(&batch.reward);
        let reward_loss = gaussian_nll(
            &self.reward_head.forward(&posterior_latent),
            &reward.unsqueeze(-1),
        );
        let (kl, raw_kl) = kl_loss(&rollout.posterior, &rollout.prior, &self.kl);
        total = total + &reward_loss + &kl;
        metrics.push(("losses/reward_nll", reward_loss.double_value(&[])));
        metrics.push(("train/kl", raw_kl.double_value(&[])));
        metrics.push(("losses/kl_loss", kl.double_value(&[])));
        metrics.push(("losses/model_loss", total.double_value(&[])));
        metrics.push((
            "train/posterior_std",
            rollout.posterior.std.mean(Kind::Float).double_value(&[]),
        ));
        Ok((total, metrics, rollout))
    }

    /// One representation step; returns its metrics and the detached features
    /// `[B, L, deter + stoch]` (computed before the step).
    pub fn update_model(&mut self, batch: &SequenceBatch) -> Result<(Metrics, Tensor), AgentError> {
        let (metrics, rollout) = self.update_model_rollout(batch)?;
        Ok((metrics, rollout.features()))
    }

    /// One representation step; returns its metrics and the detached rollout (computed
    /// before the step).
    pub fn update_model_rollout(
        &mut self,
        batch: &SequenceBatch,
    ) -> Result<(Metrics, Rollout), AgentError> {
        let (total, mut metrics, rollout) = self.model_losses(batch)?;
        self.model_opt.zero_grad();
        total.backward();
        let norm = self
            .model_opt
            .clip_grad_norm(Some(self.config.model_optim.grad_clip));
        self.model_opt.step();
        metrics.push(("train/model_grad_norm", norm));
        for (modality, head) in &self.heads {
            if let ModalityHead::Contrastive(nce) = head {
                let name = if *modality == Modality::Image {
                    "train/image_temperature"
                } else {
                    "train/proprio_temperature"
                };
                metrics.push((name, nce.log_temperature.exp().double_value(&[0])));
            }
        }
        let rollout = Rollout {
            deter: rollout.deter.detach(),
            posterior: rollout.posterior.detach(),
            prior: rollout.prior.detach(),
            posterior_sample: rollout.posterior_sample.detach(),
            prior_sample: rollout.prior_sample.detach(),
        };
        Ok((metrics, rollout))
    }

    /// The SAC inputs of a batch from its detached features.
    pub fn sac_inputs(&self, batch: &SequenceBatch, features: &Tensor) -> SacInputs {
        let l = batch.len();
        let now = |t: &Tensor| t.narrow(1, 0, l - 1).flatten(0, 1);
        let next = |t: &Tensor| t.narrow(1, 1, l - 1).flatten(0, 1);
        let proprio = batch
            .proprio
            .as_ref()
            .filter(|_| self.config.network.concat_proprio);
        SacInputs {
            features: now(features),
            next_features: next(features),
            proprio: proprio.map(now),
            next_proprio: proprio.map(next),
            action: next(&batch.action),
            reward: next(&batch.reward),
            discount: next(&batch.discount),
        }
    }

    /// One SAC step (critics, actor, temperature, target) on detached inputs.
    pub fn update_sac(&mut self, inputs: &SacInputs) -> Result<Metrics, AgentError> {
        let Behavior::Sac(sac) = &mut self.behavior else {
            return Err(AgentError::Net(NetError::BadConfig(
                "update_sac needs behavior = sac",
            )));
        };
        let gamma = f64::from(self.config.sac.gamma);
        let discount = &inputs.discount * gamma;
        let batch = SacBatch {
            features: &inputs.features,
            next_features: &inputs.next_features,
            proprio: inputs.proprio.as_ref(),
            next_proprio: inputs.next_proprio.as_ref(),
            action: &inputs.action,
            reward: &inputs.reward,
            discount: &discount,
        };
        let policy = &self.policy;
        let sample = |features: &Tensor, proprio: Option<&Tensor>| {
            tanh_gaussian_sample(policy, features, proprio).map(|(a, log_prob, _)| (a, log_prob))
        };
        Ok(sac.update(&batch, sample)?.metrics())
    }

    /// One imagination actor step from detached start states (imagination only); see
    /// [`Imagination::actor_step`].
    pub fn imagination_actor_step(
        &mut self,
        start: &RssmState,
        start_features: &Tensor,
    ) -> Result<ActorStep, AgentError> {
        let frozen: Vec<Tensor> = self
            .model_opt
            .params()
            .iter()
            .map(|(_, p)| p.shallow_clone())
            .collect();
        let Behavior::Imagination(imagination) = &mut self.behavior else {
            return Err(AgentError::Net(NetError::BadConfig(
                "imagination_actor_step needs behavior = imagination",
            )));
        };
        imagination.actor_step(
            &self.policy,
            &self.reward_head,
            &frozen,
            start,
            start_features,
        )
    }

    /// One full update on a sequences batch: representation, then SAC or imagination.
    pub fn update_sequences(&mut self, batch: &SequenceBatch) -> Result<Metrics, AgentError> {
        if batch.len() < 2 {
            return Err(AgentError::BatchMissing(
                "sub-sequences of at least 2 steps",
            ));
        }
        tch::manual_seed(update_seed(self.progress.seed, self.progress.updates));
        let batch = batch.to_device(self.device);
        let (mut metrics, rollout) = self.update_model_rollout(&batch)?;
        if matches!(self.behavior, Behavior::Sac(_)) {
            let inputs = self.sac_inputs(&batch, &rollout.features());
            metrics.extend(self.update_sac(&inputs)?);
        } else {
            let (start, features) = imagination_start(&rollout);
            let step = self.imagination_actor_step(&start, &features)?;
            let update_index = self.progress.updates;
            if let Some(imagination) = self.imagination_mut() {
                metrics.extend(imagination.value_step(&step, update_index));
            }
            metrics.extend(step.metrics);
        }
        self.progress.updates += 1;
        Ok(metrics)
    }

    /// The checkpoint's name for this agent: `coral` (SAC) or `coral-imagination`.
    fn agent_name(&self) -> &'static str {
        match self.behavior {
            Behavior::Sac(_) => "coral",
            Behavior::Imagination(_) => "coral-imagination",
        }
    }

    /// Detached copies of everything a checkpoint holds, in its order (for tests).
    pub fn checkpoint_tensors(&self) -> Vec<(String, Tensor)> {
        self.tensors()
            .into_iter()
            .map(|(n, t)| (n, t.detach().copy()))
            .collect()
    }
}

/// CoRAL's SAC (Table 3) on the actor parameters `actor`: critics on `[h, s]` (and the
/// projected proprio with `concat_proprio`).
fn sac_core(
    config: &CoralConfig,
    dims: &ObsDims,
    actor: Vec<(String, Tensor)>,
    device: Device,
) -> Result<SacCore, AgentError> {
    let sac = &config.sac;
    let settings = SacSettings {
        critic_lr: sac.critic_lr,
        actor_lr: sac.actor_lr,
        alpha_lr: sac.alpha_lr,
        initial_temperature: sac.initial_temperature,
        target_entropy_per_dim: sac.target_entropy_per_dim,
        tau: sac.tau,
        critic_grad_clip: Some(sac.critic_grad_clip),
        actor_grad_clip: Some(sac.actor_grad_clip),
    };
    let latent = config.network.latent_dim();
    let proprio = config.network.concat_proprio.then_some(dims.proprio);
    SacCore::new(settings, dims.action, actor, device, |vs| {
        TwinQ::coral(&vs.root(), &sac.critic, latent, proprio, dims.action)
    })
}

fn metric_name(modality: Modality, head: &ModalityHead) -> &'static str {
    match (modality, head) {
        (Modality::Image, ModalityHead::Contrastive(_)) => "losses/image_nce",
        (_, ModalityHead::Contrastive(_)) => "losses/proprio_nce",
        (Modality::Image, _) => "losses/image_nll",
        _ => "losses/proprio_nll",
    }
}

/// Negative log-likelihood of a unit-variance Gaussian without its constant,
/// `0.5·‖x − μ‖²` summed over each item's dimensions and averaged over items.
pub fn gaussian_nll(mean: &Tensor, target: &Tensor) -> Tensor {
    let n = mean.size()[0];
    (mean - target).square().sum(Kind::Float) * (0.5 / n as f64)
}

impl Agent for CoralAgent {
    fn sampling(&self) -> Sampling {
        self.config.sampling()
    }

    fn update(&mut self, batch: &Batch) -> Result<Metrics, AgentError> {
        self.update_sequences(batch.sequences()?)
    }

    agent_state_accessors!();

    /// Deterministic actions for observations taken as the first step of an episode
    /// (one filter step from the zero state; the actors run the filter over whole
    /// episodes).
    fn act(&self, obs: &ObsTensors) -> Result<Tensor, AgentError> {
        let b = obs
            .image
            .as_ref()
            .or(obs.proprio.as_ref())
            .map_or(0, |t| t.size()[0]);
        let obs = ObsTensors {
            image: obs.image.as_ref().map(|t| t.to_device(self.device)),
            proprio: obs.proprio.as_ref().map(|t| t.to_device(self.device)),
            state: None,
        };
        let state = self.policy.rssm.initial(b, self.device);
        let options = (Kind::Float, self.device);
        let (_, action) = self.policy.act_step(
            &state,
            &Tensor::zeros([b, self.dims.action], options),
            &obs,
            &Tensor::ones([b], options),
            None,
            None,
        )?;
        Ok(action)
    }

    fn checkpoint(&self) -> Checkpoint<'_> {
        let mut parts = vec![
            Part::Vars("policy/", &self.policy_vs),
            Part::Vars("model/", &self.model_vs),
            Part::Optimiser("model", "model_opt/", &self.model_opt),
        ];
        parts.extend(match &self.behavior {
            Behavior::Sac(sac) => sac.parts(),
            Behavior::Imagination(imagination) => imagination.parts(),
        });
        Checkpoint {
            agent: self.agent_name(),
            parts,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::test_support::{changed, snapshot};
    use crate::data::sequences::random_sequences;
    use mmrl_shared::nets::rssm::RssmConfig;

    /// A CPU-sized CoRAL of every switch's shape.
    fn small() -> CoralConfig {
        let mut config = CoralConfig::default();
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
        config.sac.critic.hidden_dim = 32;
        config.sac.critic.layers = 2;
        config.contrastive.state_hidden_dim = 32;
        config.heads.proprio_decoder_hidden_dim = 32;
        config.heads.reward_hidden_dim = 16;
        config.batch_size = 4;
        config.sequence_len = 5;
        config
    }

    fn dims() -> ObsDims {
        ObsDims {
            image: Some((3, 68, 68)),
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
        random_sequences(&dims(), 4, 5)
    }

    #[test]
    fn info_nce_equals_the_closed_form() {
        // Three pairs in 2-d, temperature 0.5: S = O Zᵀ / 0.5.
        let obs = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 1.0, 0.6, 0.8]).view([3, 2]);
        let state = Tensor::from_slice(&[0.8f32, 0.6, 0.0, 1.0, -1.0, 0.0]).view([3, 2]);
        let o = [[1.0f64, 0.0], [0.0, 1.0], [0.6, 0.8]];
        let z = [[0.8f64, 0.6], [0.0, 1.0], [-1.0, 0.0]];
        let s = |i: usize, j: usize| (o[i][0] * z[j][0] + o[i][1] * z[j][1]) / 0.5;
        let mut want = 0.0;
        for i in 0..3 {
            let row: f64 = (0..3).map(|j| s(i, j).exp()).sum();
            let col: f64 = (0..3).map(|j| s(j, i).exp()).sum();
            want += -0.5 * ((s(i, i).exp() / row).ln() + (s(i, i).exp() / col).ln()) / 3.0;
        }
        let got = info_nce(&obs, &state, &Tensor::from_slice(&[0.5f32])).double_value(&[]);
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        // Perfectly separated pairs at a low temperature: the loss goes to 0; identical
        // rows give log N.
        let eye = Tensor::eye(4, (Kind::Float, Device::Cpu));
        assert!(info_nce(&eye, &eye, &Tensor::from_slice(&[0.01f32])).double_value(&[]) < 1e-6);
        let same = Tensor::ones([4, 3], (Kind::Float, Device::Cpu));
        assert!(
            (info_nce(&same, &same, &Tensor::from_slice(&[1.0f32])).double_value(&[]) - 4f64.ln())
                .abs()
                < 1e-6
        );
    }

    #[test]
    fn kl_balancing_and_free_nats_on_known_gaussians() {
        // q = N(1, 1), p = N(0, 2) in one dimension, 1 step: KL(q‖p) = log 2 + (1 + 1)/8 − 1/2.
        let kl_value = 2f64.ln() + 2.0 / 8.0 - 0.5;
        let make = |mean: f32, std: f32| {
            let m = Tensor::from_slice(&[mean])
                .view([1, 1])
                .set_requires_grad(true);
            let s = Tensor::from_slice(&[std])
                .view([1, 1])
                .set_requires_grad(true);
            (
                m.shallow_clone(),
                s.shallow_clone(),
                Gaussian { mean: m, std: s },
            )
        };
        let (qm, _, q) = make(1.0, 1.0);
        let (pm, _, p) = make(0.0, 2.0);
        let config = KlConfig {
            scale: 1.0,
            balance: 0.8,
            free_nats: 0.0,
        };
        let (loss, raw) = kl_loss(&q, &p, &config);
        assert!((raw.double_value(&[]) - kl_value).abs() < 1e-6);
        assert!(
            (loss.double_value(&[]) - kl_value).abs() < 1e-6,
            "balancing keeps the value"
        );
        loss.backward();
        // dKL/dμq = (μq − μp)/σp² = 0.25: the posterior side gets (1 − α), the prior α.
        assert!((qm.grad().double_value(&[0, 0]) - 0.2 * 0.25).abs() < 1e-6);
        assert!((pm.grad().double_value(&[0, 0]) + 0.8 * 0.25).abs() < 1e-6);
        // Free nats above the KL: the value is the floor and nothing moves.
        let (qm, _, q) = make(1.0, 1.0);
        let (pm, _, p) = make(0.0, 2.0);
        let (loss, _) = kl_loss(
            &q,
            &p,
            &KlConfig {
                scale: 1.0,
                balance: 0.8,
                free_nats: 1.0,
            },
        );
        assert!((loss.double_value(&[]) - 1.0).abs() < 1e-6);
        loss.backward();
        assert_eq!(qm.grad().double_value(&[0, 0]), 0.0);
        assert_eq!(pm.grad().double_value(&[0, 0]), 0.0);
        // P-CoRAL's setting: both sides get β·KL's gradient.
        let (qm, _, q) = make(1.0, 1.0);
        let (pm, _, p) = make(0.0, 2.0);
        let (loss, _) = kl_loss(&q, &p, &KlConfig::paper(CoralObjective::Predictive));
        loss.backward();
        assert!((qm.grad().double_value(&[0, 0]) - 0.001 * 0.25).abs() < 1e-9);
        assert!((pm.grad().double_value(&[0, 0]) + 0.001 * 0.25).abs() < 1e-9);
    }

    #[test]
    fn gradients_stay_with_their_owners() {
        let config = small();
        let mut agent = agent(&config, 1);
        let batch = batch(3);
        let (policy0, model0, critic0) = (
            snapshot(&agent.policy_vs),
            snapshot(&agent.model_vs),
            snapshot(agent.critic_vs().unwrap()),
        );
        tch::manual_seed(4);
        let (_, features) = agent.update_model(&batch).unwrap();
        let policy_changed = changed(&policy0, &agent.policy_vs);
        assert!(
            policy_changed
                .iter()
                .any(|n| n.starts_with("image_encoder."))
        );
        assert!(
            policy_changed
                .iter()
                .any(|n| n.starts_with("proprio_encoder."))
        );
        assert!(policy_changed.iter().any(|n| n.starts_with("rssm.")));
        assert!(
            policy_changed.iter().all(|n| is_representation(n)),
            "representation step changed {policy_changed:?}"
        );
        assert!(!changed(&model0, &agent.model_vs).is_empty());
        assert!(
            changed(&critic0, agent.critic_vs().unwrap()).is_empty(),
            "representation step changed the critics"
        );

        let (policy1, model1, critic1) = (
            snapshot(&agent.policy_vs),
            snapshot(&agent.model_vs),
            snapshot(agent.critic_vs().unwrap()),
        );
        let inputs = agent.sac_inputs(&batch, &features);
        agent.update_sac(&inputs).unwrap();
        let policy_changed = changed(&policy1, &agent.policy_vs);
        assert!(policy_changed.iter().any(|n| n.starts_with("actor.")));
        assert!(
            policy_changed.iter().all(|n| !is_representation(n)),
            "SAC step changed {policy_changed:?}"
        );
        assert!(
            changed(&model1, &agent.model_vs).is_empty(),
            "SAC step changed the model heads"
        );
        assert_eq!(
            changed(&critic1, agent.critic_vs().unwrap()).len(),
            agent.critic_vs().unwrap().variables().len()
        );
    }

    #[test]
    fn variants_build_their_networks() {
        let names = |vs: &VarStore| vs.variables().into_keys().collect::<Vec<_>>();
        let base = small();
        // V-CoRAL: contrastive image, reconstructed proprio.
        let v = agent(&base, 1);
        assert!(
            names(&v.model_vs)
                .iter()
                .any(|n| n.starts_with("image_nce."))
        );
        assert!(
            names(&v.model_vs)
                .iter()
                .any(|n| n.starts_with("proprio_decoder."))
        );
        assert!(
            !names(&v.model_vs)
                .iter()
                .any(|n| n.starts_with("image_decoder."))
        );
        // Reconstruction for both.
        let mut recon = base.clone();
        recon.image_loss = ModalityLoss::Reconstruction;
        let r = agent(&recon, 1);
        assert!(
            names(&r.model_vs)
                .iter()
                .any(|n| n.starts_with("image_decoder."))
        );
        assert!(!names(&r.model_vs).iter().any(|n| n.contains("nce")));
        // Same-Loss (contrastive both).
        let mut same = base.clone();
        same.proprio_loss = ModalityLoss::Contrastive;
        let s = agent(&same, 1);
        assert!(
            names(&s.model_vs)
                .iter()
                .any(|n| n.starts_with("proprio_nce."))
        );
        // Img-Only and Concat.
        let mut img = base.clone();
        img.network.modalities = vec![Modality::Image];
        let i = agent(&img, 1);
        assert!(
            !names(&i.policy_vs)
                .iter()
                .any(|n| n.starts_with("proprio_encoder."))
        );
        assert!(!names(&i.model_vs).iter().any(|n| n.starts_with("proprio")));
        let mut concat = img.clone();
        concat.network.concat_proprio = true;
        let mut c = agent(&concat, 1);
        assert!(names(&c.policy_vs).contains(&"actor_proprio_projection.weight".to_string()));
        assert!(names(c.critic_vs().unwrap()).contains(&"proprio_projection.weight".to_string()));
        // P-CoRAL and each variant runs an update with finite metrics.
        let mut p = base.clone();
        p.objective = CoralObjective::Predictive;
        for config in [&base, &recon, &same, &img, &p] {
            let mut a = agent(config, 2);
            let metrics = a.update_sequences(&batch(5)).unwrap();
            assert!(metrics.iter().all(|(_, v)| v.is_finite()), "{metrics:?}");
        }
        let metrics = c.update_sequences(&batch(5)).unwrap();
        assert!(metrics.iter().any(|(k, _)| *k == "losses/critic_loss"));
        assert_eq!(
            c.act(&ObsTensors {
                image: batch(6).frames.map(|f| f.select(1, 0)),
                proprio: Some(Tensor::zeros([4, 3], (Kind::Float, Device::Cpu))),
                state: None
            })
            .unwrap()
            .size(),
            vec![4, 2]
        );
        let transitions = crate::data::synthetic::random_batch(&dims(), 2, &[Modality::Proprio]);
        assert!(
            matches!(
                c.update(&Batch::Transitions(transitions)),
                Err(AgentError::WrongBatch(_))
            ),
            "transitions are refused"
        );
    }

    #[test]
    fn resume_equals_uninterrupted() {
        let config = small();
        let batches: Vec<SequenceBatch> = (0..4).map(|i| batch(60 + i)).collect();
        let mut straight = agent(&config, 9);
        batches
            .iter()
            .for_each(|b| drop(straight.update_sequences(b).unwrap()));
        let mut first = agent(&config, 9);
        batches[..2]
            .iter()
            .for_each(|b| drop(first.update_sequences(b).unwrap()));
        let dir = std::env::temp_dir().join(format!("mmrl-coral-resume-{}", std::process::id()));
        first.save(&dir).unwrap();
        drop(first);
        let mut resumed = agent(&config, 77);
        resumed.load(&dir).unwrap();
        assert_eq!(resumed.updates(), 2);
        batches[2..]
            .iter()
            .for_each(|b| drop(resumed.update_sequences(b).unwrap()));
        let all = |a: &CoralAgent| {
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
        let mut other_config = config.clone();
        other_config.network.rssm.deter_dim = 20;
        assert!(matches!(
            agent(&other_config, 1).load(&dir),
            Err(AgentError::Checkpoint { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
        let _ = std::fs::remove_dir_all(format!("{}.previous", dir.display()));
    }
}
