//! Fixed-point requantisation: the one rounding rule every int8 kernel uses.
//!
//! Quantisation as in TFLite / CMSIS-NN: `real = (q − zero_point) · scale`, int8 activations with a
//! per-tensor scale and zero point, int8 weights symmetric per output channel, int32 accumulators
//! (`acc = bias + Σ (x − zp_in) · w`). A real multiplier `M = s_in · s_w / s_out` is stored as
//! `M = m · 2^(shift − 31)` with `m ∈ [2^30, 2^31)` (the Q31 mantissa of `M`).
//!
//! **Rounding rule (single rounding):** `requant(acc) = (acc · m + 2^(30 − shift)) >> (31 − shift)`,
//! computed exactly in `i64` with an arithmetic shift: round half toward +∞. This is TFLite's
//! `TFLITE_SINGLE_ROUNDING` variant; it differs from the double-rounding variant by at most 1 LSB
//! (REFERENCE.md), and golden vectors pin it.

/// A real multiplier `M = multiplier · 2^(shift − 31)`, `multiplier ∈ [2^30, 2^31)` (or 0 for M = 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Requant {
    /// Q31 mantissa.
    pub multiplier: i32,
    /// Power-of-two exponent; `M ∈ [2^(shift−1), 2^shift)`.
    pub shift: i32,
}

/// A real multiplier that fixed point cannot represent.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QuantError {
    /// Negative, NaN or infinite.
    NotFiniteNonNegative,
    /// Outside `[2^-32, 2^30)`, where the shifts stop being exact in 64 bits.
    OutOfRange,
}

impl Requant {
    /// Smallest exponent accepted (M ≥ 2^-32).
    pub const MIN_SHIFT: i32 = -31;
    /// Largest exponent accepted (M < 2^30).
    pub const MAX_SHIFT: i32 = 30;

    /// The fixed-point form of the real multiplier `m_real` (exact to 2^-31 relative).
    pub fn from_real(m_real: f64) -> Result<Self, QuantError> {
        if !(m_real.is_finite() && m_real >= 0.0) {
            return Err(QuantError::NotFiniteNonNegative);
        }
        if m_real == 0.0 {
            return Ok(Self { multiplier: 0, shift: 0 });
        }
        // Normalise q = m_real · 2^-shift into [0.5, 1).
        let (mut q, mut shift) = (m_real, 0i32);
        while q >= 1.0 {
            q *= 0.5;
            shift += 1;
            if shift > Self::MAX_SHIFT {
                return Err(QuantError::OutOfRange);
            }
        }
        while q < 0.5 {
            q *= 2.0;
            shift -= 1;
            if shift < Self::MIN_SHIFT {
                return Err(QuantError::OutOfRange);
            }
        }
        // Round to nearest (half away from zero; q > 0).
        let mut mantissa = (q * 2_147_483_648.0 + 0.5) as i64;
        if mantissa == 1 << 31 {
            mantissa = 1 << 30;
            shift += 1;
            if shift > Self::MAX_SHIFT {
                return Err(QuantError::OutOfRange);
            }
        }
        Ok(Self { multiplier: mantissa as i32, shift })
    }

    /// The real value this multiplier stands for.
    pub fn to_real(self) -> f64 {
        let mut m = f64::from(self.multiplier) / 2_147_483_648.0;
        let mut s = self.shift;
        while s > 0 {
            m *= 2.0;
            s -= 1;
        }
        while s < 0 {
            m *= 0.5;
            s += 1;
        }
        m
    }

    /// `acc · M`, rounded half toward +∞ (the module's rounding rule), saturated to `i32`.
    #[inline]
    pub fn apply(self, acc: i32) -> i32 {
        let right = 31 - self.shift; // in 1..=62 for valid shifts
        if !(1..=62).contains(&right) {
            return 0;
        }
        let prod = i64::from(acc) * i64::from(self.multiplier);
        let rounded = (prod + (1i64 << (right - 1))) >> right;
        rounded.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32
    }
}

/// `requant.apply(acc) + zero_point`, clamped to `[lo, hi]` and narrowed to `i8`. Evaluated in `i64`
/// without the intermediate saturations, which can only move a value that the final clamp pins to
/// `lo` or `hi` anyway, so the result is the same.
#[inline]
pub fn to_i8(requant: Requant, acc: i32, zero_point: i32, lo: i8, hi: i8) -> i8 {
    let right = 31 - requant.shift;
    let scaled = if (1..=62).contains(&right) {
        (i64::from(acc) * i64::from(requant.multiplier) + (1i64 << (right - 1))) >> right
    } else {
        0
    };
    (scaled + i64::from(zero_point)).clamp(i64::from(lo), i64::from(hi)) as i8
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn multipliers_round_trip_and_normalise() {
        for m in [1.0, 0.5, 0.75, 1e-6, 3.999, 0.0078125, 123.456, 2f64.powi(-31)] {
            let r = Requant::from_real(m).unwrap();
            assert!((1 << 30..=i32::MAX).contains(&r.multiplier), "{m}: {r:?}");
            assert!(((r.to_real() - m) / m).abs() < 1e-9, "{m} -> {}", r.to_real());
        }
        assert_eq!(Requant::from_real(0.0).unwrap().apply(12345), 0);
        assert_eq!(Requant::from_real(-1.0), Err(QuantError::NotFiniteNonNegative));
        assert_eq!(Requant::from_real(f64::NAN), Err(QuantError::NotFiniteNonNegative));
        assert_eq!(Requant::from_real(2f64.powi(31)), Err(QuantError::OutOfRange));
        assert_eq!(Requant::from_real(2f64.powi(-40)), Err(QuantError::OutOfRange));
    }

    #[test]
    fn apply_rounds_half_toward_positive_infinity() {
        let half = Requant::from_real(0.5).unwrap();
        assert_eq!([half.apply(3), half.apply(-3), half.apply(5), half.apply(-5)], [2, -1, 3, -2]);
        let third = Requant::from_real(1.0 / 3.0).unwrap();
        assert_eq!([third.apply(3), third.apply(-3), third.apply(100)], [1, -1, 33]);
        // The i64 evaluation equals the same rule in i128 (no overflow) on a spread of values.
        for &m in &[0.3, 0.9999, 1.7, 0.0123, 17.5] {
            let r = Requant::from_real(m).unwrap();
            for acc in [-2_000_000_000i32, -77_777, -1, 0, 1, 12_345, 999_999, 2_000_000_000] {
                let right = 31 - r.shift;
                let exact = (i128::from(acc) * i128::from(r.multiplier) + (1i128 << (right - 1))) >> right;
                let exact = exact.clamp(i128::from(i32::MIN), i128::from(i32::MAX)) as i32;
                assert_eq!(r.apply(acc), exact, "m {m} acc {acc}");
            }
        }
    }

    #[test]
    fn to_i8_equals_apply_then_saturate() {
        for &m in &[0.3, 0.9999, 1.7, 0.0123, 17.5, 3e5] {
            let r = Requant::from_real(m).unwrap();
            for acc in [i32::MIN, -2_000_000_000, -77_777, -300, -1, 0, 1, 255, 12_345, 2_000_000_000, i32::MAX] {
                for (zp, lo, hi) in [(0, -128, 127), (-128, -128, 127), (127, 0, 127), (5, -100, 6)] {
                    let want = r.apply(acc).saturating_add(zp).clamp(i32::from(lo), i32::from(hi)) as i8;
                    assert_eq!(to_i8(r, acc, zp, lo, hi), want, "m {m} acc {acc} zp {zp}");
                }
            }
        }
    }

    #[test]
    fn to_i8_adds_the_zero_point_and_saturates() {
        let one = Requant::from_real(1.0).unwrap();
        assert_eq!(to_i8(one, 100, 10, -128, 127), 110);
        assert_eq!(to_i8(one, 1000, 0, -128, 127), 127);
        assert_eq!(to_i8(one, -1000, 0, -128, 127), -128);
        assert_eq!(to_i8(one, -5, 0, 0, 127), 0, "fused ReLU clamp");
    }
}
