//! NumPy's legacy `RandomState` (MT19937) re-implemented bit for bit, so that a seed gives
//! the same initial states as dm_control, whose tasks draw from `np.random.RandomState(seed)`.
//!
//! Only the draws the suite uses are here: `random_sample` (`rand`), `uniform` and the legacy
//! polar-method `standard_normal` (`randn`), with NumPy's cached second Gaussian.

const N: usize = 624;
const M: usize = 397;

/// A NumPy-compatible `RandomState`.
#[derive(Debug, Clone)]
pub struct RandomState {
    key: [u32; N],
    pos: usize,
    cached_gauss: Option<f64>,
}

impl RandomState {
    /// `np.random.RandomState(seed)` for an integer seed (`mt19937_seed`).
    pub fn new(seed: u32) -> Self {
        let mut key = [0u32; N];
        let mut s = seed;
        for (pos, slot) in key.iter_mut().enumerate() {
            *slot = s;
            s = 1_812_433_253u32
                .wrapping_mul(s ^ (s >> 30))
                .wrapping_add(pos as u32 + 1);
        }
        RandomState {
            key,
            pos: N,
            cached_gauss: None,
        }
    }

    fn regenerate(&mut self) {
        const UPPER: u32 = 0x8000_0000;
        const LOWER: u32 = 0x7fff_ffff;
        const MATRIX_A: u32 = 0x9908_b0df;
        for i in 0..N {
            let y = (self.key[i] & UPPER) | (self.key[(i + 1) % N] & LOWER);
            let mut v = self.key[(i + M) % N] ^ (y >> 1);
            if y & 1 == 1 {
                v ^= MATRIX_A;
            }
            self.key[i] = v;
        }
        self.pos = 0;
    }

    /// One tempered 32-bit output (`mt19937_next32`).
    pub fn next_u32(&mut self) -> u32 {
        if self.pos == N {
            self.regenerate();
        }
        let mut y = self.key[self.pos];
        self.pos += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^ (y >> 18)
    }

    /// A double in [0, 1) with 53 random bits (`random_sample`, `rand`).
    pub fn random_sample(&mut self) -> f64 {
        let a = (self.next_u32() >> 5) as f64;
        let b = (self.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }

    /// `uniform(low, high)`: `low + (high - low) * random_sample()`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        let range = high - low;
        low + range * self.random_sample()
    }

    /// The legacy polar-method standard normal (`randn`), with the cached second value.
    pub fn standard_normal(&mut self) -> f64 {
        if let Some(g) = self.cached_gauss.take() {
            return g;
        }
        let (x1, x2, r2) = loop {
            let x1 = 2.0 * self.random_sample() - 1.0;
            let x2 = 2.0 * self.random_sample() - 1.0;
            let r2 = x1 * x1 + x2 * x2;
            if r2 < 1.0 && r2 != 0.0 {
                break (x1, x2, r2);
            }
        };
        let f = (-2.0 * r2.ln() / r2).sqrt();
        self.cached_gauss = Some(f * x1);
        f * x2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reference values printed by NumPy: `np.random.RandomState(0).random_sample(3)`,
    /// `RandomState(0).randn(3)` and `RandomState(42).uniform(-1, 2)`.
    #[test]
    fn matches_numpy_reference_values() {
        let mut r = RandomState::new(0);
        let got: Vec<f64> = (0..3).map(|_| r.random_sample()).collect();
        let want = [0.5488135039273248, 0.7151893663724195, 0.6027633760716439];
        assert_eq!(got, want);
        let mut r = RandomState::new(0);
        let got: Vec<f64> = (0..3).map(|_| r.standard_normal()).collect();
        let want = [1.764052345967664, 0.4001572083672233, 0.9787379841057392];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-15, "{got:?} vs {want:?}");
        }
        let mut r = RandomState::new(42);
        assert!((r.uniform(-1.0, 2.0) - 0.12362035654208747).abs() < 1e-15);
    }

    #[test]
    fn same_seed_same_stream_other_seed_other_stream() {
        let mut a = RandomState::new(7);
        let mut b = RandomState::new(7);
        let mut c = RandomState::new(8);
        let va: Vec<u32> = (0..1000).map(|_| a.next_u32()).collect();
        let vb: Vec<u32> = (0..1000).map(|_| b.next_u32()).collect();
        let vc: Vec<u32> = (0..1000).map(|_| c.next_u32()).collect();
        assert_eq!(va, vb);
        assert_ne!(va, vc);
    }
}
