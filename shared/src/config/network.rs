//! Serde config types of the network modules (the MERL paper's switches, Appendix C.1 and
//! §5.3). The learner and the actors both build their networks from these, so one TOML
//! section describes both sides of a run.

use serde::{Deserialize, Serialize};

/// A network setting that is out of range or contradicts another.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NetworkConfigError {
    /// A setting is out of range or contradicts another; says which.
    #[error("invalid network config: {0}")]
    BadConfig(&'static str),
    /// A modality is listed twice; holds it.
    #[error("modality {0:?} is listed twice")]
    DuplicateModality(Modality),
}

/// One input modality of the agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Modality {
    /// Stacked RGB frames from the fixed camera (`obs` in a batch).
    Image,
    /// Joint angles and velocities (`proprio`).
    Proprio,
    /// Privileged simulator state (`state`), for the state-based baselines.
    State,
}

/// Everything that fixes the shapes of the MERL-family networks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// Modalities the agent sees, in fusion order (MERL: image and proprio).
    pub modalities: Vec<Modality>,
    /// The convolutional image encoder.
    pub image_encoder: ImageEncoderConfig,
    /// The encoder of the proprio (and state) vectors.
    pub vector_encoder: VectorEncoderConfig,
    /// The multimodal fusion.
    pub fusion: FusionConfig,
    /// The actor and critic MLPs.
    pub mlp: MlpConfig,
}

impl Default for NetworkConfig {
    fn default() -> Self {
        NetworkConfig {
            modalities: vec![Modality::Image, Modality::Proprio],
            image_encoder: ImageEncoderConfig::default(),
            vector_encoder: VectorEncoderConfig::default(),
            fusion: FusionConfig::default(),
            mlp: MlpConfig::default(),
        }
    }
}

/// The SAC+AE / DrQ convolutional encoder (Appendix C.1).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct ImageEncoderConfig {
    /// Number of 3×3 convolutions (the first has stride 2, the others 1); paper: 4.
    pub conv_layers: usize,
    /// Channels of every convolution; paper: 32.
    pub channels: i64,
}

impl Default for ImageEncoderConfig {
    fn default() -> Self {
        ImageEncoderConfig {
            conv_layers: 4,
            channels: 32,
        }
    }
}

/// How proprio and state vectors are encoded before fusion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum VectorEncoderKind {
    /// The vector itself (the paper's final choice, Appendix C.1, Figure 6).
    Identity,
    /// A 2-layer MLP with ReLU after each layer (the paper's ablation).
    Mlp,
}

/// The proprio / state encoder.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct VectorEncoderConfig {
    /// Identity (paper default) or a 2-layer MLP.
    pub kind: VectorEncoderKind,
    /// Width of both MLP layers (used only by `mlp`; the paper does not give it, 256 here).
    pub hidden_dim: i64,
}

impl Default for VectorEncoderConfig {
    fn default() -> Self {
        VectorEncoderConfig {
            kind: VectorEncoderKind::Identity,
            hidden_dim: 256,
        }
    }
}

/// Which fusion networks exist and who trains them (§4.1, Appendix D).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum FusionArchitecture {
    /// One fusion for the actor (trained by the actor loss) and one for the critic
    /// (trained by the critic loss): MERL's final version.
    Decoupled,
    /// One fusion used by both, trained by the critic loss only (Figure 7).
    Shared,
    /// No fusion layer: the encoded vectors are concatenated as they are (state-based
    /// DDPG).
    None,
}

/// The multimodal fusion: per modality Linear → LayerNorm → tanh, concatenated to
/// `latent_dim`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    /// Decoupled (paper), shared, or none.
    pub architecture: FusionArchitecture,
    /// d, the size of the concatenated latent; split evenly over the modalities, the
    /// remainder going to the first. Paper: 128 (ablation 64, 256).
    pub latent_dim: i64,
    /// LayerNorm after each modality's Linear (paper: on; ablation off).
    pub layer_norm: bool,
    /// tanh after the LayerNorm, to match the latent to the action scale (paper: on).
    pub tanh: bool,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            architecture: FusionArchitecture::Decoupled,
            latent_dim: 128,
            layer_norm: true,
            tanh: true,
        }
    }
}

/// Actor and critic MLPs (Appendix C.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MlpConfig {
    /// Hidden width; paper: 1024.
    pub hidden_dim: i64,
    /// Linear layers including the output one (so `layers − 1` hidden layers); paper: 3
    /// for jaco-reach-duplo, 6 otherwise. CoRAL's "3 × 1024" heads (Table 3) are 4.
    pub layers: usize,
    /// LayerNorm before each hidden activation (paper: on; Appendix E ablation off).
    pub layer_norm: bool,
    /// Activation after each hidden layer; MERL, DrQ-v2, DDPG and SAC: ReLU (the
    /// default); CoRAL's SAC heads on DMC (Table 3): ELU actor, tanh critic.
    pub activation: Activation,
}

impl Default for MlpConfig {
    fn default() -> Self {
        MlpConfig {
            hidden_dim: 1024,
            layers: 6,
            layer_norm: true,
            activation: Activation::Relu,
        }
    }
}

/// Exploration standard deviation over training (§5.3 "Exploration Noise").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum StdSchedule {
    /// A constant σ (MERL: 0.2).
    Fixed {
        /// The standard deviation.
        std: f64,
    },
    /// DrQ-v2's `linear(initial, final, duration)`: σ goes linearly from `initial` to
    /// `final` over `duration` env steps, then stays.
    Linear {
        /// σ at step 0.
        initial: f64,
        /// σ from `duration` on.
        #[serde(rename = "final")]
        final_std: f64,
        /// Env steps of the ramp.
        duration: u64,
    },
}

impl Default for StdSchedule {
    fn default() -> Self {
        StdSchedule::Fixed { std: 0.2 }
    }
}

impl StdSchedule {
    /// σ after `env_steps` environment steps.
    pub fn std_at(&self, env_steps: u64) -> f64 {
        match *self {
            StdSchedule::Fixed { std } => std,
            StdSchedule::Linear {
                initial,
                final_std,
                duration,
            } => {
                let mix = if duration == 0 {
                    1.0
                } else {
                    (env_steps as f64 / duration as f64).clamp(0.0, 1.0)
                };
                (1.0 - mix) * initial + mix * final_std
            }
        }
    }
}

/// The activation of a dense network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// ELU (the CoRAL default, Appendix B).
    Elu,
    /// tanh (the SAC critic on DMC, Table 3).
    Tanh,
    /// ReLU.
    Relu,
}

/// A dense head: `layers` hidden layers of `hidden_dim` units, then a linear output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct HeadConfig {
    /// Hidden layers; CoRAL SAC actor and critic: 3.
    pub layers: usize,
    /// Units per hidden layer; CoRAL SAC actor and critic (DMC): 1024.
    pub hidden_dim: i64,
    /// Hidden activation; actor: ELU, critic: tanh (DMC, Table 3).
    pub activation: Activation,
    /// LayerNorm after each hidden layer (the paper's Manipulation setting; off on DMC).
    pub layer_norm: bool,
}

impl Default for HeadConfig {
    fn default() -> Self {
        HeadConfig {
            layers: 3,
            hidden_dim: 1024,
            activation: Activation::Elu,
            layer_norm: false,
        }
    }
}

/// The RSSM's sizes (Appendix B.1, DMC column).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct RssmConfig {
    /// GRU memory size (h_t); paper: 200.
    pub deter_dim: i64,
    /// Size of the Gaussian stochastic state s_t; 30 as in PlaNet / Dreamer (the CoRAL
    /// paper does not list it).
    pub stoch_dim: i64,
    /// Units of the 2-layer MLPs ψ_det, ψ_dyn and ψ_var; paper: 400.
    pub hidden_dim: i64,
    /// Hidden layers of those MLPs; paper: 2.
    pub hidden_layers: usize,
    /// Minimum standard deviation of prior and posterior (`softplus(·) + min_std`); 0.1 as
    /// in PlaNet / Dreamer (the CoRAL paper does not give it).
    pub min_std: f64,
}

impl Default for RssmConfig {
    fn default() -> Self {
        RssmConfig {
            deter_dim: 200,
            stoch_dim: 30,
            hidden_dim: 400,
            hidden_layers: 2,
            min_std: 0.1,
        }
    }
}

/// The per-modality encoders (Appendix B.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CoralEncoderConfig {
    /// Channel multiplier of the 4-layer stride-2 conv encoder (channels d, 2d, 4d, 8d);
    /// Ha & Schmidhuber / Dreamer: 32.
    pub conv_depth: i64,
    /// Side of the (cropped) square image the encoder and decoder work on; paper: 64.
    pub image_size: i64,
    /// Hidden layers of the proprio encoder; paper (DMC): 3.
    pub vector_layers: usize,
    /// Units of the proprio encoder; paper (DMC): 400.
    pub vector_hidden_dim: i64,
}

impl Default for CoralEncoderConfig {
    fn default() -> Self {
        CoralEncoderConfig {
            conv_depth: 32,
            image_size: 64,
            vector_layers: 3,
            vector_hidden_dim: 400,
        }
    }
}

/// Everything that fixes the shapes of the CoRAL networks the actors run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CoralNetworkConfig {
    /// Modalities encoded into the RSSM: `[image, proprio]` for V-/P-CoRAL, Same-Loss and
    /// the reconstruction variant; `[image]` for Img-Only and Concat.
    pub modalities: Vec<Modality>,
    /// Concat ablation: proprio (not in the RSSM) is projected by one Linear to the
    /// latent size (deter + stoch) and appended to the actor's and critics' input.
    pub concat_proprio: bool,
    /// The encoders.
    pub encoder: CoralEncoderConfig,
    /// The RSSM.
    pub rssm: RssmConfig,
    /// The SAC actor (Table 3: 3 × 1024, ELU).
    pub actor: HeadConfig,
    /// Bounds of the actor's log σ (tanh-squashed), as SAC+AE / CleanRL.
    pub log_std_bounds: (f64, f64),
}

impl Default for CoralNetworkConfig {
    fn default() -> Self {
        CoralNetworkConfig {
            modalities: vec![Modality::Image, Modality::Proprio],
            concat_proprio: false,
            encoder: CoralEncoderConfig::default(),
            rssm: RssmConfig::default(),
            actor: HeadConfig::default(),
            log_std_bounds: (-5.0, 2.0),
        }
    }
}

impl CoralNetworkConfig {
    /// The modalities read from every step: the RSSM's, and proprio for Concat (appended
    /// to the actor's and critics' input, outside the RSSM).
    pub fn observed_modalities(&self) -> Vec<Modality> {
        let mut observed = self.modalities.clone();
        if self.concat_proprio && !observed.contains(&Modality::Proprio) {
            observed.push(Modality::Proprio);
        }
        observed
    }

    /// Checks what serde cannot.
    pub fn validate(&self) -> Result<(), NetworkConfigError> {
        if self.modalities.is_empty() {
            return Err(NetworkConfigError::BadConfig(
                "coral: no modality configured",
            ));
        }
        for (index, modality) in self.modalities.iter().enumerate() {
            if self.modalities[..index].contains(modality) {
                return Err(NetworkConfigError::DuplicateModality(*modality));
            }
        }
        if self.modalities.contains(&Modality::State) {
            return Err(NetworkConfigError::BadConfig(
                "coral encodes image and proprio, not the privileged state",
            ));
        }
        if self.concat_proprio && self.modalities.contains(&Modality::Proprio) {
            return Err(NetworkConfigError::BadConfig(
                "coral: concat_proprio takes proprio out of the RSSM; drop it from modalities",
            ));
        }
        if self.encoder.image_size != 64 && self.modalities.contains(&Modality::Image) {
            return Err(NetworkConfigError::BadConfig(
                "coral: the conv encoder and decoder work on 64x64 images",
            ));
        }
        let r = &self.rssm;
        if r.deter_dim <= 0
            || r.stoch_dim <= 0
            || r.hidden_dim <= 0
            || r.hidden_layers == 0
            || r.min_std <= 0.0
        {
            return Err(NetworkConfigError::BadConfig(
                "coral: rssm sizes and min_std must be positive",
            ));
        }
        if self.encoder.conv_depth <= 0
            || self.encoder.vector_hidden_dim <= 0
            || self.encoder.vector_layers == 0
        {
            return Err(NetworkConfigError::BadConfig(
                "coral: encoder sizes must be positive",
            ));
        }
        if self.actor.layers == 0 || self.actor.hidden_dim <= 0 {
            return Err(NetworkConfigError::BadConfig(
                "coral: actor sizes must be positive",
            ));
        }
        if self.log_std_bounds.0 >= self.log_std_bounds.1 {
            return Err(NetworkConfigError::BadConfig(
                "coral: log_std_bounds must be (low, high) with low < high",
            ));
        }
        Ok(())
    }

    /// Length of `[h_t, s_t]`.
    pub fn latent_dim(&self) -> i64 {
        self.rssm.deter_dim + self.rssm.stoch_dim
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_paper_values() {
        let config = NetworkConfig::default();
        assert_eq!(config.modalities, vec![Modality::Image, Modality::Proprio]);
        assert_eq!(config.fusion.latent_dim, 128);
        assert_eq!(config.fusion.architecture, FusionArchitecture::Decoupled);
        assert_eq!(config.mlp.hidden_dim, 1024);
        assert_eq!(config.vector_encoder.kind, VectorEncoderKind::Identity);
        assert_eq!(StdSchedule::default().std_at(1_000_000), 0.2);
    }

    #[test]
    fn toml_round_trip_and_unknown_fields_refused() {
        let text = r#"
            modalities = ["image", "proprio", "state"]
            [fusion]
            architecture = "shared"
            latent_dim = 64
        "#;
        let config: NetworkConfig = toml::from_str(text).unwrap();
        assert_eq!(config.fusion.architecture, FusionArchitecture::Shared);
        assert_eq!(config.fusion.latent_dim, 64);
        assert!(config.fusion.layer_norm);
        let again: NetworkConfig = toml::from_str(&toml::to_string(&config).unwrap()).unwrap();
        assert_eq!(again, config);
        let err = toml::from_str::<NetworkConfig>("[fusion]\nlatent = 3\n").unwrap_err();
        assert!(err.to_string().contains("latent"), "{err}");
    }

    #[test]
    fn mlp_activation_defaults_to_relu_and_parses() {
        assert_eq!(
            MlpConfig::default().activation,
            Activation::Relu,
            "today's MLPs are ReLU"
        );
        let old: MlpConfig =
            toml::from_str("hidden_dim = 256\nlayers = 3\nlayer_norm = false\n").unwrap();
        assert_eq!(
            old.activation,
            Activation::Relu,
            "a config without the key keeps ReLU"
        );
        let elu: MlpConfig = toml::from_str("activation = \"elu\"\n").unwrap();
        assert_eq!(elu.activation, Activation::Elu);
        let tanh: MlpConfig = toml::from_str("activation = \"tanh\"\n").unwrap();
        assert_eq!(tanh.activation, Activation::Tanh);
        assert!(toml::from_str::<MlpConfig>("activation = \"gelu\"\n").is_err());
    }

    #[test]
    fn linear_schedule_ramps_then_holds() {
        let schedule: StdSchedule =
            toml::from_str("kind = \"linear\"\ninitial = 1.0\nfinal = 0.1\nduration = 100\n")
                .unwrap();
        assert!((schedule.std_at(0) - 1.0).abs() < 1e-12);
        assert!((schedule.std_at(50) - 0.55).abs() < 1e-12);
        assert!((schedule.std_at(1000) - 0.1).abs() < 1e-12);
        assert!(toml::from_str::<StdSchedule>("kind = \"fixed\"\nstd = 0.2\nx = 1\n").is_err());
    }
}
