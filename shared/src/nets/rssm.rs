//! The CoRAL networks (Becker et al., "Combining Reconstruction and Contrastive Methods
//! for Multimodal Representations in RL", Appendix B) shared by the learner and the
//! actors (feature `nets`): the per-modality encoders (the Ha & Schmidhuber conv encoder
//! for 64×64 images, an ELU MLP for proprio), the recurrent state-space model ([`Rssm`]:
//! GRU deterministic path, Gaussian prior and posterior with a minimum std), its filter
//! for acting online ([`Rssm::filter_step`]) and its batched sequence pass
//! ([`Rssm::observe`]), the image decoder, and [`CoralPolicyNet`], the part the actors
//! run (encoders → RSSM filter → SAC actor on `[h_t, mean of s_t]`).
//!
//! Noise is an explicit argument everywhere (`None` takes the mean), so the filter run
//! step by step and the batched pass give the same numbers for the same noise.
//!
//! VarStore paths of [`CoralPolicyNet`]: `image_encoder.*`, `proprio_encoder.*`,
//! `rssm.*`, `actor_proprio_projection.*` (Concat only), `actor.*`.

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use super::modules::{ImageEncoder, Mlp};
use super::{NetError, ObsDims, ObsTensors};
use crate::config::network::Modality;

pub use crate::config::network::{
    Activation, CoralEncoderConfig, CoralNetworkConfig, HeadConfig, RssmConfig,
};

impl Activation {
    /// Applies it.
    pub fn apply(self, x: &Tensor) -> Tensor {
        match self {
            Activation::Elu => x.elu(),
            Activation::Tanh => x.tanh(),
            Activation::Relu => x.relu(),
        }
    }
}

/// The matching up-convolutional decoder: Linear to 32 d, then 5×5, 5×5, 6×6, 6×6
/// transposed convolutions with stride 2 (4d, 2d, d, C channels, ELU between) to the mean
/// of a `C × 64 × 64` image in `pixels / 255 − 0.5` units.
#[derive(Debug)]
pub struct ConvDecoder {
    input: nn::Linear,
    deconvs: Vec<nn::ConvTranspose2D>,
    depth: i64,
}

impl ConvDecoder {
    /// Builds it from latents of length `latent_dim` to `channels × 64 × 64`.
    pub fn new(path: &nn::Path<'_>, latent_dim: i64, channels: i64, depth: i64) -> Self {
        let input = nn::linear(path / "fc", latent_dim, 32 * depth, Default::default());
        let widths = [
            (32 * depth, 4 * depth, 5),
            (4 * depth, 2 * depth, 5),
            (2 * depth, depth, 6),
            (depth, channels, 6),
        ];
        let deconvs = widths
            .iter()
            .enumerate()
            .map(|(index, &(i, o, k))| {
                let config = nn::ConvTransposeConfig {
                    stride: 2,
                    ..Default::default()
                };
                nn::conv_transpose2d(path / format!("deconv{index}"), i, o, k, config)
            })
            .collect();
        ConvDecoder {
            input,
            deconvs,
            depth,
        }
    }

    /// `[N, latent]` → `[N, C, 64, 64]`.
    pub fn forward(&self, latent: &Tensor) -> Tensor {
        let n = latent.size()[0];
        let mut x = self.input.forward(latent).view([n, 32 * self.depth, 1, 1]);
        let last = self.deconvs.len() - 1;
        for (index, deconv) in self.deconvs.iter().enumerate() {
            x = deconv.forward(&x);
            if index < last {
                x = x.elu();
            }
        }
        x
    }
}

/// The per-modality encoders of CoRAL, in the config's modality order.
#[derive(Debug)]
pub struct CoralEncoders {
    modalities: Vec<Modality>,
    /// The image encoder, when the RSSM sees images.
    pub image: Option<ImageEncoder>,
    /// The proprio encoder, when the RSSM sees proprio.
    pub proprio: Option<Mlp>,
}

impl CoralEncoders {
    /// Builds them under `path` (`image_encoder`, `proprio_encoder`).
    pub fn new(
        path: &nn::Path<'_>,
        config: &CoralNetworkConfig,
        dims: &ObsDims,
    ) -> Result<Self, NetError> {
        let mut encoders = CoralEncoders {
            modalities: config.modalities.clone(),
            image: None,
            proprio: None,
        };
        let e = &config.encoder;
        for modality in &config.modalities {
            match modality {
                Modality::Image => {
                    let (channels, _, _) = dims
                        .image
                        .ok_or(NetError::MissingModality(Modality::Image))?;
                    encoders.image = Some(ImageEncoder::dreamer(
                        &(path / "image_encoder"),
                        channels,
                        e.image_size,
                        e.conv_depth,
                    )?);
                }
                Modality::Proprio => {
                    encoders.proprio = Some(Mlp::dense(
                        &(path / "proprio_encoder"),
                        dims.proprio,
                        e.vector_layers,
                        e.vector_hidden_dim,
                        None,
                        Activation::Elu,
                        false,
                    )?);
                }
                Modality::State => {
                    return Err(NetError::BadConfig(
                        "coral does not encode the privileged state",
                    ));
                }
            }
        }
        Ok(encoders)
    }

    /// The modalities, in order.
    pub fn modalities(&self) -> &[Modality] {
        &self.modalities
    }

    /// Output length of each modality's encoder, in order.
    pub fn output_dims(&self) -> Vec<i64> {
        self.modalities
            .iter()
            .map(|m| match m {
                Modality::Image => self.image.as_ref().map_or(0, |e| e.output_dim),
                Modality::Proprio => self.proprio.as_ref().map_or(0, |e| e.output_dim),
                Modality::State => 0,
            })
            .collect()
    }

    /// Per-modality embeddings of `[N, ..]` observations (images already cropped to the
    /// encoder's size), in modality order.
    pub fn forward(&self, obs: &ObsTensors) -> Result<Vec<Tensor>, NetError> {
        obs.encode_each(&self.modalities, |modality, input| match modality {
            Modality::Image => self.image.as_ref().map(|e| e.forward(input)),
            Modality::Proprio => self.proprio.as_ref().map(|e| e.forward(input)),
            Modality::State => None,
        })
    }
}

/// A diagonal Gaussian.
#[derive(Debug)]
pub struct Gaussian {
    /// Mean.
    pub mean: Tensor,
    /// Standard deviation (at least the RSSM's `min_std`).
    pub std: Tensor,
}

impl Gaussian {
    /// `mean + std · noise`, or the mean without noise.
    pub fn sample(&self, noise: Option<&Tensor>) -> Tensor {
        match noise {
            Some(noise) => &self.mean + &self.std * noise,
            None => self.mean.shallow_clone(),
        }
    }

    /// The same distribution cut from the graph.
    pub fn detach(&self) -> Gaussian {
        Gaussian {
            mean: self.mean.detach(),
            std: self.std.detach(),
        }
    }

    /// `KL(self ‖ other)` summed over the last dimension.
    pub fn kl(&self, other: &Gaussian) -> Tensor {
        let var_ratio = (&self.std / &other.std).square();
        let mean_term = ((&self.mean - &other.mean) / &other.std).square();
        ((var_ratio + mean_term - 1.0) - (&self.std / &other.std).square().log()).sum_dim_intlist(
            [-1i64].as_slice(),
            false,
            Kind::Float,
        ) * 0.5
    }
}

/// The RSSM's state at one step: deterministic `h_t` and stochastic `s_t`.
#[derive(Debug)]
pub struct RssmState {
    /// `[B, deter]`.
    pub deter: Tensor,
    /// `[B, stoch]`.
    pub stoch: Tensor,
}

impl RssmState {
    /// `[h, s]`, `[B, deter + stoch]`.
    pub fn latent(&self) -> Tensor {
        Tensor::cat(&[&self.deter, &self.stoch], -1)
    }

    /// A shallow copy.
    pub fn shallow_clone(&self) -> RssmState {
        RssmState {
            deter: self.deter.shallow_clone(),
            stoch: self.stoch.shallow_clone(),
        }
    }
}

/// What [`Rssm::observe`] returns, every tensor `[B, L, ..]`.
#[derive(Debug)]
pub struct Rollout {
    /// `h_t`.
    pub deter: Tensor,
    /// Posterior `q(s_t | h_t, e_t)`.
    pub posterior: Gaussian,
    /// Prior `p(s_t | h_t)`.
    pub prior: Gaussian,
    /// Posterior samples (the state carried forward).
    pub posterior_sample: Tensor,
    /// Prior samples (P-CoRAL's one-step-ahead predictions).
    pub prior_sample: Tensor,
}

impl Rollout {
    /// `[h_t, mean of s_t]`, the representation the SAC actor and critic see.
    pub fn features(&self) -> Tensor {
        Tensor::cat(&[&self.deter, &self.posterior.mean], -1)
    }
}

/// The recurrent state-space model: `h_t = GRU(ψ_det(s_{t−1}, a_{t−1}), h_{t−1})`,
/// prior `p(s_t | h_t) = ψ_dyn(h_t)`, posterior `q(s_t | h_t, e_t) = ψ_var(h_t, e_t)`,
/// std = softplus(·) + min_std. The GRU is PyTorch's `GRUCell` (`gru_ih`, `gru_hh`).
#[derive(Debug)]
pub struct Rssm {
    input: Mlp,
    gru_ih: nn::Linear,
    gru_hh: nn::Linear,
    prior_net: Mlp,
    posterior_net: Mlp,
    /// `h` size.
    pub deter_dim: i64,
    /// `s` size.
    pub stoch_dim: i64,
    min_std: f64,
}

impl Rssm {
    /// Builds it under `path` for embeddings of length `embed_dim` and actions of
    /// `action_dim`.
    pub fn new(
        path: &nn::Path<'_>,
        config: &RssmConfig,
        embed_dim: i64,
        action_dim: i64,
    ) -> Result<Self, NetError> {
        let (d, s, w, layers) = (
            config.deter_dim,
            config.stoch_dim,
            config.hidden_dim,
            config.hidden_layers,
        );
        let input = Mlp::dense(
            &(path / "input"),
            s + action_dim,
            layers,
            w,
            None,
            Activation::Elu,
            false,
        )?;
        let gru_ih = nn::linear(path / "gru_ih", input.output_dim, 3 * d, Default::default());
        let gru_hh = nn::linear(path / "gru_hh", d, 3 * d, Default::default());
        let prior_net = Mlp::dense(
            &(path / "prior"),
            d,
            layers,
            w,
            Some(2 * s),
            Activation::Elu,
            false,
        )?;
        let posterior_net = Mlp::dense(
            &(path / "posterior"),
            d + embed_dim,
            layers,
            w,
            Some(2 * s),
            Activation::Elu,
            false,
        )?;
        Ok(Rssm {
            input,
            gru_ih,
            gru_hh,
            prior_net,
            posterior_net,
            deter_dim: d,
            stoch_dim: s,
            min_std: config.min_std,
        })
    }

    /// The zero state of a batch.
    pub fn initial(&self, batch: i64, device: tch::Device) -> RssmState {
        RssmState {
            deter: Tensor::zeros([batch, self.deter_dim], (Kind::Float, device)),
            stoch: Tensor::zeros([batch, self.stoch_dim], (Kind::Float, device)),
        }
    }

    fn gru(&self, x: &Tensor, h: &Tensor) -> Tensor {
        let gi = self.gru_ih.forward(x).chunk(3, -1);
        let gh = self.gru_hh.forward(h).chunk(3, -1);
        let reset = (&gi[0] + &gh[0]).sigmoid();
        let update = (&gi[1] + &gh[1]).sigmoid();
        let candidate = (&gi[2] + reset * &gh[2]).tanh();
        (-&update + 1.0) * candidate + update * h
    }

    fn gaussian(&self, out: &Tensor) -> Gaussian {
        let parts = out.chunk(2, -1);
        Gaussian {
            mean: parts[0].shallow_clone(),
            std: parts[1].softplus() + self.min_std,
        }
    }

    /// The deterministic path: `h_t` from the previous state and action.
    pub fn deter_step(&self, prev: &RssmState, prev_action: &Tensor) -> Tensor {
        let x = self
            .input
            .forward(&Tensor::cat(&[&prev.stoch, prev_action], -1));
        self.gru(&x, &prev.deter)
    }

    /// The prior `p(s_t | h_t)`.
    pub fn prior(&self, deter: &Tensor) -> Gaussian {
        self.gaussian(&self.prior_net.forward(deter))
    }

    /// The posterior `q(s_t | h_t, e_t)` for the concatenated embeddings `e_t`.
    pub fn posterior(&self, deter: &Tensor, embed: &Tensor) -> Gaussian {
        self.gaussian(
            &self
                .posterior_net
                .forward(&Tensor::cat(&[deter, embed], -1)),
        )
    }

    /// One filter step: the previous state and action are zeroed where `first` (`[B]`,
    /// 1.0 at an episode's first step) is set, then `h_t`, the posterior and the new state
    /// (posterior sample with `noise`, or its mean). Returns the state and the posterior.
    pub fn filter_step(
        &self,
        prev: &RssmState,
        prev_action: &Tensor,
        embed: &Tensor,
        first: &Tensor,
        noise: Option<&Tensor>,
    ) -> (RssmState, Gaussian) {
        let keep = (-first.to_kind(Kind::Float) + 1.0).unsqueeze(-1);
        let prev = RssmState {
            deter: &prev.deter * &keep,
            stoch: &prev.stoch * &keep,
        };
        let deter = self.deter_step(&prev, &(prev_action * &keep));
        let posterior = self.posterior(&deter, embed);
        let stoch = posterior.sample(noise);
        (RssmState { deter, stoch }, posterior)
    }

    /// The batched pass over sub-sequences: embeddings `[B, L, E]`, the actions leading to
    /// each step `[B, L, A]`, first flags `[B, L]`, optional noise `[B, L, S]` for the
    /// posterior and the prior samples. Starts from the zero state (a sub-sequence that
    /// does not begin an episode starts from zero too, as in Dreamer).
    pub fn observe(
        &self,
        embed: &Tensor,
        action: &Tensor,
        first: &Tensor,
        posterior_noise: Option<&Tensor>,
        prior_noise: Option<&Tensor>,
    ) -> Rollout {
        let (b, l) = (embed.size()[0], embed.size()[1]);
        let mut state = self.initial(b, embed.device());
        let mut out: [Vec<Tensor>; 7] = Default::default();
        for t in 0..l {
            let noise_t = posterior_noise.map(|n| n.select(1, t));
            let (next, posterior) = self.filter_step(
                &state,
                &action.select(1, t),
                &embed.select(1, t),
                &first.select(1, t),
                noise_t.as_ref(),
            );
            let prior = self.prior(&next.deter);
            let prior_sample = prior.sample(prior_noise.map(|n| n.select(1, t)).as_ref());
            let parts = [
                next.deter.shallow_clone(),
                posterior.mean,
                posterior.std,
                prior.mean,
                prior.std,
                next.stoch.shallow_clone(),
                prior_sample,
            ];
            for (list, part) in out.iter_mut().zip(parts) {
                list.push(part);
            }
            state = next;
        }
        let [
            deter,
            post_mean,
            post_std,
            prior_mean,
            prior_std,
            post_sample,
            prior_sample,
        ] = out.map(|list| Tensor::stack(&list, 1));
        Rollout {
            deter,
            posterior: Gaussian {
                mean: post_mean,
                std: post_std,
            },
            prior: Gaussian {
                mean: prior_mean,
                std: prior_std,
            },
            posterior_sample: post_sample,
            prior_sample,
        }
    }
}

/// Crops `[B, L, C, H, W]` frames to `size × size`, the same window for every step of a
/// sub-sequence: at `offsets[b] = (top, left)`, or the centre when `offsets` is None.
/// Returns `[B, L, C, size, size]`.
pub fn crop_sequences(
    frames: &Tensor,
    size: i64,
    offsets: Option<&[(i64, i64)]>,
) -> Result<Tensor, NetError> {
    let dims = frames.size();
    if dims.len() != 5 {
        return Err(NetError::BadConfig(
            "crop_sequences takes [B, L, C, H, W] frames",
        ));
    }
    let (h, w) = (dims[3], dims[4]);
    if h < size || w < size {
        return Err(NetError::ImageTooSmall {
            height: h,
            width: w,
        });
    }
    if h == size && w == size {
        return Ok(frames.shallow_clone());
    }
    let centre = ((h - size) / 2, (w - size) / 2);
    let rows: Vec<Tensor> = (0..dims[0])
        .map(|b| {
            let (top, left) = offsets
                .and_then(|o| o.get(b as usize).copied())
                .unwrap_or(centre);
            let (top, left) = (top.clamp(0, h - size), left.clamp(0, w - size));
            frames.get(b).narrow(2, top, size).narrow(3, left, size)
        })
        .collect();
    Ok(Tensor::stack(&rows, 0))
}

/// The network the actors run for CoRAL: encoders, the RSSM filter, an optional proprio
/// projection (Concat) and the SAC actor on `[h_t, mean of s_t]` with `2|A|` outputs
/// (mean and tanh-squashed log σ). The learner trains the same module in its policy
/// VarStore, so the flat weights of one load into the other.
#[derive(Debug)]
pub struct CoralPolicyNet {
    /// Per-modality encoders.
    pub encoders: CoralEncoders,
    /// The RSSM.
    pub rssm: Rssm,
    /// Concat: Linear(proprio → deter + stoch) appended to the actor's input.
    pub proprio_projection: Option<nn::Linear>,
    /// The actor MLP (outputs: mean, raw log σ).
    pub actor: Mlp,
    action_dim: i64,
    log_std_bounds: (f64, f64),
    image_size: i64,
}

impl CoralPolicyNet {
    /// Builds it for `dims` under `path`.
    pub fn new(
        path: &nn::Path<'_>,
        config: &CoralNetworkConfig,
        dims: &ObsDims,
    ) -> Result<Self, NetError> {
        config.validate()?;
        if dims.action <= 0 {
            return Err(NetError::BadConfig("action size must be positive"));
        }
        let encoders = CoralEncoders::new(path, config, dims)?;
        let embed_dim: i64 = encoders.output_dims().iter().sum();
        let rssm = Rssm::new(&(path / "rssm"), &config.rssm, embed_dim, dims.action)?;
        let latent = config.latent_dim();
        let proprio_projection = if config.concat_proprio {
            if dims.proprio <= 0 {
                return Err(NetError::MissingModality(Modality::Proprio));
            }
            Some(nn::linear(
                path / "actor_proprio_projection",
                dims.proprio,
                latent,
                Default::default(),
            ))
        } else {
            None
        };
        let input = if config.concat_proprio {
            2 * latent
        } else {
            latent
        };
        let actor = Mlp::head(&(path / "actor"), &config.actor, input, 2 * dims.action)?;
        Ok(CoralPolicyNet {
            encoders,
            rssm,
            proprio_projection,
            actor,
            action_dim: dims.action,
            log_std_bounds: config.log_std_bounds,
            image_size: config.encoder.image_size,
        })
    }

    /// Side of the images the encoder takes (frames are cropped to it).
    pub fn image_size(&self) -> i64 {
        self.image_size
    }

    /// The actor's input: the features, with the projected proprio appended (Concat).
    pub fn actor_input(
        &self,
        features: &Tensor,
        proprio: Option<&Tensor>,
    ) -> Result<Tensor, NetError> {
        match &self.proprio_projection {
            Some(projection) => {
                let proprio = proprio.ok_or(NetError::MissingModality(Modality::Proprio))?;
                Ok(Tensor::cat(&[features, &projection.forward(proprio)], -1))
            }
            None => Ok(features.shallow_clone()),
        }
    }

    /// The actor's Gaussian before the tanh: `(mean, log σ)`, log σ within the bounds.
    pub fn actor_distribution(&self, input: &Tensor) -> (Tensor, Tensor) {
        let out = self.actor.forward(input);
        let mean = out.narrow(-1, 0, self.action_dim);
        let (lo, hi) = self.log_std_bounds;
        let log_std = (out.narrow(-1, self.action_dim, self.action_dim).tanh() + 1.0)
            * (0.5 * (hi - lo))
            + lo;
        (mean, log_std)
    }

    /// One acting step for a batch of env slots: images `[B, C, H, W]` are centre-cropped,
    /// the filter advances from `prev` with the previous actions (reset where `first`),
    /// and the actor returns `tanh(mean + σ · action_noise)` (`tanh(mean)` without noise).
    /// `state_noise` samples the posterior state as in training (None: its mean).
    pub fn act_step(
        &self,
        prev: &RssmState,
        prev_action: &Tensor,
        obs: &ObsTensors,
        first: &Tensor,
        state_noise: Option<&Tensor>,
        action_noise: Option<&Tensor>,
    ) -> Result<(RssmState, Tensor), NetError> {
        let image = match &obs.image {
            Some(image) if self.encoders.image.is_some() => {
                Some(crop_sequences(&image.unsqueeze(1), self.image_size, None)?.squeeze_dim(1))
            }
            _ => None,
        };
        let cropped = ObsTensors {
            image,
            proprio: obs.proprio.as_ref().map(Tensor::shallow_clone),
            state: None,
        };
        let embed = Tensor::cat(&self.encoders.forward(&cropped)?, -1);
        let (state, posterior) =
            self.rssm
                .filter_step(prev, prev_action, &embed, first, state_noise);
        let features = Tensor::cat(&[&state.deter, &posterior.mean], -1);
        let input = self.actor_input(&features, obs.proprio.as_ref())?;
        let (mean, log_std) = self.actor_distribution(&input);
        let action = match action_noise {
            Some(noise) => (mean + log_std.exp() * noise).tanh(),
            None => mean.tanh(),
        };
        Ok((state, action))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::network::NetworkConfigError;
    use tch::Device;
    use tch::nn::VarStore;

    fn small() -> CoralNetworkConfig {
        let mut config = CoralNetworkConfig::default();
        config.encoder.conv_depth = 4;
        config.encoder.vector_hidden_dim = 16;
        config.rssm = RssmConfig {
            deter_dim: 12,
            stoch_dim: 5,
            hidden_dim: 16,
            hidden_layers: 2,
            min_std: 0.1,
        };
        config.actor.hidden_dim = 16;
        config
    }

    fn dims() -> ObsDims {
        ObsDims {
            image: Some((3, 70, 70)),
            proprio: 4,
            state: 2,
            action: 3,
        }
    }

    #[test]
    fn concat_observes_proprio_outside_the_rssm() {
        let mut config = CoralNetworkConfig::default();
        assert_eq!(
            config.observed_modalities(),
            vec![Modality::Image, Modality::Proprio]
        );
        config.modalities = vec![Modality::Image];
        assert_eq!(config.observed_modalities(), vec![Modality::Image]);
        config.concat_proprio = true;
        assert_eq!(
            config.observed_modalities(),
            vec![Modality::Image, Modality::Proprio]
        );
    }

    #[test]
    fn encoder_decoder_and_rssm_shapes() {
        tch::manual_seed(1);
        let vs = VarStore::new(Device::Cpu);
        let config = small();
        let net = CoralPolicyNet::new(&vs.root(), &config, &dims()).unwrap();
        assert_eq!(net.encoders.output_dims(), vec![32 * 4, 16]);
        let images = Tensor::randint(256, [6, 3, 64, 64], (Kind::Uint8, Device::Cpu));
        assert_eq!(
            net.encoders.image.as_ref().unwrap().forward(&images).size(),
            vec![6, 128]
        );
        let decoder = ConvDecoder::new(&(vs.root() / "decoder"), 17, 3, 4);
        assert_eq!(
            decoder
                .forward(&Tensor::zeros([6, 17], (Kind::Float, Device::Cpu)))
                .size(),
            vec![6, 3, 64, 64]
        );
        let (b, l) = (2i64, 5i64);
        let embed = Tensor::randn([b, l, 144], (Kind::Float, Device::Cpu));
        let action = Tensor::rand([b, l, 3], (Kind::Float, Device::Cpu));
        let first = Tensor::zeros([b, l], (Kind::Float, Device::Cpu));
        let rollout = net.rssm.observe(&embed, &action, &first, None, None);
        assert_eq!(rollout.deter.size(), vec![b, l, 12]);
        assert_eq!(rollout.posterior.mean.size(), vec![b, l, 5]);
        assert_eq!(rollout.prior.std.size(), vec![b, l, 5]);
        assert_eq!(rollout.features().size(), vec![b, l, 17]);
        assert!(rollout.posterior.std.min().double_value(&[]) >= 0.1);
        let frames = Tensor::randint(256, [b, l, 3, 70, 70], (Kind::Uint8, Device::Cpu));
        let centre = crop_sequences(&frames, 64, None).unwrap();
        assert_eq!(centre.size(), vec![b, l, 3, 64, 64]);
        assert!(centre.equal(&frames.narrow(3, 3, 64).narrow(4, 3, 64)));
        let moved = crop_sequences(&frames, 64, Some(&[(0, 6), (6, 0)])).unwrap();
        assert!(
            moved
                .get(1)
                .equal(&frames.get(1).narrow(2, 6, 64).narrow(3, 0, 64)),
            "one window per sequence"
        );
        assert!(crop_sequences(&frames, 80, None).is_err());
    }

    #[test]
    fn filter_step_by_step_equals_the_batched_pass() {
        tch::manual_seed(2);
        let vs = VarStore::new(Device::Cpu);
        let net = CoralPolicyNet::new(&vs.root(), &small(), &dims()).unwrap();
        let (b, l) = (3i64, 6i64);
        let options = (Kind::Float, Device::Cpu);
        let embed = Tensor::randn([b, l, 144], options);
        let action = Tensor::rand([b, l, 3], options);
        // An episode starts mid-sequence in row 1: the state must reset there.
        let first = Tensor::zeros([b, l], options);
        let _ = first.get(1).get(3).fill_(1.0);
        let noise = Tensor::randn([b, l, 5], options);
        let rollout = net
            .rssm
            .observe(&embed, &action, &first, Some(&noise), None);
        let mut state = net.rssm.initial(b, Device::Cpu);
        for t in 0..l {
            let (next, posterior) = net.rssm.filter_step(
                &state,
                &action.select(1, t),
                &embed.select(1, t),
                &first.select(1, t),
                Some(&noise.select(1, t)),
            );
            let diff = (&next.deter - rollout.deter.select(1, t))
                .abs()
                .max()
                .double_value(&[]);
            assert!(diff < 1e-6, "h at step {t} differs by {diff}");
            let diff = (&posterior.mean - rollout.posterior.mean.select(1, t))
                .abs()
                .max()
                .double_value(&[]);
            assert!(diff < 1e-6, "posterior mean at step {t} differs by {diff}");
            assert!(
                (&next.stoch - rollout.posterior_sample.select(1, t))
                    .abs()
                    .max()
                    .double_value(&[])
                    < 1e-6
            );
            state = next;
        }
        // The reset makes row 1 from step 3 on equal to a fresh sequence started there.
        let tail = net.rssm.observe(
            &embed.narrow(0, 1, 1).narrow(1, 3, 3),
            &action.narrow(0, 1, 1).narrow(1, 3, 3),
            &Tensor::from_slice(&[1.0f32, 0.0, 0.0]).view([1, 3]),
            Some(&noise.narrow(0, 1, 1).narrow(1, 3, 3)),
            None,
        );
        let diff = (tail.deter.get(0) - rollout.deter.get(1).narrow(0, 3, 3))
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-6, "first flag does not reset: {diff}");
    }

    #[test]
    fn kl_of_known_gaussians() {
        let p = Gaussian {
            mean: Tensor::from_slice(&[0.0f32, 1.0]),
            std: Tensor::from_slice(&[1.0f32, 2.0]),
        };
        let q = Gaussian {
            mean: Tensor::from_slice(&[1.0f32, 1.0]),
            std: Tensor::from_slice(&[1.0f32, 1.0]),
        };
        // KL(p‖q) = Σ log(σq/σp) + (σp² + (μp − μq)²)/(2σq²) − 1/2: (0 + 1 − 1/2) + (log ½ + 2 − 1/2)
        let want = (1.0 - 0.5) + ((0.5f64).ln() + 2.0 - 0.5);
        assert!((p.kl(&q).double_value(&[]) - want).abs() < 1e-5);
        assert!(p.kl(&p).double_value(&[]).abs() < 1e-6);
    }

    #[test]
    fn concat_and_bad_configs() {
        let vs = VarStore::new(Device::Cpu);
        let mut concat = small();
        concat.modalities = vec![Modality::Image];
        concat.concat_proprio = true;
        let net = CoralPolicyNet::new(&vs.root(), &concat, &dims()).unwrap();
        assert!(
            vs.variables()
                .contains_key("actor_proprio_projection.weight")
        );
        assert!(
            !vs.variables()
                .keys()
                .any(|k| k.starts_with("proprio_encoder"))
        );
        assert_eq!(vs.variables()["actor.fc0.weight"].size(), vec![16, 34]);
        let obs = ObsTensors {
            image: Some(Tensor::randint(
                256,
                [2, 3, 70, 70],
                (Kind::Uint8, Device::Cpu),
            )),
            proprio: Some(Tensor::randn([2, 4], (Kind::Float, Device::Cpu))),
            state: None,
        };
        let state = net.rssm.initial(2, Device::Cpu);
        let first = Tensor::ones([2], (Kind::Float, Device::Cpu));
        let (next, action) = net
            .act_step(
                &state,
                &Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)),
                &obs,
                &first,
                None,
                None,
            )
            .unwrap();
        assert_eq!(action.size(), vec![2, 3]);
        assert_eq!(next.latent().size(), vec![2, 17]);
        assert!(action.abs().max().double_value(&[]) <= 1.0);
        let mut bad = small();
        bad.concat_proprio = true;
        assert!(matches!(
            bad.validate(),
            Err(NetworkConfigError::BadConfig(_))
        ));
        let mut bad = small();
        bad.modalities = vec![Modality::Proprio, Modality::Proprio];
        assert!(matches!(
            bad.validate(),
            Err(NetworkConfigError::DuplicateModality(Modality::Proprio))
        ));
        let mut bad = small();
        bad.encoder.image_size = 48;
        assert!(bad.validate().is_err());
    }
}
