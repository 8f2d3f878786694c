//! The DDPM noise schedule and the DDIM sampler of paper §IV-C.

use serde::{Deserialize, Serialize};

/// Cosine schedule (Nichol & Dhariwal 2021) with clipped betas.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Diffusion steps T (paper: 200).
    pub steps: usize,
    /// Cosine offset s (paper: 0.008).
    pub s: f64,
    /// Smallest beta (paper: 1e-4).
    pub beta_min: f64,
    /// Largest beta (paper: 0.02). With these values alpha_bar_T is about
    /// 0.068, not 0: sampling from N(0, I) is slightly mismatched, which is
    /// the paper's choice (see docs/student.md).
    pub beta_max: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            steps: 200,
            s: 0.008,
            beta_min: 1e-4,
            beta_max: 0.02,
        }
    }
}

/// Precomputed schedule: `alpha_bar[k]` for k = 0..=T (`alpha_bar[0] = 1`).
#[derive(Debug, Clone)]
pub struct Schedule {
    /// beta_k for k = 1..=T, at index k - 1.
    pub betas: Vec<f64>,
    /// Cumulative products, index k = 0..=T.
    pub alpha_bar: Vec<f64>,
}

impl Schedule {
    /// `ᾱ(t) = f(t)/f(0)`, `f(t) = cos²(((t/T) + s)/(1 + s) · π/2)`;
    /// `β_k = clip(1 − ᾱ(k)/ᾱ(k−1), β_min, β_max)`; `ᾱ_k = Π_{j ≤ k} (1 − β_j)`.
    pub fn new(cfg: &ScheduleConfig) -> Self {
        let t = cfg.steps as f64;
        let f = |k: f64| {
            (((k / t) + cfg.s) / (1.0 + cfg.s) * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let betas: Vec<f64> = (1..=cfg.steps)
            .map(|k| (1.0 - f(k as f64) / f(k as f64 - 1.0)).clamp(cfg.beta_min, cfg.beta_max))
            .collect();
        let mut alpha_bar = Vec::with_capacity(cfg.steps + 1);
        alpha_bar.push(1.0);
        let mut a = 1.0;
        for b in &betas {
            a *= 1.0 - b;
            alpha_bar.push(a);
        }
        Self { betas, alpha_bar }
    }

    /// T.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// The K + 1 DDIM timesteps `τ_j = round(j T / K)`, j = 0..=K (τ_0 = 0, τ_K = T).
    pub fn ddim_timesteps(&self, k: usize) -> Vec<usize> {
        let t = self.steps();
        (0..=k)
            .map(|j| ((j * t) as f64 / k as f64).round() as usize)
            .collect()
    }

    /// One deterministic DDIM update (η = 0, paper Eq. 5) from `τ_j` to `τ_{j-1}`:
    /// `a' = √ᾱ' (a − √(1−ᾱ) ε̂)/√ᾱ + √(1−ᾱ') ε̂`.
    #[inline]
    pub fn ddim_step(&self, a: f32, eps: f32, tau: usize, tau_prev: usize) -> f32 {
        let ab = self.alpha_bar[tau];
        let abp = self.alpha_bar[tau_prev];
        let x0 = (a as f64 - (1.0 - ab).sqrt() * eps as f64) / ab.sqrt();
        (abp.sqrt() * x0 + (1.0 - abp).sqrt() * eps as f64) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alpha_bar_matches_independent_values() {
        // Reference: the same formulas evaluated in Python (float64):
        // ᾱ_1 = 0.9997450273636279, ᾱ_10 = 0.9920072786842186, ᾱ_50 = 0.8470121613269047,
        // ᾱ_100 = 0.49384359044063775, ᾱ_150 = 0.18648689916356836, ᾱ_200 = 0.06791287440883512.
        let s = Schedule::new(&ScheduleConfig::default());
        for (k, want) in [
            (1, 0.9997450273636279),
            (10, 0.9920072786842186),
            (50, 0.8470121613269047),
            (100, 0.49384359044063775),
            (150, 0.18648689916356836),
            (200, 0.06791287440883512),
        ] {
            assert!(
                (s.alpha_bar[k] - want).abs() < 1e-12,
                "k={k}: {} vs {want}",
                s.alpha_bar[k]
            );
        }
        assert_eq!(s.betas[199], 0.02, "the last betas are clipped");
    }

    #[test]
    fn ddim_timesteps_are_uniform() {
        let s = Schedule::new(&ScheduleConfig::default());
        let t = s.ddim_timesteps(20);
        assert_eq!(t.len(), 21);
        assert_eq!((t[0], t[1], t[20]), (0, 10, 200));
    }
}
