//! The perturbation of the teacher's actions while the offline dataset is flown (noise injection in the
//! manner of DART): the dataset visits states off the teacher's own path, labelled with its clean
//! action, so that a student learns to recover from its own errors.
//!
//! Per action dimension the perturbation is an Ornstein–Uhlenbeck process sampled at the control
//! period `dt`: `n ← ρ·n + √(1 − ρ²)·σ·ε` with `ρ = exp(−dt/τ)` and `ε ~ N(0, 1)`, starting from 0 at
//! each episode start, so its stationary standard deviation is `σ` and its correlation time `τ`.
//! With `τ = 0` (`ρ = 0`) every step draws `σ·ε` afresh: independent Gaussian noise. A student's errors
//! are correlated in time (a yaw or drift bias held for seconds), which independent noise at the
//! control rate, filtered by the rotors and the rate controller, hardly imitates.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::error::LearnError;

/// The perturbation process of one environment (see the module docs).
#[derive(Clone, Debug)]
pub struct ActionNoise {
    /// `ρ`.
    keep: f64,
    /// `√(1 − ρ²)·σ`.
    innovation_std: f64,
    state: [f64; 4],
}

impl ActionNoise {
    /// Noise of stationary standard deviation `std` (normalised action units) and correlation time
    /// `tau_s` (s; 0 for independent draws) at the control period `dt_s`.
    pub fn new(std: f64, tau_s: f64, dt_s: f64) -> Result<Self, LearnError> {
        let bad = |field, value: f64| LearnError::Hyper { field, value: value.to_string(), allowed: "finite, ≥ 0" };
        if !(tau_s.is_finite() && tau_s >= 0.0) {
            return Err(bad("dataset.action_noise_tau_s", tau_s));
        }
        if !(std.is_finite() && std >= 0.0) {
            return Err(bad("dataset.action_noise_std", std));
        }
        let keep = if tau_s > 0.0 { (-dt_s / tau_s).exp() } else { 0.0 };
        Ok(Self { keep, innovation_std: (1.0 - keep * keep).sqrt() * std, state: [0.0; 4] })
    }

    /// Restarts the process at 0 (a new episode).
    pub fn reset(&mut self) {
        self.state = [0.0; 4];
    }

    /// Advances the process by one control period and returns `clean` plus it, clamped to [-1, 1].
    pub fn perturb(&mut self, clean: [f32; 4], rng: &mut impl Rng) -> [f32; 4] {
        core::array::from_fn(|k| {
            let epsilon: f64 = StandardNormal.sample(rng);
            self.state[k] = self.keep * self.state[k] + self.innovation_std * epsilon;
            (clean[k] + self.state[k] as f32).clamp(-1.0, 1.0)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::Normal;

    /// Sample mean, variance and lag-`lag` autocorrelation of one dimension over `n` steps.
    fn moments(noise: &mut ActionNoise, n: usize, lag: usize) -> (f64, f64, f64) {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let xs: Vec<f64> = (0..n).map(|_| f64::from(noise.perturb([0.0; 4], &mut rng)[0])).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        let cov = xs.windows(lag + 1).map(|w| (w[0] - mean) * (w[lag] - mean)).sum::<f64>() / (n - lag) as f64;
        (mean, var, cov / var)
    }

    #[test]
    fn zero_correlation_time_draws_exactly_the_independent_gaussians() {
        let mut noise = ActionNoise::new(0.05, 0.0, 0.02).unwrap();
        let normal = Normal::new(0.0, 0.05).unwrap();
        let (mut a, mut b) = (ChaCha8Rng::seed_from_u64(9), ChaCha8Rng::seed_from_u64(9));
        for _ in 0..1000 {
            let clean = [0.1, -0.2, 0.3, 0.9];
            let expected: [f32; 4] =
                core::array::from_fn(|k| (clean[k] + normal.sample(&mut b) as f32).clamp(-1.0, 1.0));
            assert_eq!(noise.perturb(clean, &mut a), expected);
        }
    }

    #[test]
    fn correlated_noise_has_the_stationary_std_and_the_ou_autocorrelation() {
        let (std, tau_s, dt_s) = (0.05, 0.5, 0.02);
        let mut noise = ActionNoise::new(std, tau_s, dt_s).unwrap();
        // Lag 25 steps = one correlation time: autocorrelation e^-1.
        let (mean, var, rho) = moments(&mut noise, 400_000, 25);
        // About 16,000 correlation times: mean within 4 standard errors, variance and correlation within 5 %.
        assert!(mean.abs() < 4.0 * std * (2.0 * tau_s / dt_s / 400_000.0).sqrt(), "mean {mean}");
        assert!((var.sqrt() / std - 1.0).abs() < 0.05, "std {}", var.sqrt());
        assert!((rho - (-1.0f64).exp()).abs() < 0.05, "lag-25 autocorrelation {rho}");
        let mut fresh = ActionNoise::new(std, 0.0, dt_s).unwrap();
        let (_, _, rho_iid) = moments(&mut fresh, 100_000, 1);
        assert!(rho_iid.abs() < 0.02, "independent draws correlate at lag 1: {rho_iid}");
    }

    #[test]
    fn reset_restarts_at_zero() {
        let mut noise = ActionNoise::new(0.05, 10.0, 0.02).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..500 {
            noise.perturb([0.0; 4], &mut rng);
        }
        noise.reset();
        // One step from 0: √(1 − ρ²)·σ·ε with ρ = e^-0.002, about 0.063 σ.
        let first = noise.perturb([0.0; 4], &mut rng);
        assert!(first.iter().all(|x| x.abs() < 0.05 * 0.063 * 5.0), "{first:?}");
    }

    #[test]
    fn bad_std_or_correlation_time_is_rejected_by_name() {
        for (std, tau_s, field) in
            [(-0.1, 0.0, "action_noise_std"), (f64::NAN, 0.0, "action_noise_std"), (0.05, -1.0, "action_noise_tau_s")]
        {
            let err = ActionNoise::new(std, tau_s, 0.02).unwrap_err().to_string();
            assert!(err.contains(field), "{err}");
        }
    }
}
