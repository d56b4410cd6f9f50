//! The int32 path of [`requantise`](super::requant_avx2::requantise) on 16 accumulators at once
//! (AVX-512), for two blocks of 8 channels whose every shift is at least 32: the same products,
//! rounding and shifts in 16 lanes, then one saturating narrowing to int8. The same bytes.

use core::arch::x86_64::{
    __m256i, __m512i, _mm_storeu_si128, _mm512_add_epi32, _mm512_add_epi64, _mm512_castsi256_si512,
    _mm512_cvtsepi32_epi8, _mm512_inserti64x4, _mm512_mask_blend_epi32, _mm512_max_epi32, _mm512_min_epi32,
    _mm512_mul_epi32, _mm512_srav_epi32, _mm512_srli_epi64,
};

use super::requant_avx2::{OutputRange, RequantBlock};

/// The requantisation of 16 channels (two [`RequantBlock`]s on the int32 path) and the output range,
/// in 16-lane form.
#[derive(Clone, Copy)]
pub(super) struct Requant16 {
    multiplier: [__m512i; 2],
    round: [__m512i; 2],
    right_less_32: __m512i,
    zero_point: __m512i,
    min: __m512i,
    max: __m512i,
    clamps: bool,
}

impl Requant16 {
    /// Channels `0..8` from `lo` and `8..16` from `hi`, or `None` unless both are narrow
    /// ([`RequantBlock::is_narrow`]).
    #[target_feature(enable = "avx512f")]
    pub(super) fn new(lo: &RequantBlock, hi: &RequantBlock, range: &OutputRange) -> Option<Self> {
        let join = |a: __m256i, b: __m256i| _mm512_inserti64x4::<1>(_mm512_castsi256_si512(a), b);
        (lo.is_narrow() && hi.is_narrow()).then(|| Self {
            multiplier: [0, 1].map(|k| join(lo.multiplier[k], hi.multiplier[k])),
            round: [0, 1].map(|k| join(lo.round[k], hi.round[k])),
            right_less_32: join(lo.right_less_32, hi.right_less_32),
            zero_point: join(range.zero_point, range.zero_point),
            min: join(range.min, range.min),
            max: join(range.max, range.max),
            clamps: range.clamps,
        })
    }
}

/// Writes to `dst[..16]` the 16 int8 outputs of the accumulators `acc` (channel order).
#[target_feature(enable = "avx512f")]
#[inline]
pub(super) fn requantise16(acc: __m512i, b: &Requant16, dst: &mut [i8]) {
    // Even channels in the low halves of the 64-bit lanes, the odd ones shifted down beside them.
    let even = _mm512_add_epi64(_mm512_mul_epi32(acc, b.multiplier[0]), b.round[0]);
    let odd = _mm512_add_epi64(_mm512_mul_epi32(_mm512_srli_epi64::<32>(acc), b.multiplier[1]), b.round[1]);
    // The high halves, `⌊v / 2^32⌋`, in channel order; an int32 shift finishes the division.
    let high = _mm512_mask_blend_epi32(0xaaaa, _mm512_srli_epi64::<32>(even), odd);
    let r = _mm512_add_epi32(_mm512_srav_epi32(high, b.right_less_32), b.zero_point);
    let r = if b.clamps { _mm512_min_epi32(_mm512_max_epi32(r, b.min), b.max) } else { r };
    let dst = &mut dst[..16];
    // SAFETY: a 16-byte store into a 16-byte slice.
    unsafe { _mm_storeu_si128(dst.as_mut_ptr().cast(), _mm512_cvtsepi32_epi8(r)) };
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::quant::{Requant, to_i8};
    use core::arch::x86_64::_mm512_loadu_si512;

    #[test]
    fn equals_the_scalar_rule_on_every_lane() {
        if !crate::cpu::has_avx512_vnni() {
            return;
        }
        // Multipliers below ½ (the int32 path), accumulators from the extremes to small values.
        let rqs: [Requant; 5] = [1e-9, 3e-5, 0.0123, 0.3, 0.4999].map(|m| Requant::from_real(m).unwrap());
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for (zp, lo, hi) in [(0, -128, 127), (-128, -128, 127), (127, 0, 127), (5, -100, 6)] {
            for case in 0..400 {
                let rq: [Requant; 16] = core::array::from_fn(|_| rqs[next() as usize % rqs.len()]);
                let acc: [i32; 16] = core::array::from_fn(|_| match next() % 3 {
                    0 => [i32::MIN, -1, 0, 1, i32::MAX][next() as usize % 5],
                    1 => next() as i32,
                    _ => (next() % 20001) as i32 - 10000,
                });
                let mut got = [0i8; 16];
                // SAFETY: the CPU has AVX2 and AVX-512 F (checked at the top); a 64-byte load of a
                // 64-byte array.
                unsafe {
                    let range = OutputRange::new(zp, lo, hi);
                    let (a, b) = (RequantBlock::new(&rq[..8]), RequantBlock::new(&rq[8..]));
                    let block = Requant16::new(&a, &b, &range).unwrap();
                    requantise16(_mm512_loadu_si512(acc.as_ptr().cast()), &block, &mut got);
                }
                let want: [i8; 16] = core::array::from_fn(|k| to_i8(rq[k], acc[k], zp, lo, hi));
                assert_eq!(got, want, "case {case}: acc {acc:?} rq {rq:?} zp {zp} [{lo}, {hi}]");
            }
        }
    }
}
