//! Learning-rate schedules: constant, linear decay, and cosine annealing with warm restarts (SGDR,
//! Loshchilov & Hutter 2017), which tch does not provide.

use serde::{Deserialize, Serialize};

/// A learning rate as a function of the step index.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Schedule {
    /// Always `lr`.
    Constant {
        /// The rate.
        lr: f64,
    },
    /// From `lr` at step 0 linearly to 0 at step `total`.
    Linear {
        /// Initial rate.
        lr: f64,
        /// Steps to reach 0.
        total: usize,
    },
    /// SGDR: within a cycle of length `T_i`, `η = η_min + ½(η_max − η_min)(1 + cos(π t / T_i))`; the first
    /// cycle lasts `first_cycle` steps and each next one `cycle_mult` times longer.
    Sgdr {
        /// Rate at the start of every cycle.
        lr_max: f64,
        /// Rate at the end of a cycle.
        lr_min: f64,
        /// Length of the first cycle, steps (≥ 1).
        first_cycle: usize,
        /// Growth of the cycle length (≥ 1).
        cycle_mult: usize,
    },
}

impl Schedule {
    /// The learning rate at `step`.
    pub fn lr(&self, step: usize) -> f64 {
        match *self {
            Self::Constant { lr } => lr,
            Self::Linear { lr, total } => lr * (1.0 - step as f64 / total.max(1) as f64).max(0.0),
            Self::Sgdr { lr_max, lr_min, first_cycle, cycle_mult } => {
                let (mut t, mut len) = (step, first_cycle.max(1));
                while t >= len {
                    t -= len;
                    len *= cycle_mult.max(1);
                }
                let phase = std::f64::consts::PI * t as f64 / len as f64;
                lr_min + 0.5 * (lr_max - lr_min) * (1.0 + phase.cos())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sgdr_restarts_at_the_cycle_boundaries() {
        let s = Schedule::Sgdr { lr_max: 1.0, lr_min: 0.1, first_cycle: 4, cycle_mult: 2 };
        // Cycles: steps 0..4, 4..12, 12..28.
        let want = [1.0, 0.55 + 0.45 * 0.5f64.sqrt(), 0.55, 0.55 - 0.45 * 0.5f64.sqrt(), 1.0];
        for (step, w) in want.iter().enumerate() {
            assert!((s.lr(step) - w).abs() < 1e-12, "step {step}: {} vs {w}", s.lr(step));
        }
        assert!((s.lr(8) - 0.55).abs() < 1e-12, "half of the second cycle (length 8)");
        assert_eq!(s.lr(12), 1.0);
        assert!(s.lr(27) > 0.1 && s.lr(27) < 0.11);
    }

    #[test]
    fn sgdr_with_unit_multiplier_is_periodic() {
        let s = Schedule::Sgdr { lr_max: 3e-4, lr_min: 0.0, first_cycle: 10, cycle_mult: 1 };
        for k in 0..10 {
            assert_eq!(s.lr(k), s.lr(k + 30));
        }
    }

    #[test]
    fn linear_reaches_zero() {
        let s = Schedule::Linear { lr: 2.0, total: 4 };
        assert_eq!([s.lr(0), s.lr(2), s.lr(4), s.lr(9)], [2.0, 1.0, 0.0, 0.0]);
    }
}
