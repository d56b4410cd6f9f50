//! [`to_i8`](crate::quant::to_i8) on 8 accumulators at once (AVX2), bit for bit: the 64-bit product
//! `acc · multiplier` (`vpmuldq`, even and odd lanes apart), the rounding constant `2^(right − 1)`,
//! an exact arithmetic shift right built from the logical one (`((v ⊕ 2^63) >> right) − (2^63 >>
//! right)`), the clamp to the output range in 64 bits (so even multipliers above 1 saturate as the
//! scalar code does), then the zero point and the narrowing to int8.

use core::arch::x86_64::{
    __m256i, _mm256_add_epi32, _mm256_add_epi64, _mm256_blend_epi32, _mm256_blendv_epi8, _mm256_cmpgt_epi64,
    _mm256_extract_epi32, _mm256_loadu_si256, _mm256_mul_epi32, _mm256_packs_epi16, _mm256_packs_epi32,
    _mm256_set1_epi32, _mm256_set1_epi64x, _mm256_setzero_si256, _mm256_slli_epi64, _mm256_srli_epi64,
    _mm256_srlv_epi64, _mm256_sub_epi64, _mm256_xor_si256,
};

use core::mem::MaybeUninit;

use crate::quant::Requant;

/// Channels per block.
pub(super) const LANES: usize = 8;

/// The requantisation of 8 channels in vector form: multipliers, and per 64-bit lane (even channels
/// 0, 2, 4, 6 and odd channels 1, 3, 5, 7 apart) the shift, the rounding constant and the shifted
/// sign bit. A channel whose shift is outside what `to_i8` accepts gets multiplier 0 and shift 1,
/// which yields 0 as `to_i8` does.
#[derive(Clone, Copy)]
pub(super) struct RequantBlock {
    multiplier: __m256i,
    right: [__m256i; 2],
    round: [__m256i; 2],
    sign: [__m256i; 2],
}

/// The output zero point and clamp of a layer, in the vector forms [`requantise`] needs.
#[derive(Clone, Copy)]
pub(super) struct OutputRange {
    zero_point: __m256i,
    /// `act_min − zp` and `act_max − zp` in every 64-bit lane.
    lo: __m256i,
    hi: __m256i,
}

impl OutputRange {
    /// The range `[lo, hi]` around zero point `zp`.
    #[target_feature(enable = "avx2")]
    pub(super) fn new(zp: i32, lo: i8, hi: i8) -> Self {
        Self {
            zero_point: _mm256_set1_epi32(zp),
            lo: _mm256_set1_epi64x(i64::from(lo) - i64::from(zp)),
            hi: _mm256_set1_epi64x(i64::from(hi) - i64::from(zp)),
        }
    }
}

impl RequantBlock {
    /// The block of the 8 channels `rq` (needs `rq.len() ≥ 8`; later entries are ignored).
    #[target_feature(enable = "avx2")]
    pub(super) fn new(rq: &[Requant]) -> Self {
        let mut multiplier = [0i32; LANES];
        let mut right = [[1i64; 4]; 2];
        for (k, r) in rq.iter().take(LANES).enumerate() {
            let s = 31 - r.shift;
            let (m, s) = if (1..=62).contains(&s) { (r.multiplier, s) } else { (0, 1) };
            multiplier[k] = m;
            right[k % 2][k / 2] = i64::from(s);
        }
        let lanes = |v: [i64; 4]| {
            // SAFETY: a 32-byte unaligned load of a 32-byte array.
            unsafe { _mm256_loadu_si256(v.as_ptr().cast::<__m256i>()) }
        };
        let round = right.map(|r| lanes(r.map(|s| 1i64 << (s - 1))));
        let sign = right.map(|r| lanes(r.map(|s| (i64::MIN as u64 >> s) as i64)));
        Self {
            // SAFETY: as above.
            multiplier: unsafe { _mm256_loadu_si256(multiplier.as_ptr().cast::<__m256i>()) },
            right: right.map(lanes),
            round,
            sign,
        }
    }
}

/// Writes the [`RequantBlock`] of every full 8 channels of `requant` into `slots` (as many as fit)
/// and returns them; slots past those stay uninitialised (never zeroed, never read).
#[target_feature(enable = "avx2")]
pub(super) fn stage<'a>(requant: &[Requant], slots: &'a mut [MaybeUninit<RequantBlock>]) -> &'a [RequantBlock] {
    let mut n = 0;
    for (slot, rq) in slots.iter_mut().zip(requant.chunks_exact(LANES)) {
        slot.write(RequantBlock::new(rq));
        n += 1;
    }
    // SAFETY: the first `n` slots were written just above, and `MaybeUninit<T>` has `T`'s layout.
    unsafe { core::slice::from_raw_parts(slots.as_ptr().cast::<RequantBlock>(), n) }
}

/// The 8 int8 outputs of the 8 accumulators `acc` (channel order), as `to_i8` gives them.
#[target_feature(enable = "avx2")]
pub(super) fn requantise(acc: __m256i, b: &RequantBlock, out: &OutputRange) -> [i8; LANES] {
    let top = _mm256_set1_epi64x(i64::MIN);
    // Even channels sit in the low halves of the 64-bit lanes; shift the odd ones down to join them.
    let halves = [(acc, b.multiplier), (_mm256_srli_epi64::<32>(acc), _mm256_srli_epi64::<32>(b.multiplier))];
    let mut scaled = [acc; 2];
    for (k, (a, m)) in halves.into_iter().enumerate() {
        let v = _mm256_add_epi64(_mm256_mul_epi32(a, m), b.round[k]);
        let shifted = _mm256_sub_epi64(_mm256_srlv_epi64(_mm256_xor_si256(v, top), b.right[k]), b.sign[k]);
        let s = _mm256_blendv_epi8(shifted, out.lo, _mm256_cmpgt_epi64(out.lo, shifted));
        scaled[k] = _mm256_blendv_epi8(s, out.hi, _mm256_cmpgt_epi64(s, out.hi));
    }
    // Odd results back into the high halves: 8 int32 in channel order, within [lo, hi] after the
    // zero point, so the saturating packs below do not change them.
    let v = _mm256_blend_epi32::<0b1010_1010>(scaled[0], _mm256_slli_epi64::<32>(scaled[1]));
    let v = _mm256_add_epi32(v, out.zero_point);
    let p = _mm256_packs_epi16(_mm256_packs_epi32(v, v), _mm256_setzero_si256());
    let (lo, hi) = (_mm256_extract_epi32::<0>(p) as u32, _mm256_extract_epi32::<4>(p) as u32);
    let bytes = (u64::from(lo) | (u64::from(hi) << 32)).to_le_bytes();
    bytes.map(|b| b as i8)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    extern crate std;
    use super::*;
    use crate::quant::to_i8;

    #[test]
    fn equals_the_scalar_rule_on_every_lane() {
        if !crate::cpu::has_avx2() {
            return;
        }
        // Multipliers below and above 1 (whose products overflow int32 before the clamp), the
        // extremes `Requant` allows, and shifts `to_i8` rejects (output 0 before the zero point).
        let mut rqs: std::vec::Vec<Requant> = [1e-9, 3e-5, 0.0123, 0.3, 0.9999, 1.7, 17.5, 3e5, 1e9]
            .iter()
            .map(|&m| Requant::from_real(m).unwrap())
            .collect();
        rqs.extend([
            Requant { multiplier: 0, shift: 0 },
            Requant { multiplier: i32::MAX, shift: 30 },
            Requant { multiplier: 1 << 30, shift: -31 },
            Requant { multiplier: 1 << 30, shift: 31 },
            Requant { multiplier: i32::MAX, shift: -40 },
        ]);
        let accs = [i32::MIN, -2_000_000_000, -77_777, -300, -1, 0, 1, 255, 12_345, 2_000_000_000, i32::MAX];
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for (zp, lo, hi) in [(0, -128, 127), (-128, -128, 127), (127, 0, 127), (5, -100, 6), (-3, -3, 3)] {
            // SAFETY: the CPU has AVX2 (checked at the top).
            let range = unsafe { OutputRange::new(zp, lo, hi) };
            for _ in 0..400 {
                let rq: [Requant; LANES] = core::array::from_fn(|_| rqs[next() as usize % rqs.len()]);
                let acc: [i32; LANES] = core::array::from_fn(|_| match next() % 3 {
                    0 => accs[next() as usize % accs.len()],
                    1 => next() as i32,
                    _ => (next() % 2001) as i32 - 1000,
                });
                // SAFETY: as above.
                let got = unsafe {
                    let block = RequantBlock::new(&rq);
                    requantise(_mm256_loadu_si256(acc.as_ptr().cast::<__m256i>()), &block, &range)
                };
                let want: [i8; LANES] = core::array::from_fn(|k| to_i8(rq[k], acc[k], zp, lo, hi));
                assert_eq!(got, want, "acc {acc:?} rq {rq:?} zp {zp} [{lo}, {hi}]");
            }
        }
    }
}
