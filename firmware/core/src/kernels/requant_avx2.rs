//! [`to_i8`](crate::quant::to_i8) on 8 accumulators at once (AVX2), bit for bit. The 64-bit products
//! `acc · multiplier` (`vpmuldq`, even and odd channels apart) plus the rounding constant
//! `2^(right − 1)` are exact; then, per block of 8 channels:
//!
//! - when every channel shifts right by at least 32 (multipliers below ½, the usual case), the high
//!   halves of the products are `⌊v / 2^32⌋`, and an int32 arithmetic shift by `right − 32` finishes
//!   the division; the result fits in int32, so the zero point and the clamp are int32 operations;
//! - otherwise an exact 64-bit arithmetic shift is built from the logical one
//!   (`((v ⊕ 2^63) >> right) − (2^63 >> right)`) and the clamp runs in 64 bits, so multipliers of ½
//!   and above saturate as the scalar code does.

use core::arch::x86_64::{
    __m128i, __m256i, _mm_packs_epi16, _mm_storel_epi64, _mm256_add_epi32, _mm256_add_epi64, _mm256_blend_epi32,
    _mm256_blendv_epi8, _mm256_castsi256_si128, _mm256_cmpgt_epi64, _mm256_loadu_si256, _mm256_max_epi32,
    _mm256_min_epi32, _mm256_mul_epi32, _mm256_packs_epi32, _mm256_permute4x64_epi64, _mm256_set1_epi32,
    _mm256_set1_epi64x, _mm256_slli_epi64, _mm256_srav_epi32, _mm256_srli_epi64, _mm256_srlv_epi64, _mm256_sub_epi64,
    _mm256_xor_si256,
};

use core::mem::MaybeUninit;

use crate::quant::Requant;

/// Channels per block.
pub(super) const LANES: usize = 8;

/// The requantisation of 8 channels in vector form. Per 64-bit lane (even channels 0, 2, 4, 6 and
/// odd channels 1, 3, 5, 7 apart, the odd ones already in the low halves): the multiplier, the
/// rounding constant, the shift and the shifted sign bit; and the shifts less 32 in channel order.
/// A channel whose shift is outside what `to_i8` accepts gets multiplier 0 and shift 32, which
/// yields 0 as `to_i8` does.
#[derive(Clone, Copy)]
pub(super) struct RequantBlock {
    pub(super) multiplier: [__m256i; 2],
    pub(super) round: [__m256i; 2],
    right: [__m256i; 2],
    sign: [__m256i; 2],
    pub(super) right_less_32: __m256i,
    /// Whether every shift is at least 32 (the int32 path).
    narrow: bool,
}

/// The output zero point and clamp of a layer, in the vector forms [`requantise`] needs.
#[derive(Clone, Copy)]
pub(super) struct OutputRange {
    pub(super) zero_point: __m256i,
    /// `act_min` and `act_max` in every 32-bit lane.
    pub(super) min: __m256i,
    pub(super) max: __m256i,
    /// `act_min − zp` and `act_max − zp` in every 64-bit lane.
    lo: __m256i,
    hi: __m256i,
    /// Whether `[act_min, act_max]` is narrower than int8's range.
    pub(super) clamps: bool,
}

impl OutputRange {
    /// The range `[lo, hi]` around zero point `zp`.
    #[target_feature(enable = "avx2")]
    pub(super) fn new(zp: i32, lo: i8, hi: i8) -> Self {
        Self {
            zero_point: _mm256_set1_epi32(zp),
            min: _mm256_set1_epi32(i32::from(lo)),
            max: _mm256_set1_epi32(i32::from(hi)),
            lo: _mm256_set1_epi64x(i64::from(lo) - i64::from(zp)),
            hi: _mm256_set1_epi64x(i64::from(hi) - i64::from(zp)),
            clamps: (lo, hi) != (i8::MIN, i8::MAX),
        }
    }
}

impl RequantBlock {
    /// The block of the 8 channels `rq` (later entries are ignored; missing ones give 0).
    #[target_feature(enable = "avx2")]
    pub(super) fn new(rq: &[Requant]) -> Self {
        let mut multiplier = [[0i64; 4]; 2];
        let mut right = [[32i64; 4]; 2];
        let mut right_less_32 = [0i32; LANES];
        for (k, r) in rq.iter().take(LANES).enumerate() {
            let s = 31 - r.shift;
            let (m, s) = if (1..=62).contains(&s) { (r.multiplier, s) } else { (0, 32) };
            multiplier[k % 2][k / 2] = i64::from(m);
            right[k % 2][k / 2] = i64::from(s);
            right_less_32[k] = (s - 32).max(0);
        }
        Self {
            multiplier: multiplier.map(|m| load_i64(&m)),
            round: right.map(|r| load_i64(&r.map(|s| 1i64 << (s - 1)))),
            right: right.map(|r| load_i64(&r)),
            sign: right.map(|r| load_i64(&r.map(|s| (i64::MIN as u64 >> s) as i64))),
            right_less_32: load_i32(&right_less_32),
            narrow: right.iter().flatten().all(|&s| s >= 32),
        }
    }

    /// Whether every shift is at least 32, so [`apply_narrow`] applies.
    pub(super) fn is_narrow(&self) -> bool {
        self.narrow
    }

    /// The same requantisation for all 8 lanes (a per-tensor multiplier).
    #[target_feature(enable = "avx2")]
    pub(super) fn splat(rq: Requant) -> Self {
        Self::new(&[rq; LANES])
    }
}

/// A 32-byte unaligned load of 4 `i64`.
#[target_feature(enable = "avx2")]
fn load_i64(v: &[i64; 4]) -> __m256i {
    // SAFETY: the array is 32 bytes long.
    unsafe { _mm256_loadu_si256(v.as_ptr().cast::<__m256i>()) }
}

/// A 32-byte unaligned load of 8 `i32`.
#[target_feature(enable = "avx2")]
fn load_i32(v: &[i32; 8]) -> __m256i {
    // SAFETY: the array is 32 bytes long.
    unsafe { _mm256_loadu_si256(v.as_ptr().cast::<__m256i>()) }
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

/// `Requant::apply` on 8 accumulators for a block whose every shift is at least 32 (see
/// [`RequantBlock::is_narrow`]): in that case the result always fits in int32, so nothing saturates.
#[target_feature(enable = "avx2")]
#[inline]
pub(super) fn apply_narrow(acc: __m256i, b: &RequantBlock) -> __m256i {
    let odd = _mm256_srli_epi64::<32>(acc);
    narrow_shift(
        [
            _mm256_add_epi64(_mm256_mul_epi32(acc, b.multiplier[0]), b.round[0]),
            _mm256_add_epi64(_mm256_mul_epi32(odd, b.multiplier[1]), b.round[1]),
        ],
        b,
    )
}

/// `⌊v / 2^right⌋` of the rounded even and odd products `v`, in channel order, for shifts ≥ 32:
/// the high halves are `⌊v / 2^32⌋`, and an int32 arithmetic shift finishes the division.
#[target_feature(enable = "avx2")]
#[inline]
fn narrow_shift(v: [__m256i; 2], b: &RequantBlock) -> __m256i {
    let high = _mm256_blend_epi32::<0b1010_1010>(_mm256_srli_epi64::<32>(v[0]), v[1]);
    _mm256_srav_epi32(high, b.right_less_32)
}

/// Writes to `dst[..8]` the 8 int8 outputs of the 8 accumulators `acc` (channel order), as `to_i8`
/// gives them.
#[target_feature(enable = "avx2")]
#[inline]
pub(super) fn requantise(acc: __m256i, b: &RequantBlock, out: &OutputRange, dst: &mut [i8]) {
    // The odd channels shifted down into the low halves of the 64-bit lanes, next to the even ones.
    let odd = _mm256_srli_epi64::<32>(acc);
    let v = [
        _mm256_add_epi64(_mm256_mul_epi32(acc, b.multiplier[0]), b.round[0]),
        _mm256_add_epi64(_mm256_mul_epi32(odd, b.multiplier[1]), b.round[1]),
    ];
    let v = if b.narrow {
        let r = _mm256_add_epi32(narrow_shift(v, b), out.zero_point);
        // The narrowing saturates to [−128, 127] by itself; a fused activation clamps tighter.
        if out.clamps { _mm256_min_epi32(_mm256_max_epi32(r, out.min), out.max) } else { r }
    } else {
        let top = _mm256_set1_epi64x(i64::MIN);
        let mut scaled = v;
        for (k, s) in scaled.iter_mut().enumerate() {
            let shifted = _mm256_sub_epi64(_mm256_srlv_epi64(_mm256_xor_si256(v[k], top), b.right[k]), b.sign[k]);
            let c = _mm256_blendv_epi8(shifted, out.lo, _mm256_cmpgt_epi64(out.lo, shifted));
            *s = _mm256_blendv_epi8(c, out.hi, _mm256_cmpgt_epi64(c, out.hi));
        }
        // Odd results back into the high halves: 8 int32 in channel order.
        let r = _mm256_blend_epi32::<0b1010_1010>(scaled[0], _mm256_slli_epi64::<32>(scaled[1]));
        _mm256_add_epi32(r, out.zero_point)
    };
    store8(v, dst);
}

/// Narrows 8 int32 lanes to int8 with saturation (`[−128, 127]`, so values already inside stay as
/// they are) and writes them to `dst[..8]`.
#[target_feature(enable = "avx2")]
#[inline]
pub(super) fn store8(v: __m256i, dst: &mut [i8]) {
    // int16 [v0..v3, v0..v3 | v4..v7, v4..v7]; bring v4..v7 next to v0..v3, then to bytes.
    let w = _mm256_castsi256_si128(_mm256_permute4x64_epi64::<0b1000>(_mm256_packs_epi32(v, v)));
    let dst = &mut dst[..LANES];
    // SAFETY: an 8-byte store into an 8-byte slice.
    unsafe { _mm_storel_epi64(dst.as_mut_ptr().cast::<__m128i>(), _mm_packs_epi16(w, w)) };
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
        let mut rqs: std::vec::Vec<Requant> = [1e-9, 3e-5, 0.0123, 0.3, 0.4999, 0.5, 0.9999, 1.7, 17.5, 3e5, 1e9]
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
        // Blocks drawn from the multipliers below ½ (and the rejected shifts) take the int32 path,
        // the others (almost always) the 64-bit one.
        let narrow: std::vec::Vec<Requant> =
            rqs.iter().copied().filter(|r| r.shift <= -1 || !(1..=62).contains(&(31 - r.shift))).collect();
        assert!(narrow.len() >= 5 && narrow.len() < rqs.len());
        for (zp, lo, hi) in [(0, -128, 127), (-128, -128, 127), (127, 0, 127), (5, -100, 6), (-3, -3, 3)] {
            // SAFETY: the CPU has AVX2 (checked at the top).
            let range = unsafe { OutputRange::new(zp, lo, hi) };
            for case in 0..800 {
                let pool = if case % 2 == 0 { &narrow } else { &rqs };
                let rq: [Requant; LANES] = core::array::from_fn(|_| pool[next() as usize % pool.len()]);
                let acc: [i32; LANES] = core::array::from_fn(|_| match next() % 3 {
                    0 => accs[next() as usize % accs.len()],
                    1 => next() as i32,
                    _ => (next() % 2001) as i32 - 1000,
                });
                // SAFETY: as above.
                let mut got = [0i8; LANES];
                unsafe {
                    let block = RequantBlock::new(&rq);
                    requantise(_mm256_loadu_si256(acc.as_ptr().cast::<__m256i>()), &block, &range, &mut got);
                }
                let want: [i8; LANES] = core::array::from_fn(|k| to_i8(rq[k], acc[k], zp, lo, hi));
                assert_eq!(got, want, "acc {acc:?} rq {rq:?} zp {zp} [{lo}, {hi}]");
            }
        }
    }
}
