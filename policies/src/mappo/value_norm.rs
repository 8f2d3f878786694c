//! Running value normalisation (`ValueNorm` of the on-policy reference
//! code): debiased exponential running mean and mean-square of the returns.

use serde::{Deserialize, Serialize};

/// Debiased running statistics of the value targets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValueNorm {
    beta: f64,
    mean: f64,
    mean_sq: f64,
    debias: f64,
    eps: f64,
}

impl Default for ValueNorm {
    fn default() -> Self {
        Self::new(0.99999)
    }
}

impl ValueNorm {
    /// Statistics with decay `beta` (reference: 0.99999).
    pub fn new(beta: f64) -> Self {
        Self {
            beta,
            mean: 0.0,
            mean_sq: 0.0,
            debias: 0.0,
            eps: 1e-5,
        }
    }

    /// Folds a batch of targets into the statistics.
    pub fn update(&mut self, xs: &[f32]) {
        if xs.is_empty() {
            return;
        }
        let n = xs.len() as f64;
        let m = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
        let sq = xs.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / n;
        self.mean = self.beta * self.mean + (1.0 - self.beta) * m;
        self.mean_sq = self.beta * self.mean_sq + (1.0 - self.beta) * sq;
        self.debias = self.beta * self.debias + (1.0 - self.beta);
    }

    /// Debiased mean and variance (variance floored at 1e-2 as in the reference).
    pub fn stats(&self) -> (f64, f64) {
        let d = self.debias.max(self.eps);
        let mean = self.mean / d;
        let var = (self.mean_sq / d - mean * mean).max(1e-2);
        (mean, var)
    }

    /// `(x - mean) / std`.
    pub fn normalize(&self, x: f32) -> f32 {
        let (m, v) = self.stats();
        ((x as f64 - m) / v.sqrt()) as f32
    }

    /// `x * std + mean`.
    pub fn denormalize(&self, x: f32) -> f32 {
        let (m, v) = self.stats();
        (x as f64 * v.sqrt() + m) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_update_gives_the_batch_statistics() {
        // After one update the debiased statistics are the batch's own:
        // xs = [1, 2, 3, 6]: mean 3, mean of squares 12.5, variance 3.5.
        let mut v = ValueNorm::new(0.9);
        v.update(&[1.0, 2.0, 3.0, 6.0]);
        let (m, var) = v.stats();
        assert!(
            (m - 3.0).abs() < 1e-9 && (var - 3.5).abs() < 1e-9,
            "{m} {var}"
        );
        assert!((v.normalize(6.0) - 3.0 / 3.5f32.sqrt()).abs() < 1e-5);
        assert!((v.denormalize(v.normalize(4.2)) - 4.2).abs() < 1e-5);
    }

    #[test]
    fn two_updates_weight_by_beta() {
        // beta 0.5: mean = (0.25 * 1 + 0.5 * 3) / 0.75 = 7/3 for batches [1], [3].
        let mut v = ValueNorm::new(0.5);
        v.update(&[1.0]);
        v.update(&[3.0]);
        let (m, _) = v.stats();
        assert!((m - 7.0 / 3.0).abs() < 1e-9, "{m}");
    }
}
