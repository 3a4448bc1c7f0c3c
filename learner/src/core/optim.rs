//! Adam, PyTorch's formulation (`torch.optim.Adam`, no weight decay, not amsgrad),
//! written over tch tensors so that its moments and step count can go into a checkpoint
//! and come back bit for bit (tch's libtorch optimiser does not expose its state); the
//! one gradient clip ([`Adam::clip_grad_norm`]) and the one Polyak average
//! ([`polyak_update`]) of every agent.

use std::cell::Cell;

use tch::nn::VarStore;
use tch::{Kind, Tensor};

/// `θ̄ ← (1 − τ) θ̄ + τ θ` for every variable of `target` that `source` has by name:
/// target networks (τ = `tau`) and Dreamer's slow value (τ = 1 − decay).
pub fn polyak_update(target: &VarStore, source: &VarStore, tau: f64) {
    let source = source.variables();
    tch::no_grad(|| {
        for (name, mut var) in target.variables() {
            if let Some(src) = source.get(&name) {
                let _ = var.lerp_(src, tau);
            }
        }
    });
}

/// Adam over a named set of parameters.
#[derive(Debug)]
pub struct Adam {
    params: Vec<(String, Tensor)>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    /// Steps taken (a cell: a checkpoint restores it through a shared reference, as it
    /// restores the moments in place).
    steps: Cell<u64>,
    /// Learning rate.
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// Adam over `params` (name, parameter tensor sharing the model's storage).
    pub fn new(params: Vec<(String, Tensor)>, lr: f64, beta1: f64, beta2: f64, eps: f64) -> Self {
        let zeros =
            |params: &[(String, Tensor)]| params.iter().map(|(_, p)| p.zeros_like()).collect();
        Adam {
            exp_avg: zeros(&params),
            exp_avg_sq: zeros(&params),
            params,
            steps: Cell::new(0),
            lr,
            beta1,
            beta2,
            eps,
        }
    }

    /// The parameters it updates.
    pub fn params(&self) -> &[(String, Tensor)] {
        &self.params
    }

    /// Zeroes the gradients of its parameters.
    pub fn zero_grad(&mut self) {
        for (_, param) in &mut self.params {
            param.zero_grad();
        }
    }

    /// L2 norm of all gradients together (0 when none).
    pub fn grad_norm(&self) -> f64 {
        let squares: Vec<Tensor> = self
            .params
            .iter()
            .map(|(_, p)| p.grad())
            .filter(Tensor::defined)
            .map(|g| g.norm())
            .collect();
        if squares.is_empty() {
            return 0.0;
        }
        Tensor::stack(&squares, 0)
            .square()
            .sum(Kind::Float)
            .sqrt()
            .double_value(&[])
    }

    /// The L2 norm of all gradients together before clipping; with `max_norm`, scales
    /// them so that the norm is at most `max_norm` (`torch.nn.utils.clip_grad_norm_`).
    pub fn clip_grad_norm(&self, max_norm: Option<f64>) -> f64 {
        let total = self.grad_norm();
        if let Some(max_norm) = max_norm {
            let factor = max_norm / (total + 1e-6);
            if factor < 1.0 {
                tch::no_grad(|| {
                    for (_, param) in &self.params {
                        let mut grad = param.grad();
                        if grad.defined() {
                            let _ = grad.g_mul_scalar_(factor);
                        }
                    }
                });
            }
        }
        total
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.steps.get()
    }

    /// One Adam step on the current gradients (parameters without one are skipped).
    pub fn step(&mut self) {
        self.steps.set(self.steps.get() + 1);
        let t = self.steps.get() as i32;
        let bias1 = 1.0 - self.beta1.powi(t);
        let bias2 = 1.0 - self.beta2.powi(t);
        tch::no_grad(|| {
            for (((_, param), m), v) in self
                .params
                .iter_mut()
                .zip(&mut self.exp_avg)
                .zip(&mut self.exp_avg_sq)
            {
                let grad = param.grad();
                if !grad.defined() {
                    continue;
                }
                // m ← β1 m + (1 − β1) g;  v ← β2 v + (1 − β2) g²
                let _ = m.lerp_(&grad, 1.0 - self.beta1);
                let _ = v.lerp_(&grad.square(), 1.0 - self.beta2);
                // p ← p − lr/bc1 · m / (√v/√bc2 + ε), as p + m / d with
                // d = (√v/√bc2 + ε) · (−bc1/lr): two temporaries, the rest in place.
                let mut denom = v.sqrt();
                let _ = denom.g_div_scalar_(bias2.sqrt());
                let _ = denom.g_add_scalar_(self.eps);
                let _ = denom.g_mul_scalar_(-bias1 / self.lr);
                let _ = param.addcdiv_(m, &denom);
            }
        });
    }

    /// Its state as named tensors (`{prefix}m.{name}`, `{prefix}v.{name}`), for a
    /// checkpoint; the step count is saved separately.
    pub fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for (((name, _), m), v) in self.params.iter().zip(&self.exp_avg).zip(&self.exp_avg_sq) {
            out.push((format!("{prefix}m.{name}"), m.shallow_clone()));
            out.push((format!("{prefix}v.{name}"), v.shallow_clone()));
        }
        out
    }

    /// Restores the state from named tensors written by [`Adam::state_tensors`].
    pub fn load_state(
        &self,
        prefix: &str,
        tensors: &std::collections::HashMap<String, Tensor>,
        step: u64,
    ) -> Result<(), String> {
        for (((name, _), m), v) in self.params.iter().zip(&self.exp_avg).zip(&self.exp_avg_sq) {
            // A shallow clone shares the moment's storage: copying into it restores it.
            let (m, v) = (&mut m.shallow_clone(), &mut v.shallow_clone());
            for (moment, key) in [
                (m, format!("{prefix}m.{name}")),
                (v, format!("{prefix}v.{name}")),
            ] {
                let source = tensors
                    .get(&key)
                    .ok_or_else(|| format!("optimiser state {key} is missing"))?;
                if source.size() != moment.size() {
                    return Err(format!(
                        "optimiser state {key} has shape {:?}, expected {:?}",
                        source.size(),
                        moment.size()
                    ));
                }
                tch::no_grad(|| moment.copy_(source));
            }
        }
        self.steps.set(step);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn matches_hand_computed_adam_steps() {
        // f(x) = Σ x², grad 2x. First Adam step moves every coordinate by lr·sign(grad).
        let x = Tensor::from_slice(&[1.0f32, -2.0, 0.5]).set_requires_grad(true);
        let mut adam = Adam::new(vec![("x".into(), x.shallow_clone())], 0.1, 0.9, 0.999, 1e-8);
        adam.zero_grad();
        x.square().sum(Kind::Float).backward();
        adam.step();
        let after: Vec<f32> = Vec::try_from(&x.detach()).unwrap();
        for (got, want) in after.iter().zip([0.9f32, -1.9, 0.4]) {
            assert!((got - want).abs() < 1e-5, "{after:?}");
        }
        // Second step by the formula, in f64.
        let (b1, b2, lr) = (0.9f64, 0.999f64, 0.1f64);
        let mut expected = Vec::new();
        for (x0, x1) in [1.0f64, -2.0, 0.5].iter().zip(&after) {
            let (g0, g1) = (2.0 * x0, 2.0 * f64::from(*x1));
            let m = b1 * (1.0 - b1) * g0 + (1.0 - b1) * g1;
            let v = b2 * (1.0 - b2) * g0 * g0 + (1.0 - b2) * g1 * g1;
            let (mh, vh) = (m / (1.0 - b1 * b1), v / (1.0 - b2 * b2));
            expected.push(f64::from(*x1) - lr * mh / (vh.sqrt() + 1e-8));
        }
        adam.zero_grad();
        x.square().sum(Kind::Float).backward();
        assert!(
            (adam.grad_norm()
                - (after
                    .iter()
                    .map(|v| 4.0 * f64::from(*v).powi(2))
                    .sum::<f64>())
                .sqrt())
            .abs()
                < 1e-4
        );
        adam.step();
        let got: Vec<f32> = Vec::try_from(&x.detach()).unwrap();
        for (got, want) in got.iter().zip(expected) {
            assert!((f64::from(*got) - want).abs() < 1e-5);
        }
        assert_eq!(adam.steps(), 2);
    }

    #[test]
    fn state_round_trips() {
        let x = Tensor::ones([4], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let mut adam = Adam::new(vec![("x".into(), x.shallow_clone())], 0.1, 0.9, 0.999, 1e-8);
        x.sum(Kind::Float).backward();
        adam.step();
        let saved: std::collections::HashMap<String, Tensor> = adam
            .state_tensors("opt.")
            .into_iter()
            .map(|(k, t)| (k, t.copy()))
            .collect();
        let y = Tensor::ones([4], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let other = Adam::new(vec![("x".into(), y.shallow_clone())], 0.1, 0.9, 0.999, 1e-8);
        other.load_state("opt.", &saved, adam.steps()).unwrap();
        assert!(
            other.exp_avg[0].equal(&adam.exp_avg[0])
                && other.exp_avg_sq[0].equal(&adam.exp_avg_sq[0])
        );
        assert!(
            other
                .load_state("nope.", &saved, 1)
                .unwrap_err()
                .contains("nope.m.x")
        );
    }
}
