//! The learner's config: one serde type per concern, every field documented, defaults
//! equal to the MERL paper's values (Table 1, Appendix C). Presets live in
//! `learner/configs/*.toml`, each a full [`LearnerConfig`].

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::ConfigError;
use crate::config::network::{
    CoralNetworkConfig, FusionArchitecture, Modality, NetworkConfig, StdSchedule, VectorEncoderKind,
};

/// The whole learner config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Which agent trains, and its settings.
    pub agent: AgentConfig,
    /// The update loop around the agent: batches, publishing, checkpoints, metrics.
    pub run: RunConfig,
}

impl LearnerConfig {
    /// Reads and checks a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text).map_err(|err| match err {
            ConfigError::Parse { source, .. } => ConfigError::Parse {
                path: path.display().to_string(),
                source,
            },
            other => other,
        })
    }

    /// Parses and checks TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let config: LearnerConfig = toml::from_str(text).map_err(|source| ConfigError::Parse {
            path: "<text>".into(),
            source,
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Parses and checks the `[learner]` table of a run config (the launcher and the
    /// actors read the learner's section through this); an error names the full key.
    pub fn from_table(table: &toml::Table) -> Result<Self, ConfigError> {
        let config: LearnerConfig = super::parse_section("learner", table)
            .map_err(|err| Self::agent_key_error(table).unwrap_or(err))?;
        config.validate()?;
        Ok(config)
    }

    /// `[learner.agent]` parsed as its kind's struct: serde reads the `kind`-tagged enum
    /// through a buffer that loses the error's place, the struct alone names the key.
    fn agent_key_error(table: &toml::Table) -> Option<ConfigError> {
        let mut agent = table.get("agent")?.as_table()?.clone();
        let kind = agent.remove("kind")?;
        let section = "learner.agent";
        match kind.as_str()? {
            "merl" => super::parse_section::<MerlConfig>(section, &agent).err(),
            "sac_state" => super::parse_section::<SacConfig>(section, &agent).err(),
            "coral" => super::parse_section::<CoralConfig>(section, &agent).err(),
            _ => None,
        }
    }

    /// Checks what serde cannot.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |text: &str| Err(ConfigError::Invalid(text.to_string()));
        let (batch, n_step, gamma) = match &self.agent {
            AgentConfig::Merl(merl) => {
                if !(0.0..=1.0).contains(&merl.ddpg.tau) {
                    return invalid("agent.ddpg.tau must be in [0, 1]");
                }
                (merl.ddpg.batch_size, merl.ddpg.n_step, merl.ddpg.gamma)
            }
            AgentConfig::SacState(sac) => {
                sac.validate()?;
                (sac.batch_size, sac.n_step, sac.gamma)
            }
            AgentConfig::Coral(coral) => {
                coral.validate()?;
                let gamma = match coral.behavior {
                    CoralBehavior::Sac => coral.sac.gamma,
                    CoralBehavior::Imagination => coral.imagination.discount,
                };
                (coral.batch_size, 1, gamma)
            }
        };
        if batch == 0 || n_step == 0 {
            return invalid("batch_size and n_step must be at least 1");
        }
        if !(0.0..=1.0).contains(&gamma) {
            return invalid("gamma must be in [0, 1]");
        }
        if self.run.publish_every == 0 || self.run.metrics_every == 0 {
            return invalid("run.publish_every and run.metrics_every must be at least 1");
        }
        Ok(())
    }
}

/// The agent, tagged by `kind` (`merl` covers MERL, DrQ-v2 and DDPG-state through its
/// switches; `sac_state` is the SAC baseline).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
#[allow(clippy::large_enum_variant)] // read once per process; boxing would only add noise
pub enum AgentConfig {
    /// MERL-family DDPG (`learner/src/agents/merl.rs`).
    Merl(MerlConfig),
    /// State-based SAC (`learner/src/agents/sac.rs`).
    SacState(SacConfig),
    /// CoRAL: an RSSM representation with per-modality losses and SAC on its latent
    /// (`learner/src/agents/coral.rs`); trained on sub-sequences.
    Coral(CoralConfig),
}

impl Default for AgentConfig {
    fn default() -> Self {
        AgentConfig::Merl(MerlConfig::default())
    }
}

/// MERL: networks, DDPG, optimiser, augmentation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MerlConfig {
    /// Encoders, fusion and MLPs (shared with the actors).
    pub network: NetworkConfig,
    /// DDPG hyper-parameters.
    pub ddpg: DdpgConfig,
    /// Adam for actor and critic.
    pub optim: AdamConfig,
    /// Random-shift augmentation of the images.
    pub augmentation: AugmentationConfig,
}

/// DDPG with clipped double Q and n-step returns (MERL §4.2, Table 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DdpgConfig {
    /// Mini-batch size; paper: 256.
    pub batch_size: usize,
    /// n of the n-step return (asked of the replay); paper: 3.
    pub n_step: u32,
    /// Discount γ (asked of the replay, which returns the bootstrap discount γ^n·∏d);
    /// paper: 0.99.
    pub gamma: f32,
    /// Polyak rate of the target critic; paper: 0.01.
    pub tau: f64,
    /// Exploration σ over the run's agent steps (the replay's insert count, as DrQ-v2
    /// evaluates its schedule at `global_step`, its agent-step count), also used for the
    /// actor loss and target smoothing; MERL: fixed 0.2 (Table 1); DrQ-v2 (medium tasks):
    /// linear(1.0, 0.1, 500000).
    pub std_schedule: StdSchedule,
    /// Clip of the sampled noise; paper: 0.3.
    pub std_clip: f64,
    /// Whether the target critic also keeps an averaged copy of the critic fusion
    /// (DrQ-v2: yes, its target critic includes the trunk; MERL: no, it encodes o_{t+n}
    /// with the most recent fusion weights, §4.2).
    pub target_includes_fusion: bool,
}

impl Default for DdpgConfig {
    fn default() -> Self {
        DdpgConfig {
            batch_size: 256,
            n_step: 3,
            gamma: 0.99,
            tau: 0.01,
            std_schedule: StdSchedule::Fixed { std: 0.2 },
            std_clip: 0.3,
            target_includes_fusion: false,
        }
    }
}

/// Adam (PyTorch's formulation, reimplemented so its state can be checkpointed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    /// Learning rate of the critic (and encoders); paper: 1e-4.
    pub critic_lr: f64,
    /// Learning rate of the actor (and its fusion); paper: 1e-4.
    pub actor_lr: f64,
    /// β1; PyTorch default 0.9.
    pub beta1: f64,
    /// β2; PyTorch default 0.999.
    pub beta2: f64,
    /// ε; PyTorch default 1e-8.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            critic_lr: 1e-4,
            actor_lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Random-shift augmentation (§4.1).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentationConfig {
    /// Pixels of replicate padding, i.e. the largest shift (0 turns it off); DrQ-v2: 4
    /// (MERL names random shifts, §4.1, but not the pad).
    pub pad: i64,
}

impl Default for AugmentationConfig {
    fn default() -> Self {
        AugmentationConfig { pad: 4 }
    }
}

/// State-based SAC (Haarnoja et al. 2018b): the MERL paper's "SAC State" baseline
/// (`learner/configs/sac-state.toml`) and, with CoRAL's Table 3 heads on proprio alone,
/// CoRAL's ProprioSAC (`learner/configs/proprio-sac.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Modalities fed (concatenated) to actor and critics; SAC State: proprio and state;
    /// ProprioSAC: proprio.
    pub modalities: Vec<crate::config::network::Modality>,
    /// The actor's MLP (the one the actors build), and the critics' too unless
    /// `critic_mlp` is set; SAC paper: 2 hidden layers of 256, ReLU, no LayerNorm
    /// (`layers = 3`); CoRAL Table 3 (DMC): 3 × 1024 ELU (`layers = 4`).
    pub mlp: crate::config::network::MlpConfig,
    /// The twin critics' MLP; absent: `mlp`. CoRAL Table 3 (DMC): 3 × 1024 tanh.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub critic_mlp: Option<crate::config::network::MlpConfig>,
    /// Gradient-norm clip of the actor; absent: none (SAC paper); CoRAL Table 3: 10.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub actor_grad_clip: Option<f64>,
    /// Gradient-norm clip of the critics; absent: none (SAC paper); CoRAL Table 3: 100.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub critic_grad_clip: Option<f64>,
    /// Mini-batch size; 256.
    pub batch_size: usize,
    /// n of the n-step return; 1 as in SAC (the batch's bootstrap discount is used).
    pub n_step: u32,
    /// Discount γ; 0.99.
    pub gamma: f32,
    /// Polyak rate of the target critics; SAC paper: 0.005; CoRAL: 1 − decay 0.995 = 0.005.
    pub tau: f64,
    /// Learning rate of actor, critics and temperature; SAC paper: 3e-4; CoRAL's
    /// ProprioSAC: 3e-4 (Appendix C.1: Table 3's rates "reduced to the SAC default").
    pub lr: f64,
    /// Initial temperature α; 1.0; CoRAL Table 3 (DMC): 0.1.
    pub initial_temperature: f64,
    /// Target entropy per action dimension (the target is this × action size); −1 (SAC
    /// paper and CoRAL Table 3).
    pub target_entropy_per_dim: f64,
    /// Bounds of the policy's log σ; [−5, 2] as in CleanRL / SAC+AE.
    pub log_std_bounds: (f64, f64),
}

impl Default for SacConfig {
    fn default() -> Self {
        use crate::config::network::{MlpConfig, Modality};
        SacConfig {
            modalities: vec![Modality::Proprio, Modality::State],
            mlp: MlpConfig {
                hidden_dim: 256,
                layers: 3,
                layer_norm: false,
                ..MlpConfig::default()
            },
            critic_mlp: None,
            actor_grad_clip: None,
            critic_grad_clip: None,
            batch_size: 256,
            n_step: 1,
            gamma: 0.99,
            tau: 0.005,
            lr: 3e-4,
            initial_temperature: 1.0,
            target_entropy_per_dim: -1.0,
            log_std_bounds: (-5.0, 2.0),
        }
    }
}

impl SacConfig {
    /// The critics' MLP in force: `critic_mlp`, else `mlp`.
    pub fn effective_critic_mlp(&self) -> &crate::config::network::MlpConfig {
        self.critic_mlp.as_ref().unwrap_or(&self.mlp)
    }

    /// Checks what serde cannot.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |text: &str| Err(ConfigError::Invalid(text.to_string()));
        if !(0.0..=1.0).contains(&self.tau) {
            return invalid("agent.tau must be in [0, 1]");
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !positive(self.lr) || !positive(self.initial_temperature) {
            return invalid("agent.lr and agent.initial_temperature must be positive");
        }
        for (key, clip) in [
            ("agent.actor_grad_clip", self.actor_grad_clip),
            ("agent.critic_grad_clip", self.critic_grad_clip),
        ] {
            if clip.is_some_and(|c| !positive(c)) {
                return Err(ConfigError::Invalid(format!(
                    "{key} must be positive (leave it out for no clipping)"
                )));
            }
        }
        Ok(())
    }
}

/// Which objective trains the RSSM (CoRAL §3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum CoralObjective {
    /// V-CoRAL (equation 3): per-modality terms on the posterior state, KL balancing
    /// (0.8) with free nats (1).
    Variational,
    /// P-CoRAL (equation 4): per-modality terms predict one step ahead from the prior
    /// sample, KL scaled by β = 0.001.
    Predictive,
}

/// The self-supervised loss of one modality.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ModalityLoss {
    /// Gaussian likelihood with fixed variance 1 (image: the up-conv decoder on 64×64;
    /// proprio: a 3 × 400 MLP).
    Reconstruction,
    /// Symmetric InfoNCE with score `exp(ρ_o(e)ᵀ ρ_z(z) / λ)` over all `batch × length`
    /// pairs of the batch.
    Contrastive,
}

/// The KL term of the RSSM objective.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct KlConfig {
    /// Scale of the whole term; V-CoRAL 1; P-CoRAL 2β = 0.002 with balance 0.5, which
    /// gives both sides β·KL's gradient (β = 0.001, Appendix B.2).
    pub scale: f64,
    /// KL balancing α (DreamerV2): α·KL(sg(q) ‖ p) + (1 − α)·KL(q ‖ sg(p)); V-CoRAL 0.8,
    /// P-CoRAL 0.5 (no balancing).
    pub balance: f64,
    /// Free nats: each side is clipped from below at this many nats per step (DreamerV3's
    /// free bits) so no gradient flows below it; V-CoRAL 1, P-CoRAL 0.
    pub free_nats: f64,
}

impl KlConfig {
    /// The paper's KL settings for an objective (Appendix B.2).
    pub fn paper(objective: CoralObjective) -> Self {
        match objective {
            CoralObjective::Variational => KlConfig {
                scale: 1.0,
                balance: 0.8,
                free_nats: 1.0,
            },
            CoralObjective::Predictive => KlConfig {
                scale: 2.0 * 0.001,
                balance: 0.5,
                free_nats: 0.0,
            },
        }
    }
}

/// The InfoNCE score function's projections (Appendix B.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ContrastiveConfig {
    /// Dimension both projections map to; paper: 50.
    pub projection_dim: i64,
    /// Hidden layers of ρ_z (the latent-state projection); paper: 2.
    pub state_layers: usize,
    /// Units of ρ_z; paper: 256.
    pub state_hidden_dim: i64,
    /// Initial value of the learnable λ dividing the scores; 1.
    pub initial_temperature: f64,
}

impl Default for ContrastiveConfig {
    fn default() -> Self {
        ContrastiveConfig {
            projection_dim: 50,
            state_layers: 2,
            state_hidden_dim: 256,
            initial_temperature: 1.0,
        }
    }
}

/// Decoders and the reward head (Appendix B.1, B.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CoralHeadsConfig {
    /// Hidden layers of the proprio decoder; paper (DMC): 3.
    pub proprio_decoder_layers: usize,
    /// Units of the proprio decoder; paper (DMC): 400.
    pub proprio_decoder_hidden_dim: i64,
    /// Hidden layers of the reward predictor; paper (model-free): 2.
    pub reward_layers: usize,
    /// Units of the reward predictor; paper (model-free): 128.
    pub reward_hidden_dim: i64,
}

impl Default for CoralHeadsConfig {
    fn default() -> Self {
        CoralHeadsConfig {
            proprio_decoder_layers: 3,
            proprio_decoder_hidden_dim: 400,
            reward_layers: 2,
            reward_hidden_dim: 128,
        }
    }
}

/// Adam of the representation (Appendix B.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CoralModelOptimConfig {
    /// Learning rate; paper: 3e-4.
    pub lr: f64,
    /// β1; the paper lists 0.99.
    pub beta1: f64,
    /// β2; the paper lists 0.9.
    pub beta2: f64,
    /// ε; paper: 1e-8.
    pub eps: f64,
    /// Gradient norm clip; paper: 10.
    pub grad_clip: f64,
}

impl Default for CoralModelOptimConfig {
    fn default() -> Self {
        CoralModelOptimConfig {
            lr: 3e-4,
            beta1: 0.99,
            beta2: 0.9,
            eps: 1e-8,
            grad_clip: 10.0,
        }
    }
}

/// SAC on `[h_t, mean of s_t]` (Table 3, DMC column).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CoralSacConfig {
    /// The twin critics; paper: 3 × 1024, tanh.
    pub critic: crate::config::network::HeadConfig,
    /// Discount γ; paper: 0.99.
    pub gamma: f32,
    /// Polyak rate of the target critics, 1 − decay; paper decay 0.995.
    pub tau: f64,
    /// Actor learning rate; paper: 1e-3.
    pub actor_lr: f64,
    /// Critic learning rate; paper: 1e-3.
    pub critic_lr: f64,
    /// Temperature learning rate; paper: 1e-3.
    pub alpha_lr: f64,
    /// Actor gradient norm clip; paper: 10.
    pub actor_grad_clip: f64,
    /// Critic gradient norm clip; paper: 100.
    pub critic_grad_clip: f64,
    /// Initial temperature α; paper: 0.1.
    pub initial_temperature: f64,
    /// Target entropy per action dimension (× |A|); paper: −1.
    pub target_entropy_per_dim: f64,
}

impl Default for CoralSacConfig {
    fn default() -> Self {
        CoralSacConfig {
            critic: crate::config::network::HeadConfig {
                activation: crate::config::network::Activation::Tanh,
                ..Default::default()
            },
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 1e-3,
            actor_grad_clip: 10.0,
            critic_grad_clip: 100.0,
            initial_temperature: 0.1,
            target_entropy_per_dim: -1.0,
        }
    }
}

/// What trains the policy on the representation.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum CoralBehavior {
    /// Model-free: SAC on `[h_t, mean of s_t]` of the replayed sequences (Appendix B.3).
    #[default]
    Sac,
    /// Model-based: latent imagination (Dreamer; Appendix B.4) — an actor trained by
    /// backpropagating λ-returns through the RSSM's prior dynamics and a value net
    /// regressing them (`learner/src/agents/coral_imagination.rs`).
    Imagination,
}

/// Latent imagination (Table 4; Hafner et al. 2020, 2021, 2023). The actor is the
/// published `network.actor` head (3 × 300 ELU in the model-based presets); the value net
/// and its slow copy are the learner's own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ImaginationConfig {
    /// Imagined steps from every posterior state of the batch; paper: 15.
    pub horizon: usize,
    /// λ of the λ-returns; paper: 0.95.
    pub lambda: f64,
    /// Discount γ of the imagined rewards (constant: no continuation predictor); paper:
    /// 0.99.
    pub discount: f32,
    /// The value MLP on `[h_t, mean of s_t]`; paper: 3 × 300, ELU.
    pub value: crate::config::network::HeadConfig,
    /// Adam learning rate of the actor; paper: 8e-5.
    pub actor_lr: f64,
    /// Adam learning rate of the value net; paper: 8e-5.
    pub value_lr: f64,
    /// Actor gradient norm clip; paper: 100.
    pub actor_grad_clip: f64,
    /// Value gradient norm clip; paper: 100.
    pub value_grad_clip: f64,
    /// Decay of the slow value net, an exponential moving average of the value net:
    /// `slow ← decay·slow + (1 − decay)·value`; paper: 0.98.
    pub slow_value_decay: f64,
    /// Update the slow value net every this many updates; paper: 1.
    pub slow_value_update_every: u64,
    /// Weight of the value loss's pull towards the slow value's prediction (DreamerV3's
    /// regulariser); paper: 1.
    pub slow_value_regularizer: f64,
    /// Bootstrap the λ-returns with the slow value net (the slow target, as DreamerV2);
    /// false bootstraps with the value net itself (DreamerV3's default). The paper names a
    /// slow value but not which net bootstraps; true.
    pub slow_value_target: bool,
    /// Weight of the policy entropy bonus in the actor loss (a one-sample estimate,
    /// `−log π`); the paper lists none (Dreamer v1: none, DreamerV2: 1e-4): 0.
    pub actor_entropy: f64,
    /// σ of the Gaussian noise the actors add to `tanh(mean)` when collecting (clipped to
    /// [−1, 1]); paper: a constant 0.3.
    pub exploration_std: f64,
}

impl Default for ImaginationConfig {
    fn default() -> Self {
        ImaginationConfig {
            horizon: 15,
            lambda: 0.95,
            discount: 0.99,
            value: crate::config::network::HeadConfig {
                layers: 3,
                hidden_dim: 300,
                ..Default::default()
            },
            actor_lr: 8e-5,
            value_lr: 8e-5,
            actor_grad_clip: 100.0,
            value_grad_clip: 100.0,
            slow_value_decay: 0.98,
            slow_value_update_every: 1,
            slow_value_regularizer: 1.0,
            slow_value_target: true,
            actor_entropy: 0.0,
            exploration_std: 0.3,
        }
    }
}

impl ImaginationConfig {
    /// Checks what serde cannot.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |text: &str| Err(ConfigError::Invalid(text.to_string()));
        if self.horizon == 0 {
            return invalid("agent.imagination.horizon must be at least 1");
        }
        if !(0.0..=1.0).contains(&self.lambda) {
            return invalid("agent.imagination.lambda must be in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.discount) {
            return invalid("agent.imagination.discount must be in [0, 1]");
        }
        if self.value.layers == 0 || self.value.hidden_dim <= 0 {
            return invalid("agent.imagination.value: layers and hidden_dim must be positive");
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !positive(self.actor_lr) || !positive(self.value_lr) {
            return invalid("agent.imagination.actor_lr and value_lr must be positive");
        }
        if !positive(self.actor_grad_clip) || !positive(self.value_grad_clip) {
            return invalid(
                "agent.imagination.actor_grad_clip and value_grad_clip must be positive",
            );
        }
        if !(0.0..=1.0).contains(&self.slow_value_decay) {
            return invalid("agent.imagination.slow_value_decay must be in [0, 1]");
        }
        if self.slow_value_update_every == 0 {
            return invalid("agent.imagination.slow_value_update_every must be at least 1");
        }
        if !(self.slow_value_regularizer.is_finite() && self.slow_value_regularizer >= 0.0) {
            return invalid("agent.imagination.slow_value_regularizer must be at least 0");
        }
        if !(self.actor_entropy.is_finite() && self.actor_entropy >= 0.0) {
            return invalid("agent.imagination.actor_entropy must be at least 0");
        }
        if !(self.exploration_std.is_finite() && self.exploration_std >= 0.0) {
            return invalid("agent.imagination.exploration_std must be finite and at least 0");
        }
        Ok(())
    }
}

/// CoRAL (model-free). The paper's variants are these switches:
/// V-CoRAL `objective = variational`, `image_loss = contrastive`,
/// `proprio_loss = reconstruction`; P-CoRAL the same with `objective = predictive`;
/// Same-Loss `proprio_loss = contrastive`; reconstruction for both (Dreamer-like)
/// `image_loss = proprio_loss = reconstruction`; Img-Only `network.modalities = [image]`;
/// Concat Img-Only plus `network.concat_proprio = true`. `behavior = imagination` makes
/// any of them (but Concat) the model-based agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CoralConfig {
    /// Encoders, RSSM and actor (shared with the actors).
    pub network: crate::config::network::CoralNetworkConfig,
    /// V-CoRAL or P-CoRAL.
    pub objective: CoralObjective,
    /// The image's loss; CoRAL: contrastive.
    pub image_loss: ModalityLoss,
    /// The proprio's loss; CoRAL: reconstruction.
    pub proprio_loss: ModalityLoss,
    /// The KL term; absent: the paper's setting for the objective ([`KlConfig::paper`]).
    pub kl: Option<KlConfig>,
    /// InfoNCE projections.
    pub contrastive: ContrastiveConfig,
    /// Decoders and reward head.
    pub heads: CoralHeadsConfig,
    /// Adam of the representation.
    pub model_optim: CoralModelOptimConfig,
    /// SAC on the latent.
    pub sac: CoralSacConfig,
    /// Model-free SAC (`sac`) or model-based latent imagination (`imagination`); the
    /// actor processes read it to pick their exploration.
    pub behavior: CoralBehavior,
    /// Latent imagination (used when `behavior = imagination`).
    pub imagination: ImaginationConfig,
    /// Sub-sequences per batch; paper: 32 (model-free), 50 (model-based).
    pub batch_size: usize,
    /// Length of each sub-sequence; paper: 32 (model-free), 50 (model-based).
    pub sequence_len: usize,
}

impl Default for CoralConfig {
    fn default() -> Self {
        CoralConfig {
            network: Default::default(),
            objective: CoralObjective::Variational,
            image_loss: ModalityLoss::Contrastive,
            proprio_loss: ModalityLoss::Reconstruction,
            kl: None,
            contrastive: ContrastiveConfig::default(),
            heads: CoralHeadsConfig::default(),
            model_optim: CoralModelOptimConfig::default(),
            sac: CoralSacConfig::default(),
            behavior: CoralBehavior::Sac,
            imagination: ImaginationConfig::default(),
            batch_size: 32,
            sequence_len: 32,
        }
    }
}

impl CoralConfig {
    /// The KL settings in force.
    pub fn kl(&self) -> KlConfig {
        self.kl
            .clone()
            .unwrap_or_else(|| KlConfig::paper(self.objective))
    }

    /// Checks what serde cannot.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |text: &str| Err(ConfigError::Invalid(text.to_string()));
        self.network
            .validate()
            .map_err(|e| ConfigError::Invalid(format!("agent.network: {e}")))?;
        if self.sequence_len < 2 {
            return invalid(
                "agent.sequence_len must be at least 2 (SAC learns from steps t → t+1)",
            );
        }
        let kl = self.kl();
        if !(0.0..=1.0).contains(&kl.balance) || kl.scale < 0.0 || kl.free_nats < 0.0 {
            return invalid("agent.kl: balance in [0, 1], scale and free_nats at least 0");
        }
        if !(0.0..=1.0).contains(&self.sac.tau) {
            return invalid("agent.sac.tau must be in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.sac.gamma) {
            return invalid("agent.sac.gamma must be in [0, 1]");
        }
        if self.contrastive.initial_temperature <= 0.0 {
            return invalid("agent.contrastive.initial_temperature must be positive");
        }
        if self.behavior == CoralBehavior::Imagination {
            self.imagination.validate()?;
            if self.network.concat_proprio {
                return invalid(
                    "agent.network.concat_proprio does not work with behavior = imagination: \
                     imagined states have no proprio to append (the paper leaves Concat out of \
                     the model-based agents)",
                );
            }
        }
        Ok(())
    }
}

/// The loop around the agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Seed of the networks' initialisation and of every update's noise.
    pub seed: u64,
    /// `auto` (CUDA when available), `cpu` or `cuda:N`.
    pub device: String,
    /// libtorch intra-op threads on CPU; 0 leaves libtorch's default.
    pub threads: i32,
    /// Publish actor weights every this many updates.
    pub publish_every: u64,
    /// Write a checkpoint every this many updates (0: only on shutdown).
    pub checkpoint_every: u64,
    /// Also keep a checkpoint every this many updates for good, as
    /// `checkpoints/updates-<N>` (for `mmrl eval RUN_DIR --checkpoint N`); 0 keeps only
    /// `latest` and `latest.previous`. Each kept one costs a checkpoint's size on disk.
    pub keep_checkpoint_every: u64,
    /// Write one `metrics.csv` row per this many updates.
    pub metrics_every: u64,
    /// Stop after this many updates (0: run until told to stop).
    pub max_updates: u64,
    /// Updates per inserted step. Enforced by the replay's rate limiter, not here: the
    /// launcher gives the replay `samples_per_insert = updates_per_step × batch_size`,
    /// and the replay holds sample requests that would exceed it. MERL: one update per
    /// agent step, 1.0; DrQ-v2: one every 2 agent steps (`update_every_steps = 2`), 0.5.
    pub updates_per_step: f64,
    /// How long one sample request may wait in the rate limiter, ms.
    pub sample_timeout_ms: u32,
    /// Sample requests kept in flight to the replay, so that the next batches are
    /// assembled, copied and parsed while the current one trains. The launcher sets it to
    /// the run's `replay.prefetch` (both default to `mmrl_shared::wire::DEFAULT_PREFETCH`).
    pub prefetch: usize,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            seed: 1,
            device: "auto".into(),
            threads: 0,
            publish_every: 100,
            checkpoint_every: 10_000,
            keep_checkpoint_every: 0,
            metrics_every: 100,
            max_updates: 0,
            updates_per_step: 1.0,
            sample_timeout_ms: 10_000,
            prefetch: crate::wire::DEFAULT_PREFETCH,
        }
    }
}

/// The kind of batch an agent trains on, with its kind's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SampleKind {
    /// n-step transitions: the replay sums `n_step` rewards discounted by `gamma`.
    Transitions {
        /// n of the n-step return.
        n_step: u32,
        /// Discount γ of the return and of the bootstrap weight.
        gamma: f32,
    },
    /// Sub-sequences of `len` steps of one episode each.
    Sequences {
        /// Steps per sub-sequence.
        len: usize,
    },
}

/// What an agent samples: the learner asks the replay for exactly this.
#[derive(Debug, Clone, PartialEq)]
pub struct Sampling {
    /// Items (transitions or sub-sequences) per batch.
    pub batch: usize,
    /// Transitions or sub-sequences.
    pub kind: SampleKind,
    /// The modalities the agent reads (a batch must carry them).
    pub modalities: Vec<Modality>,
}

impl Sampling {
    /// The replay's n-step window for this sampling: `n_step` for transitions, 1 for
    /// sub-sequences (every step is sampleable at once).
    pub fn n_step(&self) -> u32 {
        match self.kind {
            SampleKind::Transitions { n_step, .. } => n_step,
            SampleKind::Sequences { .. } => 1,
        }
    }
}

/// How a feedforward policy explores while it collects data.
#[derive(Debug, Clone, PartialEq)]
pub enum Exploration {
    /// MERL / DrQ-v2 / DDPG: the deterministic action plus Gaussian noise of the σ
    /// schedule (`agent.ddpg.std_schedule`), clipped to [-1, 1].
    Noise(StdSchedule),
    /// SAC: the network's 2|A| outputs are `tanh(μ)` and `tanh(raw log σ)`; the action is
    /// `tanh(μ + σ ε)` with log σ mapped into `log_std_bounds`.
    TanhGaussian {
        /// `agent.log_std_bounds`.
        log_std_bounds: (f64, f64),
    },
}

/// How a CoRAL policy collects data (from `agent.behavior`).
#[derive(Debug, Clone, PartialEq)]
pub enum CoralExploration {
    /// Model-free SAC (`behavior` absent or `"sac"`): sample the actor's tanh-Gaussian.
    Sac,
    /// Model-based latent imagination (`behavior = "imagination"`): `tanh(mean)` plus
    /// Gaussian noise, clipped to [-1, 1].
    Imagination {
        /// `agent.imagination.exploration_std`; paper: 0.3.
        exploration_std: f64,
    },
}

/// What an actor needs of a CoRAL agent: its network and how it explores.
#[derive(Debug, Clone, PartialEq)]
pub struct CoralPolicyConfig {
    /// `agent.network`: encoders, RSSM, Concat projection, actor head.
    pub network: CoralNetworkConfig,
    /// How it explores while collecting.
    pub exploration: CoralExploration,
}

/// What an actor needs of the agent to act: the policy network it builds (the same one
/// the learner trains and publishes) and how that explores.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyConfig {
    /// A feedforward `PolicyNet` on frame stacks (MERL family, `sac_state`).
    Feedforward {
        /// The policy network.
        network: NetworkConfig,
        /// How it explores.
        exploration: Exploration,
    },
    /// CoRAL: the RSSM filter on single frames and the actor head on its state.
    Coral(CoralPolicyConfig),
}

impl MerlConfig {
    /// What MERL samples: `ddpg.batch_size` n-step transitions of its modalities.
    pub fn sampling(&self) -> Sampling {
        Sampling {
            batch: self.ddpg.batch_size,
            kind: SampleKind::Transitions {
                n_step: self.ddpg.n_step,
                gamma: self.ddpg.gamma,
            },
            modalities: self.network.modalities.clone(),
        }
    }
}

impl SacConfig {
    /// What SAC samples: `batch_size` n-step transitions of its modalities.
    pub fn sampling(&self) -> Sampling {
        Sampling {
            batch: self.batch_size,
            kind: SampleKind::Transitions {
                n_step: self.n_step,
                gamma: self.gamma,
            },
            modalities: self.modalities.clone(),
        }
    }

    /// The policy network SAC trains and the actors run: its modalities, identity
    /// encoders, no fusion, `mlp`.
    pub fn policy_network(&self) -> NetworkConfig {
        let mut network = NetworkConfig {
            modalities: self.modalities.clone(),
            mlp: self.mlp.clone(),
            ..Default::default()
        };
        network.vector_encoder.kind = VectorEncoderKind::Identity;
        network.fusion.architecture = FusionArchitecture::None;
        network
    }
}

impl CoralConfig {
    /// What CoRAL samples: `batch_size` sub-sequences of `sequence_len` steps of the
    /// modalities it observes.
    pub fn sampling(&self) -> Sampling {
        Sampling {
            batch: self.batch_size,
            kind: SampleKind::Sequences {
                len: self.sequence_len,
            },
            modalities: self.network.observed_modalities(),
        }
    }

    /// How the actors collect for this agent.
    pub fn exploration(&self) -> CoralExploration {
        match self.behavior {
            CoralBehavior::Sac => CoralExploration::Sac,
            CoralBehavior::Imagination => CoralExploration::Imagination {
                exploration_std: self.imagination.exploration_std,
            },
        }
    }
}

impl AgentConfig {
    /// `kind` as written in the config.
    pub fn kind(&self) -> &'static str {
        match self {
            AgentConfig::Merl(_) => "merl",
            AgentConfig::SacState(_) => "sac_state",
            AgentConfig::Coral(_) => "coral",
        }
    }

    /// What the agent samples (the learner's requests, the launcher's replay settings).
    pub fn sampling(&self) -> Sampling {
        match self {
            AgentConfig::Merl(merl) => merl.sampling(),
            AgentConfig::SacState(sac) => sac.sampling(),
            AgentConfig::Coral(coral) => coral.sampling(),
        }
    }

    /// The policy the actors build and how it explores.
    pub fn policy(&self) -> PolicyConfig {
        match self {
            AgentConfig::Merl(merl) => PolicyConfig::Feedforward {
                network: merl.network.clone(),
                exploration: Exploration::Noise(merl.ddpg.std_schedule),
            },
            AgentConfig::SacState(sac) => PolicyConfig::Feedforward {
                network: sac.policy_network(),
                exploration: Exploration::TanhGaussian {
                    log_std_bounds: sac.log_std_bounds,
                },
            },
            AgentConfig::Coral(coral) => PolicyConfig::Coral(CoralPolicyConfig {
                network: coral.network.clone(),
                exploration: coral.exploration(),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::network::{FusionArchitecture, Modality};

    fn preset(name: &str) -> LearnerConfig {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../learner/configs")
            .join(format!("{name}.toml"));
        LearnerConfig::from_file(&path).unwrap_or_else(|err| panic!("{name}: {err}"))
    }

    #[test]
    fn defaults_are_the_paper_values() {
        let AgentConfig::Merl(merl) = LearnerConfig::default().agent else {
            panic!("default agent")
        };
        assert_eq!(merl.ddpg.batch_size, 256);
        assert_eq!(merl.ddpg.n_step, 3);
        assert_eq!(merl.ddpg.tau, 0.01);
        assert_eq!(merl.optim.critic_lr, 1e-4);
        assert_eq!(merl.ddpg.std_clip, 0.3);
        assert_eq!(merl.network.fusion.latent_dim, 128);
        assert_eq!(merl.augmentation.pad, 4);
    }

    #[test]
    fn presets_parse_and_name_their_baselines() {
        let AgentConfig::Merl(merl) = preset("merl").agent else {
            panic!("merl")
        };
        assert_eq!(merl, MerlConfig::default());
        let AgentConfig::Merl(drq) = preset("drqv2").agent else {
            panic!("drqv2")
        };
        assert_eq!(drq.network.modalities, vec![Modality::Image]);
        assert!(matches!(drq.ddpg.std_schedule, StdSchedule::Linear { .. }));
        let AgentConfig::Merl(ddpg) = preset("ddpg-state").agent else {
            panic!("ddpg")
        };
        assert_eq!(ddpg.network.fusion.architecture, FusionArchitecture::None);
        assert!(!ddpg.network.modalities.contains(&Modality::Image));
        assert!(matches!(
            preset("sac-state").agent,
            AgentConfig::SacState(_)
        ));
        let AgentConfig::Merl(cpu) = preset("merl-cpu").agent else {
            panic!("cpu")
        };
        assert!(cpu.network.mlp.hidden_dim <= 256);
    }

    #[test]
    fn coral_presets_and_defaults() {
        let AgentConfig::Coral(coral) = preset("coral").agent else {
            panic!("coral")
        };
        assert_eq!(
            coral,
            CoralConfig::default(),
            "the preset spells out the paper's values"
        );
        assert_eq!((coral.batch_size, coral.sequence_len), (32, 32));
        assert_eq!(coral.network.rssm.deter_dim, 200);
        assert_eq!(
            coral.kl(),
            KlConfig {
                scale: 1.0,
                balance: 0.8,
                free_nats: 1.0
            }
        );
        let predictive = CoralConfig {
            objective: CoralObjective::Predictive,
            ..coral.clone()
        };
        assert_eq!(
            predictive.kl().scale * predictive.kl().balance,
            0.001,
            "β = 0.001"
        );
        let AgentConfig::Coral(cpu) = preset("coral-cpu").agent else {
            panic!("coral-cpu")
        };
        assert!(cpu.network.rssm.deter_dim < 200 && cpu.network.encoder.conv_depth < 32);
        let err =
            LearnerConfig::from_toml("[agent]\nkind = \"coral\"\nsequence_len = 1\n").unwrap_err();
        assert!(err.to_string().contains("sequence_len"), "{err}");
        let err = LearnerConfig::from_toml(
            "[agent]\nkind = \"coral\"\n[agent.network]\nconcat_proprio = true\n",
        )
        .unwrap_err();
        assert!(err.to_string().contains("concat_proprio"), "{err}");
    }

    #[test]
    fn coral_imagination_presets_and_validation() {
        let AgentConfig::Coral(mb) = preset("coral-imagination").agent else {
            panic!("coral-imagination")
        };
        assert_eq!(mb.behavior, CoralBehavior::Imagination);
        assert_eq!(
            mb.imagination,
            ImaginationConfig::default(),
            "the preset spells out Table 4"
        );
        assert_eq!(
            (
                mb.imagination.horizon,
                mb.imagination.lambda,
                mb.imagination.exploration_std
            ),
            (15, 0.95, 0.3)
        );
        assert_eq!(
            (mb.imagination.value.layers, mb.imagination.value.hidden_dim),
            (3, 300)
        );
        assert_eq!(
            (mb.network.actor.layers, mb.network.actor.hidden_dim),
            (3, 300)
        );
        assert_eq!(
            (mb.heads.reward_layers, mb.heads.reward_hidden_dim),
            (3, 300)
        );
        assert_eq!((mb.batch_size, mb.sequence_len), (50, 50));
        let representation = CoralConfig {
            behavior: CoralBehavior::Sac,
            imagination: ImaginationConfig::default(),
            heads: CoralHeadsConfig::default(),
            network: CoralConfig::default().network,
            batch_size: 32,
            sequence_len: 32,
            ..mb.clone()
        };
        assert_eq!(
            representation,
            CoralConfig::default(),
            "the same representation as coral.toml"
        );
        let AgentConfig::Coral(cpu) = preset("coral-imagination-cpu").agent else {
            panic!("cpu")
        };
        assert_eq!(cpu.behavior, CoralBehavior::Imagination);
        assert!(cpu.network.rssm.deter_dim < 200 && cpu.imagination.value.hidden_dim < 300);
        assert_eq!(
            CoralConfig::default().behavior,
            CoralBehavior::Sac,
            "model-free by default"
        );
        for (key, value) in [
            ("horizon", "0"),
            ("lambda", "1.5"),
            ("discount", "-0.1"),
            ("actor_lr", "0.0"),
            ("value_grad_clip", "-1.0"),
            ("slow_value_decay", "2.0"),
            ("slow_value_update_every", "0"),
            ("exploration_std", "-0.3"),
        ] {
            let text = format!(
                "[agent]\nkind = \"coral\"\nbehavior = \"imagination\"\n[agent.imagination]\n{key} = {value}\n"
            );
            let err = LearnerConfig::from_toml(&text).unwrap_err();
            assert!(err.to_string().contains(key), "{key}: {err}");
        }
        let err = LearnerConfig::from_toml(
            "[agent]\nkind = \"coral\"\n[agent.imagination]\nhorizn = 3\n",
        )
        .unwrap_err();
        assert!(err.to_string().contains("horizn"), "{err}");
        let concat = "[agent]\nkind = \"coral\"\nbehavior = \"imagination\"\n[agent.network]\nmodalities = [\"image\"]\nconcat_proprio = true\n";
        let err = LearnerConfig::from_toml(concat).unwrap_err();
        assert!(
            err.to_string().contains("concat_proprio") && err.to_string().contains("imagination"),
            "{err}"
        );
        assert!(
            LearnerConfig::from_toml(&concat.replace("imagination", "sac")).is_ok(),
            "Concat stays for SAC"
        );
    }

    #[test]
    fn bad_configs_are_refused_with_the_field_named() {
        let err =
            LearnerConfig::from_toml("[agent]\nkind = \"merl\"\n[agent.ddpg]\nbatchsize = 3\n")
                .unwrap_err();
        assert!(err.to_string().contains("batchsize"), "{err}");
        let err = LearnerConfig::from_toml("[agent]\nkind = \"merl\"\n[agent.ddpg]\ntau = 2.0\n")
            .unwrap_err();
        assert!(err.to_string().contains("tau"), "{err}");
    }

    /// The `[learner]` section of a run config in `deploy/configs/`, as the learner reads it,
    /// and the whole file as a table.
    fn deploy(name: &str) -> (LearnerConfig, toml::Table) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../deploy/configs")
            .join(format!("{name}.toml"));
        let text = std::fs::read_to_string(&path).unwrap_or_else(|err| panic!("{name}: {err}"));
        let table: toml::Table =
            toml::from_str(&text).unwrap_or_else(|err| panic!("{name}: {err}"));
        let learner = table
            .get("learner")
            .unwrap_or_else(|| panic!("{name}: no [learner]"));
        let config = LearnerConfig::from_toml(&toml::to_string(learner).unwrap())
            .unwrap_or_else(|err| panic!("{name}: {err}"));
        (config, table)
    }

    fn get<'a>(table: &'a toml::Table, path: &str) -> &'a toml::Value {
        let mut parts = path.split('.');
        let first = table
            .get(parts.next().unwrap())
            .unwrap_or_else(|| panic!("no {path}"));
        parts
            .try_fold(first, |v, key| v.get(key))
            .unwrap_or_else(|| panic!("no {path}"))
    }

    fn merl(config: &LearnerConfig) -> &MerlConfig {
        match &config.agent {
            AgentConfig::Merl(merl) => merl,
            other => panic!("not merl: {other:?}"),
        }
    }

    #[test]
    fn deploy_configs_are_their_learner_presets() {
        // One definition each: the deploy config's [learner] is the learner preset.
        for (run, preset_name) in [
            ("drqv2-dmc", "drqv2"),
            ("ddpg-state-dmc", "ddpg-state"),
            ("sac-proprio-coral", "proprio-sac"),
        ] {
            let (config, _) = deploy(run);
            let preset = preset(preset_name);
            assert_eq!(
                config.agent, preset.agent,
                "{run}.toml [learner.agent] vs learner/configs/{preset_name}.toml"
            );
            assert_eq!(
                config.run.updates_per_step, preset.run.updates_per_step,
                "{run}: updates_per_step"
            );
        }
    }

    #[test]
    fn drqv2_is_drqv2s_reference_code() {
        let (config, run) = deploy("drqv2-dmc");
        let drq = merl(&config);
        let network = &drq.network;
        assert_eq!(network.modalities, vec![Modality::Image]);
        assert_eq!(
            (
                network.image_encoder.conv_layers,
                network.image_encoder.channels
            ),
            (4, 32)
        );
        // Actor and critic each their own trunk Linear → LayerNorm → tanh of 50.
        assert_eq!(network.fusion.architecture, FusionArchitecture::Decoupled);
        assert_eq!(network.fusion.latent_dim, 50);
        assert!(network.fusion.layer_norm && network.fusion.tanh);
        // Target critic = a copy of the whole critic, trunk included.
        assert!(drq.ddpg.target_includes_fusion);
        // 2 hidden ReLU layers of 1024, no LayerNorm.
        assert_eq!(
            (
                network.mlp.hidden_dim,
                network.mlp.layers,
                network.mlp.layer_norm
            ),
            (1024, 3, false)
        );
        assert_eq!(
            network.mlp.activation,
            crate::config::network::Activation::Relu
        );
        assert_eq!((drq.optim.critic_lr, drq.optim.actor_lr), (1e-4, 1e-4));
        assert_eq!(
            (
                drq.ddpg.batch_size,
                drq.ddpg.n_step,
                drq.ddpg.gamma,
                drq.ddpg.tau
            ),
            (256, 3, 0.99, 0.01)
        );
        assert_eq!(
            drq.ddpg.std_schedule,
            StdSchedule::Linear {
                initial: 1.0,
                final_std: 0.1,
                duration: 500_000
            },
            "medium"
        );
        assert_eq!(drq.ddpg.std_clip, 0.3);
        assert_eq!(drq.augmentation.pad, 4);
        assert_eq!(config.run.updates_per_step, 0.5, "update_every_steps = 2");
        // The run: action repeat 2, frame stack 3, 84×84, seed frames 4000, 2000 exploration steps.
        assert_eq!(
            get(&run, "env.wrappers.action_repeat").as_integer(),
            Some(2)
        );
        assert_eq!(get(&run, "env.wrappers.frame_stack").as_integer(), Some(3));
        assert_eq!(get(&run, "env.dmc.render.height").as_integer(), Some(84));
        assert_eq!(get(&run, "env.dmc.render.width").as_integer(), Some(84));
        assert_eq!(
            get(&run, "replay.rate_limiter.min_size_to_sample").as_integer(),
            Some(4000 / 2)
        );
        assert_eq!(
            get(&run, "actor.exploration_steps").as_integer(),
            Some(2000)
        );
        assert_eq!(get(&run, "replay.capacity").as_integer(), Some(1_000_000));

        // Humanoid: DrQ-v2's hard group with lr 8e-5 and feature_dim 100, nothing else.
        let (humanoid, humanoid_run) = deploy("drqv2-humanoid");
        let mut want = drq.clone();
        want.network.fusion.latent_dim = 100;
        want.optim.critic_lr = 8e-5;
        want.optim.actor_lr = 8e-5;
        want.ddpg.std_schedule = StdSchedule::Linear {
            initial: 1.0,
            final_std: 0.1,
            duration: 2_000_000,
        };
        assert_eq!(merl(&humanoid), &want);
        assert_eq!(humanoid.run, config.run);
        assert_eq!(
            get(&humanoid_run, "env.task").as_str(),
            Some("dmc/humanoid-walk")
        );
        for key in ["env.wrappers", "env.dmc", "actor", "replay", "eval"] {
            assert_eq!(
                get(&humanoid_run, key),
                get(&run, key),
                "drqv2-humanoid [{key}]"
            );
        }
    }

    #[test]
    fn ddpg_state_is_plain_and_its_layernorm_variant_is_named() {
        let (plain, plain_run) = deploy("ddpg-state-dmc");
        let ddpg = merl(&plain);
        assert_eq!(
            ddpg.network.modalities,
            vec![Modality::Proprio, Modality::State]
        );
        assert_eq!(
            ddpg.network.fusion.architecture,
            FusionArchitecture::None,
            "state → MLP, no fusion"
        );
        assert!(!ddpg.network.mlp.layer_norm, "no LayerNorm");
        assert_eq!(
            ddpg.network.vector_encoder.kind,
            crate::config::network::VectorEncoderKind::Identity
        );
        assert_eq!(ddpg.ddpg.std_schedule, StdSchedule::Fixed { std: 0.2 });
        let (ln, ln_run) = deploy("ddpg-state-ln-dmc");
        let mut want = ddpg.clone();
        want.network.mlp.layer_norm = true;
        assert_eq!(
            merl(&ln),
            &want,
            "Appendix E: the same baseline with LayerNorm MLPs"
        );
        assert_eq!(ln.run, plain.run);
        for key in ["run", "env", "actor", "replay", "eval"] {
            assert_eq!(
                get(&ln_run, key),
                get(&plain_run, key),
                "ddpg-state-ln-dmc [{key}]"
            );
        }
    }

    #[test]
    fn merl_configs_explore_with_fixed_sigma() {
        // MERL (and DDPG-state, with MERL's DDPG) explores with a fixed σ 0.2 clipped at 0.3
        // (Table 1); only DrQ-v2's own configs keep its schedule.
        let mut checked = Vec::new();
        for dir in ["../deploy/configs", "../learner/configs"] {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(dir);
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                let name = path.file_stem().unwrap().to_string_lossy().to_string();
                if path.extension().is_none_or(|e| e != "toml") || name.starts_with("drqv2") {
                    continue;
                }
                let text = std::fs::read_to_string(&path).unwrap();
                let table: toml::Table = toml::from_str(&text).unwrap();
                let learner = if dir.ends_with("deploy/configs") {
                    table.get("learner").cloned()
                } else {
                    Some(toml::Value::Table(table))
                };
                let Some(learner) = learner else { continue };
                let config = LearnerConfig::from_toml(&toml::to_string(&learner).unwrap())
                    .unwrap_or_else(|e| panic!("{name}: {e}"));
                if let AgentConfig::Merl(merl) = &config.agent {
                    assert_eq!(
                        merl.ddpg.std_schedule,
                        StdSchedule::Fixed { std: 0.2 },
                        "{}",
                        path.display()
                    );
                    assert_eq!(merl.ddpg.std_clip, 0.3, "{}", path.display());
                    checked.push(name);
                }
            }
        }
        for name in [
            "merl-cartpole-cpu",
            "merl-reach-duplo",
            "merl-reach-duplo-cpu",
            "merl-jaco",
            "merl",
            "merl-cpu",
            "ddpg-state-dmc",
        ] {
            assert!(
                checked.iter().any(|c| c == name),
                "{name} not checked: {checked:?}"
            );
        }
    }
}
