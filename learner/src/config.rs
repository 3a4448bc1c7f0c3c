//! The learner's config: one serde type per concern, every field documented, defaults
//! equal to the MERL paper's values (Table 1, Appendix C). Presets live in
//! `learner/configs/*.toml`, each a full [`LearnerConfig`].

use std::path::Path;

use mmrl_shared::nets::{NetworkConfig, StdSchedule};
use serde::{Deserialize, Serialize};

/// Why a config could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("config {path} is invalid: {source}")]
    Parse { path: String, source: toml::de::Error },
    #[error("config is inconsistent: {0}")]
    Invalid(String),
}

/// The whole learner config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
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
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?;
        Self::from_toml(&text).map_err(|err| match err {
            ConfigError::Parse { source, .. } => ConfigError::Parse { path: path.display().to_string(), source },
            other => other,
        })
    }

    /// Parses and checks TOML text.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let config: LearnerConfig =
            toml::from_str(text).map_err(|source| ConfigError::Parse { path: "<text>".into(), source })?;
        config.validate()?;
        Ok(config)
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
            AgentConfig::SacState(sac) => (sac.batch_size, sac.n_step, sac.gamma),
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum AgentConfig {
    /// MERL-family DDPG ([`crate::merl`]).
    Merl(MerlConfig),
    /// State-based SAC ([`crate::sac`]).
    SacState(SacConfig),
}

impl Default for AgentConfig {
    fn default() -> Self {
        AgentConfig::Merl(MerlConfig::default())
    }
}

/// MERL: networks, DDPG, optimiser, augmentation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
    /// Exploration σ over env steps, also used for the actor loss and target smoothing;
    /// paper: fixed 0.2.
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
        AdamConfig { critic_lr: 1e-4, actor_lr: 1e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

/// Random-shift augmentation (§4.1).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AugmentationConfig {
    /// Pixels of replicate padding, i.e. the largest shift; paper: 4 (0 turns it off).
    pub pad: i64,
}

impl Default for AugmentationConfig {
    fn default() -> Self {
        AugmentationConfig { pad: 4 }
    }
}

/// State-based SAC (Haarnoja et al. 2018b), the paper's "SAC State" baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Modalities fed (concatenated) to actor and critics.
    pub modalities: Vec<mmrl_shared::nets::Modality>,
    /// Actor and critic MLPs; SAC paper: 2 hidden layers of 256, no LayerNorm.
    pub mlp: mmrl_shared::nets::MlpConfig,
    /// Mini-batch size; 256.
    pub batch_size: usize,
    /// n of the n-step return; 1 as in SAC (the batch's bootstrap discount is used).
    pub n_step: u32,
    /// Discount γ; 0.99.
    pub gamma: f32,
    /// Polyak rate of the target critics; SAC paper: 0.005.
    pub tau: f64,
    /// Learning rate of actor, critics and temperature; SAC paper: 3e-4.
    pub lr: f64,
    /// Initial temperature α; 1.0.
    pub initial_temperature: f64,
    /// Target entropy per action dimension (the target is this × action size); −1.
    pub target_entropy_per_dim: f64,
    /// Bounds of the policy's log σ; [−5, 2] as in CleanRL / SAC+AE.
    pub log_std_bounds: (f64, f64),
}

impl Default for SacConfig {
    fn default() -> Self {
        use mmrl_shared::nets::{MlpConfig, Modality};
        SacConfig {
            modalities: vec![Modality::Proprio, Modality::State],
            mlp: MlpConfig { hidden_dim: 256, layers: 3, layer_norm: false },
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

/// The loop around the agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
    /// Write one `metrics.csv` row per this many updates.
    pub metrics_every: u64,
    /// Stop after this many updates (0: run until told to stop).
    pub max_updates: u64,
    /// Updates per inserted step. Enforced by the replay's rate limiter, not here: the
    /// launcher gives the replay `samples_per_insert = updates_per_step × batch_size`,
    /// and the replay holds sample requests that would exceed it. DrQ-v2 / MERL: one
    /// update per env step (action repeat 1), i.e. 1.0.
    pub updates_per_step: f64,
    /// How long one sample request may wait in the rate limiter, ms.
    pub sample_timeout_ms: u32,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            seed: 1,
            device: "auto".into(),
            threads: 0,
            publish_every: 100,
            checkpoint_every: 10_000,
            metrics_every: 100,
            max_updates: 0,
            updates_per_step: 1.0,
            sample_timeout_ms: 10_000,
        }
    }
}

impl RunConfig {
    /// The libtorch device this config names.
    pub fn tch_device(&self) -> Result<tch::Device, ConfigError> {
        match self.device.as_str() {
            "auto" => Ok(tch::Device::cuda_if_available()),
            "cpu" => Ok(tch::Device::Cpu),
            other => other
                .strip_prefix("cuda:")
                .and_then(|index| index.parse().ok())
                .map(tch::Device::Cuda)
                .ok_or_else(|| ConfigError::Invalid(format!("run.device {other:?}: use auto, cpu or cuda:N"))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mmrl_shared::nets::{FusionArchitecture, Modality};

    fn preset(name: &str) -> LearnerConfig {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(format!("{name}.toml"));
        LearnerConfig::from_file(&path).unwrap_or_else(|err| panic!("{name}: {err}"))
    }

    #[test]
    fn defaults_are_the_paper_values() {
        let AgentConfig::Merl(merl) = LearnerConfig::default().agent else { panic!("default agent") };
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
        let AgentConfig::Merl(merl) = preset("merl").agent else { panic!("merl") };
        assert_eq!(merl, MerlConfig::default());
        let AgentConfig::Merl(drq) = preset("drqv2").agent else { panic!("drqv2") };
        assert_eq!(drq.network.modalities, vec![Modality::Image]);
        assert!(matches!(drq.ddpg.std_schedule, StdSchedule::Linear { .. }));
        let AgentConfig::Merl(ddpg) = preset("ddpg-state").agent else { panic!("ddpg") };
        assert_eq!(ddpg.network.fusion.architecture, FusionArchitecture::None);
        assert!(!ddpg.network.modalities.contains(&Modality::Image));
        assert!(matches!(preset("sac-state").agent, AgentConfig::SacState(_)));
        let AgentConfig::Merl(cpu) = preset("merl-cpu").agent else { panic!("cpu") };
        assert!(cpu.network.mlp.hidden_dim <= 256);
    }

    #[test]
    fn bad_configs_are_refused_with_the_field_named() {
        let err = LearnerConfig::from_toml("[agent]\nkind = \"merl\"\n[agent.ddpg]\nbatchsize = 3\n").unwrap_err();
        assert!(err.to_string().contains("batchsize"), "{err}");
        let err = LearnerConfig::from_toml("[agent]\nkind = \"merl\"\n[agent.ddpg]\ntau = 2.0\n").unwrap_err();
        assert!(err.to_string().contains("tau"), "{err}");
        let err = LearnerConfig::from_toml("[run]\ndevice = \"tpu\"\n").unwrap().run.tch_device().unwrap_err();
        assert!(err.to_string().contains("tpu"), "{err}");
    }
}
