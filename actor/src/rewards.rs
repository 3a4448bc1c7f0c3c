//! The suite's reward shaping: `tolerance` and its sigmoids, as in dm_control's
//! `utils/rewards.py` (the same floating-point operations in the same order).

/// The shape of the fall-off outside the bounds; each is scaled so that its value at
/// distance 1 (one margin out) is `value_at_margin`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sigmoid {
    /// `exp(-0.5 (x s)^2)`.
    Gaussian,
    /// `1 / cosh(x s)`.
    Hyperbolic,
    /// `1 / ((x s)^2 + 1)`.
    LongTail,
    /// `1 / (|x| s + 1)`.
    Reciprocal,
    /// `(1 + cos(pi x s)) / 2` inside `|x s| < 1`, else 0.
    Cosine,
    /// `1 - x s` inside `|x s| < 1`, else 0.
    Linear,
    /// `1 - (x s)^2` inside `|x s| < 1`, else 0.
    Quadratic,
    /// `1 - tanh(x s)^2`.
    TanhSquared,
}

/// dm_control's default `value_at_margin`.
pub const DEFAULT_VALUE_AT_MARGIN: f64 = 0.1;

fn sigmoid(x: f64, value_at_1: f64, kind: Sigmoid) -> f64 {
    use std::f64::consts::PI;
    match kind {
        Sigmoid::Gaussian => {
            let scale = (-2.0 * value_at_1.ln()).sqrt();
            (-0.5 * (x * scale).powi(2)).exp()
        }
        Sigmoid::Hyperbolic => {
            let scale = (1.0 / value_at_1).acosh();
            1.0 / (x * scale).cosh()
        }
        Sigmoid::LongTail => {
            let scale = (1.0 / value_at_1 - 1.0).sqrt();
            1.0 / ((x * scale).powi(2) + 1.0)
        }
        Sigmoid::Reciprocal => {
            let scale = 1.0 / value_at_1 - 1.0;
            1.0 / (x.abs() * scale + 1.0)
        }
        Sigmoid::Cosine => {
            let scale = (2.0 * value_at_1 - 1.0).acos() / PI;
            let scaled = x * scale;
            if scaled.abs() < 1.0 {
                (1.0 + (PI * scaled).cos()) / 2.0
            } else {
                0.0
            }
        }
        Sigmoid::Linear => {
            let scaled = x * (1.0 - value_at_1);
            if scaled.abs() < 1.0 {
                1.0 - scaled
            } else {
                0.0
            }
        }
        Sigmoid::Quadratic => {
            let scaled = x * (1.0 - value_at_1).sqrt();
            if scaled.abs() < 1.0 {
                1.0 - scaled * scaled
            } else {
                0.0
            }
        }
        Sigmoid::TanhSquared => {
            let scale = (1.0 - value_at_1).sqrt().atanh();
            1.0 - (x * scale).tanh().powi(2)
        }
    }
}

/// `tolerance(x, bounds, margin, sigmoid, value_at_margin)`: 1 inside `[lower, upper]`;
/// outside, the sigmoid of the distance to the nearest bound divided by `margin` (0 outside
/// when `margin` is 0). The callers pass constant, valid arguments (lower <= upper,
/// margin >= 0, value_at_margin in the sigmoid's range), as the suite does.
pub fn tolerance(
    x: f64,
    bounds: (f64, f64),
    margin: f64,
    kind: Sigmoid,
    value_at_margin: f64,
) -> f64 {
    let (lower, upper) = bounds;
    let in_bounds = lower <= x && x <= upper;
    if in_bounds {
        return 1.0;
    }
    if margin == 0.0 {
        return 0.0;
    }
    let d = if x < lower { lower - x } else { x - upper } / margin;
    sigmoid(d, value_at_margin, kind)
}

/// `tolerance` with the suite's defaults for the sigmoid (gaussian) and value at margin (0.1).
pub fn tolerance_gaussian(x: f64, bounds: (f64, f64), margin: f64) -> f64 {
    tolerance(
        x,
        bounds,
        margin,
        Sigmoid::Gaussian,
        DEFAULT_VALUE_AT_MARGIN,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inside_bounds_is_one_and_margin_zero_is_a_step() {
        assert_eq!(tolerance(0.5, (0.0, 1.0), 0.0, Sigmoid::Gaussian, 0.1), 1.0);
        assert_eq!(tolerance(1.5, (0.0, 1.0), 0.0, Sigmoid::Gaussian, 0.1), 0.0);
    }

    #[test]
    fn every_sigmoid_hits_value_at_margin_one_margin_out() {
        for kind in [
            Sigmoid::Gaussian,
            Sigmoid::Hyperbolic,
            Sigmoid::LongTail,
            Sigmoid::Reciprocal,
            Sigmoid::Cosine,
            Sigmoid::Linear,
            Sigmoid::Quadratic,
            Sigmoid::TanhSquared,
        ] {
            let v = tolerance(3.0, (0.0, 1.0), 2.0, kind, 0.3);
            assert!((v - 0.3).abs() < 1e-12, "{kind:?}: {v}");
            let below = tolerance(-2.0, (0.0, 1.0), 2.0, kind, 0.3);
            assert!((below - 0.3).abs() < 1e-12, "{kind:?} below: {below}");
        }
    }

    #[test]
    fn linear_with_zero_value_at_margin_reaches_zero() {
        // cheetah-run: tol(speed, (10, inf), margin 10, linear, 0)
        assert_eq!(
            tolerance(0.0, (10.0, f64::INFINITY), 10.0, Sigmoid::Linear, 0.0),
            0.0
        );
        assert!(
            (tolerance(5.0, (10.0, f64::INFINITY), 10.0, Sigmoid::Linear, 0.0) - 0.5).abs() < 1e-15
        );
        assert_eq!(
            tolerance(12.0, (10.0, f64::INFINITY), 10.0, Sigmoid::Linear, 0.0),
            1.0
        );
    }
}
