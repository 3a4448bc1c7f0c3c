//! The one twin-Q critic of the workspace (Fujimoto et al. 2018's clipped double Q):
//! two MLPs on `[latent, action]`, for MERL, DrQ-v2, DDPG-state, SAC-state and CoRAL.
//! CoRAL's critics may also see the proprioception through a linear projection
//! concatenated to the latent (`concat_proprio`, Table 3's "Concat").

use mmrl_shared::nets::rssm::HeadConfig;
use mmrl_shared::nets::{Mlp, MlpConfig, Modality, NetError};
use tch::Tensor;
use tch::nn::{self, Module};

/// Q1 and Q2 (VarStore paths `q1.*`, `q2.*`, and `proprio_projection.*` with one).
#[derive(Debug)]
pub struct TwinQ {
    proprio_projection: Option<nn::Linear>,
    /// Q1.
    pub q1: Mlp,
    /// Q2.
    pub q2: Mlp,
}

impl TwinQ {
    /// MERL's and its baselines' critics under `path`: two [`Mlp::new`] on
    /// `[latent, action]`.
    pub fn new(
        path: &nn::Path<'_>,
        mlp: &MlpConfig,
        latent: i64,
        action: i64,
    ) -> Result<Self, NetError> {
        Ok(TwinQ {
            proprio_projection: None,
            q1: Mlp::new(&(path / "q1"), mlp, latent + action, 1)?,
            q2: Mlp::new(&(path / "q2"), mlp, latent + action, 1)?,
        })
    }

    /// CoRAL's critics under `path`: two [`Mlp::head`] on `[latent, W·proprio, action]`
    /// when `proprio` (its size) is given, the projection `W` to the latent's width,
    /// otherwise on `[latent, action]`.
    pub fn coral(
        path: &nn::Path<'_>,
        head: &HeadConfig,
        latent: i64,
        proprio: Option<i64>,
        action: i64,
    ) -> Result<Self, NetError> {
        let proprio_projection = proprio.map(|size| {
            nn::linear(
                path / "proprio_projection",
                size,
                latent,
                Default::default(),
            )
        });
        let input = if proprio.is_some() {
            2 * latent
        } else {
            latent
        } + action;
        Ok(TwinQ {
            proprio_projection,
            q1: Mlp::head(&(path / "q1"), head, input, 1)?,
            q2: Mlp::head(&(path / "q2"), head, input, 1)?,
        })
    }

    /// `(Q1, Q2)`, each `[B]`, of a critic without a proprio projection.
    pub fn forward(&self, latent: &Tensor, action: &Tensor) -> (Tensor, Tensor) {
        let input = Tensor::cat(&[latent, action], -1);
        (
            self.q1.forward(&input).squeeze_dim(-1),
            self.q2.forward(&input).squeeze_dim(-1),
        )
    }

    /// `(Q1, Q2)` of any critic: `proprio` is needed by one with a projection and
    /// ignored otherwise.
    pub fn forward_with_proprio(
        &self,
        latent: &Tensor,
        proprio: Option<&Tensor>,
        action: &Tensor,
    ) -> Result<(Tensor, Tensor), NetError> {
        match &self.proprio_projection {
            Some(projection) => {
                let proprio = proprio.ok_or(NetError::MissingModality(Modality::Proprio))?;
                let latent = Tensor::cat(&[latent, &projection.forward(proprio)], -1);
                Ok(self.forward(&latent, action))
            }
            None => Ok(self.forward(latent, action)),
        }
    }
}
