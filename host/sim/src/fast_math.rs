//! Branch-free `exp`, `tanh` and `atan2` for `f64`, within a few ulp of the C library's, written
//! with selects instead of branches so that loops over arrays of them vectorise (the simulator's
//! per-tree bearings and proximities, the reward's two `tanh`).
//!
//! The approximations are Cephes' (S. L. Moshier): a rational function on a reduced argument.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, LN_2, LOG2_E, PI};

/// `e^x` for `x` in `[-708, 709]` (outside that range the result is not a correctly scaled power of two).
#[inline(always)]
pub fn exp(x_arg: f64) -> f64 {
    const P: [f64; 3] = [1.261_771_930_748_105_9e-4, 3.029_944_077_074_419_6e-2, 1.0];
    const Q: [f64; 4] =
        [3.001_985_051_386_644_6e-6, 2.524_483_403_496_841e-3, 2.272_655_482_081_550_3e-1, 2.000_000_000_000_000_0];
    // ln 2 split so that n · LN2_HI is exact for |n| < 2^11.
    const LN2_HI: f64 = 6.931_457_519_531_25e-1;
    const LN2_LO: f64 = 1.428_606_820_309_417_2e-6;
    debug_assert!((LN2_HI + LN2_LO - LN_2).abs() < 1e-16);
    // Round to nearest by the 1.5·2^52 shift (no libm call, vectorises; exact for |n| < 2^51).
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    let n = (x_arg * LOG2_E + SHIFT) - SHIFT;
    let r = x_arg - n * LN2_HI - n * LN2_LO;
    let rr = r * r;
    let px = r * ((P[0] * rr + P[1]) * rr + P[2]);
    let qx = ((Q[0] * rr + Q[1]) * rr + Q[2]) * rr + Q[3];
    let e = 1.0 + 2.0 * px / (qx - px);
    // 2^n from its exponent bits (n is integral and within the normal range here).
    e * f64::from_bits(((n as i64 + 1023) as u64) << 52)
}

/// `tanh x`, absolute error below 1e-15 (relative error grows as |x| → 0, where tanh x ≈ x).
#[inline(always)]
pub fn tanh(x: f64) -> f64 {
    // exp(−2|x|) underflows harmlessly to a tiny power of two; clamp so that exp stays in range.
    let t = exp((-2.0 * x.abs()).max(-700.0));
    ((1.0 - t) / (1.0 + t)).copysign(x)
}

/// `atan2(y, x)` in `[-π, π]`, the angle of the point `(x, y)` for finite coordinates; `(0, 0)` gives 0.
#[inline(always)]
pub fn atan2(y: f64, x: f64) -> f64 {
    const P: [f64; 5] = [
        -8.750_608_600_031_904e-1,
        -1.615_753_718_733_365_2e1,
        -7.500_855_792_314_705e1,
        -1.228_866_684_490_136_1e2,
        -6.485_021_904_942_025e1,
    ];
    const Q: [f64; 5] = [
        2.485_846_490_142_306_4e1,
        1.650_270_098_316_988_6e2,
        4.328_810_604_912_902_6e2,
        4.853_903_996_359_137e2,
        1.945_506_571_482_614e2,
    ];
    const TAN_PI_8: f64 = 0.414_213_562_373_095_03;
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = (ax.min(ay), ax.max(ay));
    // t = lo/hi in [0, 1]; above tan(π/8), atan t = π/4 + atan((t − 1)/(t + 1)).
    let t = if hi > 0.0 { lo / hi } else { 0.0 };
    let shifted = t > TAN_PI_8;
    let u = if shifted { (t - 1.0) / (t + 1.0) } else { t };
    let z = u * u;
    let p = (((P[0] * z + P[1]) * z + P[2]) * z + P[3]) * z + P[4];
    let q = ((((z + Q[0]) * z + Q[1]) * z + Q[2]) * z + Q[3]) * z + Q[4];
    let base = if shifted { FRAC_PI_4 } else { 0.0 };
    let a = base + (u + u * z * p / q);
    // Undo the reductions: swap about π/4, reflect into the left half-plane, take y's sign.
    let a = if ay > ax { FRAC_PI_2 - a } else { a };
    let a = if x < 0.0 { PI - a } else { a };
    a.copysign(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Distance in units in the last place of `want`.
    fn ulps(got: f64, want: f64) -> f64 {
        let ulp = f64::EPSILON * want.abs().max(f64::MIN_POSITIVE);
        (got - want).abs() / ulp
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut worst = 0.0_f64;
        for _ in 0..200_000 {
            let x = rng.random_range(-700.0..700.0);
            worst = worst.max(ulps(exp(x), x.exp()));
        }
        for x in [0.0, -0.0, 1.0, -1.0, 1e-300, -20.4, 0.5 * LN_2, -0.5 * LN_2] {
            worst = worst.max(ulps(exp(x), x.exp()));
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
    }

    #[test]
    fn tanh_is_within_1e_15_of_libm_and_odd() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..200_000 {
            let x: f64 = rng.random_range(-30.0..30.0) * rng.random::<f64>().powi(3);
            let err = (tanh(x) - x.tanh()).abs();
            assert!(err < 1e-15, "tanh({x}) = {} vs {}", tanh(x), x.tanh());
            assert_eq!(tanh(-x), -tanh(x));
        }
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(tanh(1e4), 1.0);
        assert_eq!(tanh(-1e4), -1.0);
    }

    #[test]
    fn atan2_is_within_two_ulp_of_libm_in_every_octant() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut worst = 0.0_f64;
        for _ in 0..400_000 {
            let scale = 10f64.powf(rng.random_range(-3.0..3.0));
            let (x, y) = (scale * rng.random_range(-1.0..1.0), scale * rng.random_range(-1.0..1.0));
            worst = worst.max(ulps(atan2(y, x), y.atan2(x)));
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
        for (y, x) in [(0.0, 1.0), (1.0, 0.0), (0.0, -1.0), (-1.0, 0.0), (1.0, 1.0), (-1.0, -1.0), (0.0, 0.0)] {
            assert!(ulps(atan2(y, x), f64::atan2(y, x)) <= 2.0 || atan2(y, x) == f64::atan2(y, x), "({y}, {x})");
        }
    }
}
