//! tch network modules shared by the learner and the actors (feature `nets`): the MERL
//! encoders, fusion and MLPs ([`modules`]), the CoRAL RSSM, encoders and policy ([`rssm`]),
//! random-shift augmentation ([`augment`]), their
//! serde configs (in [`crate::config::network`]), and the flat-f32 weight format the learner publishes to
//! the actors ([`flat_weights`], [`load_flat_weights`], [`weights_layout_hash`]).

pub mod augment;
pub mod modules;
pub mod rssm;

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

pub use crate::config::network::{
    FusionArchitecture, FusionConfig, ImageEncoderConfig, MlpConfig, Modality, NetworkConfig,
    StdSchedule, VectorEncoderConfig, VectorEncoderKind,
};
use crate::wire::{EnvSpec, Fnv1a};
pub use modules::{Encoders, Fusion, ImageEncoder, Latent, Mlp, PolicyNet, VectorEncoder};

/// Why a network could not be built, run or loaded.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// A network setting (or an input's shape) is out of range or contradicts another;
    /// says which.
    #[error("invalid network config: {0}")]
    BadConfig(&'static str),
    /// A configured modality is not in the task's observations; holds it.
    #[error(
        "modality {0:?} is configured but the task's observations have none (a task with env.dmc.pixels = false has no image)"
    )]
    MissingModality(Modality),
    /// A modality is listed twice; holds it.
    #[error("modality {0:?} is listed twice")]
    DuplicateModality(Modality),
    /// The image is too small for the conv encoder: its layers leave no pixels, or it is
    /// smaller than the crop.
    #[error("a {height}x{width} image is too small for the conv encoder")]
    ImageTooSmall {
        /// The image's height in pixels.
        height: i64,
        /// The image's width in pixels.
        width: i64,
    },
    /// The fusion's `latent_dim` is below the number of modalities (or there is none),
    /// so some branch would get no output.
    #[error("latent_dim {latent_dim} is smaller than the number of modalities {modalities}")]
    LatentTooSmall {
        /// The configured `latent_dim`.
        latent_dim: i64,
        /// The modalities fused.
        modalities: usize,
    },
    /// The weights were flattened from a network of another layout.
    #[error("weights layout hash {got:#018x} does not match this network's {expected:#018x}")]
    LayoutMismatch {
        /// This network's layout hash.
        expected: u64,
        /// The weights' layout hash.
        got: u64,
    },
    /// The number of weights differs from the network's parameter count.
    #[error("{got} weights given, this network has {expected} parameters")]
    WeightCount {
        /// This network's parameter count.
        expected: usize,
        /// Weights given.
        got: usize,
    },
    /// A network config breaks a rule.
    #[error(transparent)]
    Config(#[from] crate::config::network::NetworkConfigError),
    /// A libtorch call failed.
    #[error(transparent)]
    Tch(#[from] tch::TchError),
}

/// Input sizes of the networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsDims {
    /// Stacked image `(frame_stack · channels, height, width)`; None when the task has no
    /// image modality ([`EnvSpec::has_image`]).
    pub image: Option<(i64, i64, i64)>,
    /// Proprio vector length.
    pub proprio: i64,
    /// Privileged state length.
    pub state: i64,
    /// Action length.
    pub action: i64,
}

impl ObsDims {
    /// The sizes a task's [`EnvSpec`] gives.
    pub fn from_spec(spec: &EnvSpec) -> Self {
        ObsDims {
            image: spec.has_image().then(|| {
                (
                    i64::from(spec.frame_stack * spec.image_channels),
                    i64::from(spec.image_height),
                    i64::from(spec.image_width),
                )
            }),
            proprio: i64::from(spec.proprio_size),
            state: i64::from(spec.state_size),
            action: i64::from(spec.action_size),
        }
    }
}

impl ObsDims {
    /// The sizes for networks on single frames (CoRAL's RSSM: the replay's sequences carry
    /// single frames, never stacks): one frame's channels, proprio, state, action.
    pub fn one_frame(spec: &EnvSpec) -> Self {
        ObsDims {
            image: spec.has_image().then(|| {
                (
                    i64::from(spec.image_channels),
                    i64::from(spec.image_height),
                    i64::from(spec.image_width),
                )
            }),
            ..Self::from_spec(spec)
        }
    }
}

/// One batch of observations as tensors; modalities the agent does not use may be None.
#[derive(Debug)]
pub struct ObsTensors {
    /// u8 `[B, S·C, H, W]` stacked frames.
    pub image: Option<Tensor>,
    /// f32 `[B, P]`.
    pub proprio: Option<Tensor>,
    /// f32 `[B, X]`.
    pub state: Option<Tensor>,
}

impl ObsTensors {
    /// The tensor of `modality`, when present.
    pub fn get(&self, modality: Modality) -> Option<&Tensor> {
        match modality {
            Modality::Image => self.image.as_ref(),
            Modality::Proprio => self.proprio.as_ref(),
            Modality::State => self.state.as_ref(),
        }
    }

    /// The one modality dispatch of the encoders: each of `modalities` of these
    /// observations through `encode`, in order; a modality missing from the observations,
    /// or without an encoder (`encode` answers None), is refused.
    pub fn encode_each(
        &self,
        modalities: &[Modality],
        encode: impl Fn(Modality, &Tensor) -> Option<Tensor>,
    ) -> Result<Vec<Tensor>, NetError> {
        modalities
            .iter()
            .map(|&modality| {
                self.get(modality)
                    .and_then(|input| encode(modality, input))
                    .ok_or(NetError::MissingModality(modality))
            })
            .collect()
    }

    /// The same observations with the image replaced (e.g. by its augmented version).
    pub fn with_image(&self, image: Option<Tensor>) -> ObsTensors {
        ObsTensors {
            image,
            proprio: self.proprio.as_ref().map(Tensor::shallow_clone),
            state: self.state.as_ref().map(Tensor::shallow_clone),
        }
    }
}

/// The variables of a VarStore sorted by name: the order of the flat weight format.
pub fn sorted_variables(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    variables
}

/// FNV-1a over every variable's name and shape, in name order: two VarStores with equal
/// hashes accept each other's flat weights.
pub fn weights_layout_hash(vs: &VarStore) -> u64 {
    let mut hash = Fnv1a::new();
    for (name, tensor) in sorted_variables(vs) {
        hash.write(name.as_bytes());
        hash.write(&[0]);
        for dim in tensor.size() {
            hash.write(&dim.to_le_bytes());
        }
        hash.write(&[0xff]);
    }
    hash.finish()
}

/// Number of f32 parameters of a VarStore.
pub fn parameter_count(vs: &VarStore) -> usize {
    vs.variables().values().map(Tensor::numel).sum()
}

/// Every variable as f32, flattened and concatenated in name order.
pub fn flat_weights(vs: &VarStore) -> Result<Vec<f32>, NetError> {
    let variables = sorted_variables(vs);
    let mut out = Vec::with_capacity(variables.iter().map(|(_, t)| t.numel()).sum());
    for (_, tensor) in variables {
        let flat = tensor
            .detach()
            .to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .flatten(0, -1);
        out.extend(Vec::<f32>::try_from(&flat)?);
    }
    Ok(out)
}

/// Loads weights written by [`flat_weights`] from a VarStore with layout hash
/// `layout_hash`; refuses another layout or a wrong length.
pub fn load_flat_weights(
    vs: &mut VarStore,
    layout_hash: u64,
    weights: &[f32],
) -> Result<(), NetError> {
    let expected = weights_layout_hash(vs);
    if expected != layout_hash {
        return Err(NetError::LayoutMismatch {
            expected,
            got: layout_hash,
        });
    }
    let count = parameter_count(vs);
    if count != weights.len() {
        return Err(NetError::WeightCount {
            expected: count,
            got: weights.len(),
        });
    }
    let device = vs.device();
    let mut offset = 0;
    tch::no_grad(|| -> Result<(), NetError> {
        for (_, mut tensor) in sorted_variables(vs) {
            let len = tensor.numel();
            let source = Tensor::f_from_slice(&weights[offset..offset + len])?
                .f_view(tensor.size().as_slice())?
                .f_to_device(device)?
                .f_to_kind(tensor.kind())?;
            tensor.f_copy_(&source)?;
            offset += len;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn build(config: &NetworkConfig) -> VarStore {
        let vs = VarStore::new(Device::Cpu);
        let dims = ObsDims {
            image: Some((6, 24, 24)),
            proprio: 5,
            state: 3,
            action: 2,
        };
        PolicyNet::new(&vs.root(), config, &dims).unwrap();
        vs
    }

    fn small() -> NetworkConfig {
        let mut config = NetworkConfig::default();
        config.mlp.hidden_dim = 16;
        config.mlp.layers = 3;
        config
    }

    #[test]
    fn flat_weights_round_trip_between_policies() {
        tch::manual_seed(1);
        let source = build(&small());
        tch::manual_seed(2);
        let mut target = build(&small());
        let hash = weights_layout_hash(&source);
        assert_eq!(hash, weights_layout_hash(&target));
        let weights = flat_weights(&source).unwrap();
        assert_eq!(weights.len(), parameter_count(&source));
        assert_ne!(weights, flat_weights(&target).unwrap());
        load_flat_weights(&mut target, hash, &weights).unwrap();
        assert_eq!(weights, flat_weights(&target).unwrap());
    }

    #[test]
    fn other_layouts_and_lengths_are_refused() {
        let source = build(&small());
        let mut other_config = small();
        other_config.fusion.latent_dim = 64;
        let mut other = build(&other_config);
        let weights = flat_weights(&source).unwrap();
        let err =
            load_flat_weights(&mut other, weights_layout_hash(&source), &weights).unwrap_err();
        assert!(matches!(err, NetError::LayoutMismatch { .. }), "{err}");
        let hash = weights_layout_hash(&other);
        let err = load_flat_weights(&mut other, hash, &weights[..10]).unwrap_err();
        assert!(
            matches!(err, NetError::WeightCount { got: 10, .. }),
            "{err}"
        );
    }

    #[test]
    fn dims_from_spec_stack_frames() {
        let spec = EnvSpec::new(&crate::wire::EnvSpecParams {
            task: "t",
            image: (3, 84, 84),
            proprio_size: 9,
            state_size: 4,
            action_low: &[-1.0; 2],
            action_high: &[1.0; 2],
            frame_stack: 3,
        })
        .unwrap();
        let dims = ObsDims::from_spec(&spec);
        assert_eq!(dims.image, Some((9, 84, 84)));
        assert_eq!((dims.proprio, dims.state, dims.action), (9, 4, 2));
    }
}
