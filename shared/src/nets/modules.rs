//! The MERL network modules (Appendix C.1): the conv image encoder, the proprio/state
//! encoder, the per-modality fusion and the LayerNorm MLP, plus [`PolicyNet`], the part
//! the actors run (encoders → actor fusion → actor MLP → tanh).
//!
//! Every convolution and Linear is orthogonally initialised with zero bias (DrQ-v2's
//! `weight_init`: gain √2 for convolutions, 1 for Linears).

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::rssm::HeadConfig;
use super::{NetError, ObsDims, ObsTensors};
use crate::config::network::{
    Activation, FusionArchitecture, FusionConfig, ImageEncoderConfig, MlpConfig, Modality,
    NetworkConfig, VectorEncoderConfig, VectorEncoderKind,
};

fn linear(path: nn::Path<'_>, input: i64, output: i64) -> nn::Linear {
    let config = nn::LinearConfig {
        ws_init: nn::Init::Orthogonal { gain: 1.0 },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    };
    nn::linear(path, input, output, config)
}

/// The one conv encoder family: convolutions on `pixels / 255 − 0.5`, an activation after
/// each, flattened. [`ImageEncoder::new`] is DrQ-v2's (MERL and its baselines: 3×3
/// convolutions, stride 2 then 1, ReLU, orthogonal start); [`ImageEncoder::dreamer`] is
/// the encoder of Ha & Schmidhuber (2018) used by PlaNet and Dreamer (CoRAL: four 4×4
/// convolutions with stride 2 and d, 2d, 4d, 8d channels, ELU; 64×64 → 8d × 2 × 2).
#[derive(Debug)]
pub struct ImageEncoder {
    convs: Vec<nn::Conv2D>,
    activation: Activation,
    /// Length of the flattened output.
    pub output_dim: i64,
}

impl ImageEncoder {
    /// DrQ-v2's encoder for `[channels, height, width]` inputs.
    pub fn new(
        path: &nn::Path<'_>,
        config: &ImageEncoderConfig,
        (channels, height, width): (i64, i64, i64),
    ) -> Result<Self, NetError> {
        if config.conv_layers == 0 || config.channels <= 0 {
            return Err(NetError::BadConfig(
                "image encoder needs at least one convolution",
            ));
        }
        let mut convs = Vec::with_capacity(config.conv_layers);
        let (mut h, mut w, mut c) = (height, width, channels);
        for index in 0..config.conv_layers {
            let stride = if index == 0 { 2 } else { 1 };
            let conv_config = nn::ConvConfig {
                stride,
                bs_init: nn::Init::Const(0.0),
                ..Default::default()
            };
            let mut conv = nn::conv2d(
                path / format!("conv{index}"),
                c,
                config.channels,
                3,
                conv_config,
            );
            // tch's Init::Orthogonal returns the flattened 2-d matrix for 4-d weights, so
            // draw it flat ([out, in·3·3], as PyTorch does) and reshape.
            let dims = conv.ws.size();
            let flat = nn::f_init(
                nn::Init::Orthogonal { gain: 2f64.sqrt() },
                &[dims[0], dims[1..].iter().product()],
                path.device(),
                Kind::Float,
            )?;
            tch::no_grad(|| conv.ws.f_copy_(&flat.f_view(dims.as_slice())?))?;
            convs.push(conv);
            h = (h - 3) / stride + 1;
            w = (w - 3) / stride + 1;
            c = config.channels;
            if h <= 0 || w <= 0 {
                return Err(NetError::ImageTooSmall { height, width });
            }
        }
        Ok(ImageEncoder {
            convs,
            activation: Activation::Relu,
            output_dim: c * h * w,
        })
    }

    /// Dreamer's encoder (see the type's doc) for `channels × size × size` inputs, depth
    /// `depth`, PyTorch's default start.
    pub fn dreamer(
        path: &nn::Path<'_>,
        channels: i64,
        size: i64,
        depth: i64,
    ) -> Result<Self, NetError> {
        let mut side = size;
        let mut input = channels;
        let mut convs = Vec::with_capacity(4);
        for (index, multiplier) in [1i64, 2, 4, 8].into_iter().enumerate() {
            let config = nn::ConvConfig {
                stride: 2,
                ..Default::default()
            };
            convs.push(nn::conv2d(
                path / format!("conv{index}"),
                input,
                depth * multiplier,
                4,
                config,
            ));
            input = depth * multiplier;
            side = (side - 4) / 2 + 1;
            if side <= 0 {
                return Err(NetError::ImageTooSmall {
                    height: size,
                    width: size,
                });
            }
        }
        Ok(ImageEncoder {
            convs,
            activation: Activation::Elu,
            output_dim: input * side * side,
        })
    }

    /// `[N, C, H, W]` u8 (or float 0..255) frames → `[N, output_dim]`.
    pub fn forward(&self, images: &Tensor) -> Tensor {
        let mut x = images.to_kind(Kind::Float) / 255.0 - 0.5;
        for conv in &self.convs {
            x = self.activation.apply(&conv.forward(&x));
        }
        x.flatten(1, -1)
    }
}

/// The proprio / state encoder: identity, or a 2-layer MLP with ReLUs.
#[derive(Debug)]
pub struct VectorEncoder {
    layers: Vec<nn::Linear>,
    /// Length of the output.
    pub output_dim: i64,
}

impl VectorEncoder {
    /// Builds it for vectors of length `input_dim`.
    pub fn new(
        path: &nn::Path<'_>,
        config: &VectorEncoderConfig,
        input_dim: i64,
    ) -> Result<Self, NetError> {
        if input_dim <= 0 {
            return Err(NetError::BadConfig("a vector modality has length 0"));
        }
        match config.kind {
            VectorEncoderKind::Identity => Ok(VectorEncoder {
                layers: vec![],
                output_dim: input_dim,
            }),
            VectorEncoderKind::Mlp => {
                if config.hidden_dim <= 0 {
                    return Err(NetError::BadConfig(
                        "vector encoder hidden_dim must be positive",
                    ));
                }
                let layers = vec![
                    linear(path / "fc0", input_dim, config.hidden_dim),
                    linear(path / "fc1", config.hidden_dim, config.hidden_dim),
                ];
                Ok(VectorEncoder {
                    layers,
                    output_dim: config.hidden_dim,
                })
            }
        }
    }

    /// `[B, input_dim]` → `[B, output_dim]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut x = x.shallow_clone();
        for layer in &self.layers {
            x = layer.forward(&x).relu();
        }
        x
    }
}

/// One encoder per modality, in the config's modality order.
#[derive(Debug)]
pub struct Encoders {
    modalities: Vec<Modality>,
    image: Option<ImageEncoder>,
    proprio: Option<VectorEncoder>,
    state: Option<VectorEncoder>,
}

impl Encoders {
    /// Builds the encoders under `path` (`image_encoder`, `proprio_encoder`,
    /// `state_encoder`).
    pub fn new(
        path: &nn::Path<'_>,
        config: &NetworkConfig,
        dims: &ObsDims,
    ) -> Result<Self, NetError> {
        if config.modalities.is_empty() {
            return Err(NetError::BadConfig("no modality configured"));
        }
        let mut encoders = Encoders {
            modalities: config.modalities.clone(),
            image: None,
            proprio: None,
            state: None,
        };
        for (index, modality) in config.modalities.iter().enumerate() {
            if config.modalities[..index].contains(modality) {
                return Err(NetError::DuplicateModality(*modality));
            }
            match modality {
                Modality::Image => {
                    encoders.image = Some(ImageEncoder::new(
                        &(path / "image_encoder"),
                        &config.image_encoder,
                        dims.image
                            .ok_or(NetError::MissingModality(Modality::Image))?,
                    )?)
                }
                Modality::Proprio => {
                    encoders.proprio = Some(VectorEncoder::new(
                        &(path / "proprio_encoder"),
                        &config.vector_encoder,
                        dims.proprio,
                    )?)
                }
                Modality::State => {
                    encoders.state = Some(VectorEncoder::new(
                        &(path / "state_encoder"),
                        &config.vector_encoder,
                        dims.state,
                    )?)
                }
            }
        }
        Ok(encoders)
    }

    /// Output length per modality, in order.
    pub fn output_dims(&self) -> Vec<i64> {
        self.modalities
            .iter()
            .map(|modality| match modality {
                Modality::Image => self.image.as_ref().map_or(0, |e| e.output_dim),
                Modality::Proprio => self.proprio.as_ref().map_or(0, |e| e.output_dim),
                Modality::State => self.state.as_ref().map_or(0, |e| e.output_dim),
            })
            .collect()
    }

    /// Encodes each configured modality of `obs` (images already augmented, if at all).
    pub fn forward(&self, obs: &ObsTensors) -> Result<Vec<Tensor>, NetError> {
        obs.encode_each(&self.modalities, |modality, input| match modality {
            Modality::Image => self.image.as_ref().map(|e| e.forward(input)),
            Modality::Proprio => self.proprio.as_ref().map(|e| e.forward(input)),
            Modality::State => self.state.as_ref().map(|e| e.forward(input)),
        })
    }
}

/// Multimodal fusion: per modality Linear → LayerNorm → tanh, concatenated.
#[derive(Debug)]
pub struct Fusion {
    branches: Vec<(nn::Linear, Option<nn::LayerNorm>)>,
    tanh: bool,
    /// d, the concatenated output length.
    pub output_dim: i64,
}

impl Fusion {
    /// Builds one branch (`m{index}`) per input of the given lengths.
    pub fn new(
        path: &nn::Path<'_>,
        config: &FusionConfig,
        input_dims: &[i64],
    ) -> Result<Self, NetError> {
        let count = input_dims.len() as i64;
        if count == 0 || config.latent_dim < count {
            return Err(NetError::LatentTooSmall {
                latent_dim: config.latent_dim,
                modalities: count as usize,
            });
        }
        let share = config.latent_dim / count;
        let remainder = config.latent_dim - share * count;
        let branches = input_dims
            .iter()
            .enumerate()
            .map(|(index, &input)| {
                let output = if index == 0 { share + remainder } else { share };
                let branch = path / format!("m{index}");
                let norm = config
                    .layer_norm
                    .then(|| nn::layer_norm(&branch / "norm", vec![output], Default::default()));
                (linear(&branch / "linear", input, output), norm)
            })
            .collect();
        Ok(Fusion {
            branches,
            tanh: config.tanh,
            output_dim: config.latent_dim,
        })
    }

    /// Encoded modalities → `[B, d]`.
    pub fn forward(&self, features: &[Tensor]) -> Tensor {
        let parts: Vec<Tensor> = self
            .branches
            .iter()
            .zip(features)
            .map(|((linear, norm), x)| {
                let mut y = linear.forward(x);
                if let Some(norm) = norm {
                    y = norm.forward(&y);
                }
                if self.tanh { y.tanh() } else { y }
            })
            .collect();
        Tensor::cat(&parts, 1)
    }
}

/// What turns encoded modalities into one latent: a [`Fusion`] or plain concatenation.
#[derive(Debug)]
pub enum Latent {
    /// Learned fusion.
    Fused(Fusion),
    /// Concatenation of the encoded vectors (state-based DDPG).
    Concat {
        /// Sum of the input lengths.
        output_dim: i64,
    },
}

impl Latent {
    /// Builds the fusion the config asks for (or a concatenation for `none`).
    pub fn new(
        path: &nn::Path<'_>,
        config: &FusionConfig,
        input_dims: &[i64],
    ) -> Result<Self, NetError> {
        match config.architecture {
            FusionArchitecture::None => Ok(Latent::Concat {
                output_dim: input_dims.iter().sum(),
            }),
            _ => Ok(Latent::Fused(Fusion::new(path, config, input_dims)?)),
        }
    }

    /// Its output length.
    pub fn output_dim(&self) -> i64 {
        match self {
            Latent::Fused(fusion) => fusion.output_dim,
            Latent::Concat { output_dim } => *output_dim,
        }
    }

    /// Encoded modalities → latent.
    pub fn forward(&self, features: &[Tensor]) -> Tensor {
        match self {
            Latent::Fused(fusion) => fusion.forward(features),
            Latent::Concat { .. } => Tensor::cat(features, 1),
        }
    }
}

/// How an [`Mlp`]'s linear layers start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum LinearInit {
    /// Orthogonal weights, zero biases: DrQ-v2's `utils.weight_init` (MERL and its
    /// baselines).
    Orthogonal,
    /// PyTorch's default `nn.Linear` start (Kaiming-uniform weights and biases): Dreamer's
    /// dense layers (CoRAL).
    Torch,
}

/// The one MLP of the workspace: hidden layers (Linear → optional LayerNorm →
/// activation), then an optional Linear output (VarStore paths `fc{i}`, `norm{i}`, `out`).
/// Without an output its last hidden layer is the output. [`Mlp::new`] builds MERL's
/// (an [`MlpConfig`], orthogonal start), [`Mlp::dense`] and [`Mlp::head`] CoRAL's
/// (Dreamer's start).
#[derive(Debug)]
pub struct Mlp {
    hidden: Vec<(nn::Linear, Option<nn::LayerNorm>)>,
    output: Option<nn::Linear>,
    activation: Activation,
    /// Length of the output.
    pub output_dim: i64,
}

impl Mlp {
    /// MERL's MLP under `path`: `config.layers − 1` hidden layers and a Linear to
    /// `output`, orthogonally initialised.
    pub fn new(
        path: &nn::Path<'_>,
        config: &MlpConfig,
        input: i64,
        output: i64,
    ) -> Result<Self, NetError> {
        if config.layers < 2 || config.hidden_dim <= 0 {
            return Err(NetError::BadConfig(
                "an MLP needs at least 2 layers and a positive width",
            ));
        }
        Ok(Self::build(
            path,
            input,
            (config.layers - 1, config.hidden_dim),
            Some(output),
            (config.activation, config.layer_norm),
            LinearInit::Orthogonal,
        ))
    }

    /// A dense network under `path` with PyTorch's default start: `layers` hidden layers
    /// of `hidden_dim` units, then a Linear to `output` when given.
    pub fn dense(
        path: &nn::Path<'_>,
        input: i64,
        layers: usize,
        hidden_dim: i64,
        output: Option<i64>,
        activation: Activation,
        layer_norm: bool,
    ) -> Result<Self, NetError> {
        if input <= 0 || hidden_dim <= 0 || (layers == 0 && output.is_none()) {
            return Err(NetError::BadConfig(
                "a dense network needs a positive input, width and a layer",
            ));
        }
        Ok(Self::build(
            path,
            input,
            (layers, hidden_dim),
            output,
            (activation, layer_norm),
            LinearInit::Torch,
        ))
    }

    /// A dense head of a [`HeadConfig`] with `output` outputs ([`Mlp::dense`]).
    pub fn head(
        path: &nn::Path<'_>,
        config: &HeadConfig,
        input: i64,
        output: i64,
    ) -> Result<Self, NetError> {
        Self::dense(
            path,
            input,
            config.layers,
            config.hidden_dim,
            Some(output),
            config.activation,
            config.layer_norm,
        )
    }

    fn build(
        path: &nn::Path<'_>,
        input: i64,
        (layers, hidden_dim): (usize, i64),
        output: Option<i64>,
        (activation, layer_norm): (Activation, bool),
        init: LinearInit,
    ) -> Self {
        let linear = |path: nn::Path<'_>, input: i64, output: i64| match init {
            LinearInit::Orthogonal => linear(path, input, output),
            LinearInit::Torch => nn::linear(path, input, output, Default::default()),
        };
        let mut width = input;
        let hidden = (0..layers)
            .map(|index| {
                let layer = linear(path / format!("fc{index}"), width, hidden_dim);
                width = hidden_dim;
                let norm = layer_norm.then(|| {
                    nn::layer_norm(
                        path / format!("norm{index}"),
                        vec![hidden_dim],
                        Default::default(),
                    )
                });
                (layer, norm)
            })
            .collect();
        let output_layer = output.map(|out| linear(path / "out", width, out));
        Mlp {
            hidden,
            output: output_layer,
            activation,
            output_dim: output.unwrap_or(width),
        }
    }

    /// Its hidden activation.
    pub fn activation(&self) -> Activation {
        self.activation
    }

    /// `[.., input]` → `[.., output_dim]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut x = x.shallow_clone();
        for (layer, norm) in &self.hidden {
            x = layer.forward(&x);
            if let Some(norm) = norm {
                x = norm.forward(&x);
            }
            x = self.activation.apply(&x);
        }
        match &self.output {
            Some(output) => output.forward(&x),
            None => x,
        }
    }
}

/// The network the actors run: encoders, the actor's fusion (or the shared one), and the
/// actor MLP with a tanh output. The learner builds the very same module in its policy
/// VarStore, so the flat weights of one load into the other.
///
/// VarStore paths: `image_encoder.*`, `proprio_encoder.*`, `state_encoder.*`,
/// `actor_fusion.*` (decoupled) or `fusion.*` (shared), `actor.*`.
#[derive(Debug)]
pub struct PolicyNet {
    /// Per-modality encoders (trained by the critic in the learner).
    pub encoders: Encoders,
    /// The actor's latent: its own fusion, the shared one, or a concatenation.
    pub latent: Latent,
    /// The actor MLP (output: action mean before tanh).
    pub actor: Mlp,
}

impl PolicyNet {
    /// Builds the policy for `dims` under `path`.
    pub fn new(
        path: &nn::Path<'_>,
        config: &NetworkConfig,
        dims: &ObsDims,
    ) -> Result<Self, NetError> {
        if dims.action <= 0 {
            return Err(NetError::BadConfig("action size must be positive"));
        }
        let encoders = Encoders::new(path, config, dims)?;
        let fusion_name = match config.fusion.architecture {
            FusionArchitecture::Shared => "fusion",
            _ => "actor_fusion",
        };
        let latent = Latent::new(
            &(path / fusion_name),
            &config.fusion,
            &encoders.output_dims(),
        )?;
        let actor = Mlp::new(
            &(path / "actor"),
            &config.mlp,
            latent.output_dim(),
            dims.action,
        )?;
        Ok(PolicyNet {
            encoders,
            latent,
            actor,
        })
    }

    /// The actor head on encoded features: `tanh(mean)` in `[-1, 1]`.
    pub fn actor_mean(&self, features: &[Tensor]) -> Tensor {
        self.actor.forward(&self.latent.forward(features)).tanh()
    }

    /// The deterministic action for raw observations (no augmentation, no gradient).
    pub fn act(&self, obs: &ObsTensors) -> Result<Tensor, NetError> {
        tch::no_grad(|| Ok(self.actor_mean(&self.encoders.forward(obs)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, nn::VarStore};

    fn dims() -> ObsDims {
        ObsDims {
            image: Some((9, 84, 84)),
            proprio: 27,
            state: 40,
            action: 9,
        }
    }

    fn param_count(vs: &VarStore) -> i64 {
        vs.variables().values().map(|t| t.numel() as i64).sum()
    }

    #[test]
    fn smoke_forward_and_backward_on_cpu() {
        tch::set_num_threads(1);
        let vs = VarStore::new(Device::Cpu);
        let mut config = NetworkConfig::default();
        config.mlp.hidden_dim = 32;
        config.mlp.layers = 3;
        let small = ObsDims {
            image: Some((9, 20, 20)),
            ..dims()
        };
        let policy = PolicyNet::new(&vs.root(), &config, &small).unwrap();
        let obs = ObsTensors {
            image: Some(Tensor::randint(
                256,
                [4, 9, 20, 20],
                (Kind::Uint8, Device::Cpu),
            )),
            proprio: Some(Tensor::randn([4, 27], (Kind::Float, Device::Cpu))),
            state: None,
        };
        let action = policy.actor_mean(&policy.encoders.forward(&obs).unwrap());
        assert_eq!(action.size(), vec![4, 9]);
        assert!(action.abs().max().double_value(&[]) <= 1.0);
        action.square().sum(Kind::Float).backward();
        for (name, var) in vs.variables() {
            let grad = var.grad();
            assert!(grad.defined(), "{name} got no gradient");
            assert!(
                grad.abs().sum(Kind::Float).double_value(&[]) > 0.0,
                "{name}: zero gradient"
            );
        }
    }

    #[test]
    fn image_encoder_has_the_paper_shape() {
        let vs = VarStore::new(Device::Cpu);
        let encoder =
            ImageEncoder::new(&vs.root(), &ImageEncoderConfig::default(), (9, 84, 84)).unwrap();
        assert_eq!(encoder.output_dim, 32 * 35 * 35);
        // 4 convs: 9→32 then 32→32, 3×3, with biases
        let expected = (9 * 32 * 9 + 32) + 3 * (32 * 32 * 9 + 32);
        assert_eq!(param_count(&vs), expected);
        let w = &vs.variables()["conv1.weight"];
        assert_eq!(w.size(), vec![32, 32, 3, 3]);
        let flat = w.view([32, 288]);
        let gram = flat.matmul(&flat.tr()) / 2.0;
        let eye = Tensor::eye(32, (Kind::Float, Device::Cpu));
        assert!((gram - eye).abs().max().double_value(&[]) < 1e-4);
        let out = encoder.forward(&Tensor::zeros([2, 9, 84, 84], (Kind::Uint8, Device::Cpu)));
        assert_eq!(out.size(), vec![2, 39200]);
        assert!(matches!(
            ImageEncoder::new(
                &(vs.root() / "x"),
                &ImageEncoderConfig::default(),
                (3, 8, 8)
            ),
            Err(NetError::ImageTooSmall { .. })
        ));
    }

    #[test]
    fn init_is_orthogonal_with_zero_bias() {
        let vs = VarStore::new(Device::Cpu);
        let mlp = Mlp::new(
            &vs.root(),
            &MlpConfig {
                hidden_dim: 64,
                layers: 3,
                layer_norm: true,
                activation: Activation::Relu,
            },
            16,
            4,
        )
        .unwrap();
        let _ = mlp;
        let vars = vs.variables();
        let w = &vars["fc1.weight"];
        let gram = w.matmul(&w.tr());
        let eye = Tensor::eye(64, (Kind::Float, Device::Cpu));
        assert!((gram - eye).abs().max().double_value(&[]) < 1e-4);
        assert_eq!(
            vars["fc0.bias"].abs().sum(Kind::Float).double_value(&[]),
            0.0
        );
        assert_eq!(
            vars["norm0.weight"].mean(Kind::Float).double_value(&[]),
            1.0
        );
    }

    #[test]
    fn fusion_splits_latent_and_bounds_output() {
        let vs = VarStore::new(Device::Cpu);
        let fusion = Fusion::new(
            &vs.root(),
            &FusionConfig {
                latent_dim: 128,
                ..Default::default()
            },
            &[100, 7, 5],
        )
        .unwrap();
        let vars = vs.variables();
        assert_eq!(vars["m0.linear.weight"].size(), vec![44, 100]);
        assert_eq!(vars["m1.linear.weight"].size(), vec![42, 7]);
        assert_eq!(vars["m2.norm.weight"].size(), vec![42]);
        let x = [
            Tensor::randn([3, 100], (Kind::Float, Device::Cpu)) * 100.0,
            Tensor::randn([3, 7], (Kind::Float, Device::Cpu)),
            Tensor::randn([3, 5], (Kind::Float, Device::Cpu)),
        ];
        let y = fusion.forward(&x);
        assert_eq!(y.size(), vec![3, 128]);
        assert!(y.abs().max().double_value(&[]) < 1.0);
        let no_norm = FusionConfig {
            layer_norm: false,
            ..Default::default()
        };
        let vs2 = VarStore::new(Device::Cpu);
        Fusion::new(&vs2.root(), &no_norm, &[10, 10]).unwrap();
        assert_eq!(
            vs2.variables().len(),
            4,
            "no LayerNorm parameters when it is off"
        );
        assert!(
            Fusion::new(
                &(vs2.root() / "z"),
                &FusionConfig {
                    latent_dim: 1,
                    ..Default::default()
                },
                &[1, 2]
            )
            .is_err()
        );
    }

    #[test]
    fn mlp_proprio_encoder_and_modalities() {
        let vs = VarStore::new(Device::Cpu);
        let mut config = NetworkConfig {
            modalities: vec![Modality::Proprio, Modality::State],
            ..Default::default()
        };
        config.vector_encoder.kind = VectorEncoderKind::Mlp;
        let encoders = Encoders::new(&vs.root(), &config, &dims()).unwrap();
        assert_eq!(encoders.output_dims(), vec![256, 256]);
        assert!(vs.variables().contains_key("state_encoder.fc1.weight"));
        assert!(
            !vs.variables()
                .keys()
                .any(|name| name.starts_with("image_encoder"))
        );
        let obs = ObsTensors {
            image: None,
            proprio: Some(Tensor::ones([2, 27], (Kind::Float, Device::Cpu))),
            state: None,
        };
        assert!(matches!(
            encoders.forward(&obs),
            Err(NetError::MissingModality(Modality::State))
        ));
        config.modalities = vec![Modality::Proprio, Modality::Proprio];
        assert!(matches!(
            Encoders::new(&(vs.root() / "d"), &config, &dims()),
            Err(NetError::DuplicateModality(_))
        ));
    }

    #[test]
    fn mlp_activation_is_the_configured_one() {
        tch::manual_seed(3);
        let x = Tensor::randn([16, 8], (Kind::Float, Device::Cpu)) * 3.0;
        let build = |activation: Activation| {
            tch::manual_seed(11);
            let vs = VarStore::new(Device::Cpu);
            let config = MlpConfig {
                hidden_dim: 32,
                layers: 2,
                layer_norm: false,
                activation,
            };
            let mlp = Mlp::new(&vs.root(), &config, 8, 4).unwrap();
            (vs, mlp)
        };
        let (relu_vs, relu) = build(Activation::Relu);
        let (elu_vs, elu) = build(Activation::Elu);
        let (_tanh_vs, tanh) = build(Activation::Tanh);
        assert_eq!(
            (relu.activation(), elu.activation(), tanh.activation()),
            (Activation::Relu, Activation::Elu, Activation::Tanh)
        );
        let vars = relu_vs.variables();
        assert!(
            vars["fc0.weight"].equal(&elu_vs.variables()["fc0.weight"]),
            "same seed, same weights"
        );
        // By hand: out(act(fc0(x))).
        let hidden = x.matmul(&vars["fc0.weight"].tr()) + &vars["fc0.bias"];
        let by_hand = |h: Tensor| h.matmul(&vars["out.weight"].tr()) + &vars["out.bias"];
        let close = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]) < 1e-5;
        assert!(close(&relu.forward(&x), &by_hand(hidden.relu())));
        assert!(close(&elu.forward(&x), &by_hand(hidden.elu())));
        assert!(close(&tanh.forward(&x), &by_hand(hidden.tanh())));
        assert!(
            !close(&relu.forward(&x), &elu.forward(&x)),
            "ELU differs from ReLU"
        );
    }
}
