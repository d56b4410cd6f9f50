//! The pointwise convolution for AVX2, register-blocked: the accumulators of up to [`PIXELS`] pixels
//! × 8 output channels stay in registers over the whole input-channel loop, and each `vpmaddwd`
//! multiplies a pair of input channels for 8 outputs at once.
//!
//! The input zero point is subtracted while the pixels are staged as int16 (`x − zp` lies in
//! [−255, 255]), so the accumulators start at the bias: `bias + Σ (x − zp)·w`, which wraps to the
//! same int32 as the portable kernel's `(bias − zp·Σw) + Σ x·w`. Each product is at most 255·128
//! and a pair's sum fits in int32, so `vpmaddwd` is exact; the int32 additions wrap alike.

use core::mem::MaybeUninit;

use core::arch::x86_64::{
    __m128i, __m256i, _mm_cvtepi8_epi16, _mm_loadl_epi64, _mm_loadu_si128, _mm_setzero_si128, _mm_storeu_si128,
    _mm_sub_epi16, _mm_unpacklo_epi8, _mm256_add_epi32, _mm256_castsi256_si128, _mm256_cvtepi8_epi16,
    _mm256_loadu_si256, _mm256_madd_epi16, _mm256_set1_epi16, _mm256_set1_epi32, _mm256_storeu_si256, _mm256_sub_epi16,
};

use super::MAX_PATCH;
use super::requant_avx2::{LANES, OutputRange, RequantBlock, requantise, stage};
use crate::quant::{Requant, to_i8};

/// Pixels per register block.
pub(super) const PIXELS: usize = 4;

/// The requantisation of one layer: per-channel multipliers (also as one [`RequantBlock`] per 8
/// channels), output zero point and clamp.
#[derive(Clone, Copy)]
pub(super) struct Output<'a> {
    pub(super) requant: &'a [Requant],
    pub(super) blocks: &'a [RequantBlock],
    pub(super) range: OutputRange,
    pub(super) zero_point: i32,
    pub(super) min: i8,
    pub(super) max: i8,
}

impl<'a> Output<'a> {
    /// The layer's requantisation, its vector blocks staged in `slots` (one per full 8 channels).
    #[target_feature(enable = "avx2")]
    pub(super) fn new(
        requant: &'a [Requant],
        slots: &'a mut [MaybeUninit<RequantBlock>],
        zero_point: i32,
        min: i8,
        max: i8,
    ) -> Self {
        let blocks = stage(requant, slots);
        Self { requant, blocks, range: OutputRange::new(zero_point, min, max), zero_point, min, max }
    }

    /// `(ic, oc)` of the product of `rows ≤ max_rows` pixels `x` by the `[ic][oc]` weights `w`, the
    /// `oc` biases `bias` and this requantisation, into `out`: `None` unless every length agrees and
    /// `0 < ic ≤ MAX_PATCH`.
    pub(super) fn shapes(
        &self,
        rows: usize,
        max_rows: usize,
        x: &[i8],
        w: &[i8],
        bias: &[i32],
        out: &[i8],
    ) -> Option<(usize, usize)> {
        let ic = x.len() / rows.max(1);
        let oc = bias.len();
        let lengths_ok = x.len() == rows * ic && w.len() == ic * oc && out.len() == rows * oc;
        (rows <= max_rows && lengths_ok && self.requant.len() == oc && (1..=MAX_PATCH).contains(&ic))
            .then_some((ic, oc))
    }
}

/// Writes `out[p·oc + o]`, the requantised `bias[o] + Σ_i (x[p·ic + i] − zp) · w[i·oc + o]`, for the
/// `R ≤ PIXELS` pixels of `x` (`R · ic` values) and every output `o < oc`. Does nothing unless
/// `0 < ic ≤ MAX_PATCH`, `w.len() == ic · oc`, `bias` and `q.requant` hold `oc` values and `out`
/// `R · oc` (the caller checked; this keeps every access in bounds on its own).
#[target_feature(enable = "avx2")]
pub(super) fn pointwise_pixels<const R: usize>(
    x: &[i8],
    zp: i32,
    w: &[i8],
    bias: &[i32],
    q: Output<'_>,
    out: &mut [i8],
) {
    let Some((ic, oc)) = q.shapes(R, PIXELS, x, w, bias, out) else { return };
    // Each pixel's `x − zp` as int16, 16 channels a vector (a zero past the last channel, so an odd
    // last channel pairs with 0); channels 2j and 2j + 1 form the u32 that `vpmaddwd` broadcasts.
    // Only the first `pairs` u32 of a row are written and read, so the buffer is never zeroed.
    let pairs = ic.div_ceil(2);
    let mut xp = [[MaybeUninit::<u32>::uninit(); MAX_PATCH / 2]; R];
    let zp16 = _mm256_set1_epi16(zp as i16);
    for (row, px) in xp.iter_mut().zip(x.chunks_exact(ic)) {
        let mut chunks = px.chunks_exact(16);
        for (k, c) in chunks.by_ref().enumerate() {
            // SAFETY: a 16-byte load of a 16-byte chunk, and a 32-byte store to the 8 u32 slots
            // `8k..8k + 8`, which lie inside the row (`8k + 8 ≤ ic / 2 ≤ MAX_PATCH / 2`).
            unsafe {
                let v = _mm256_sub_epi16(_mm256_cvtepi8_epi16(_mm_loadu_si128(c.as_ptr().cast())), zp16);
                _mm256_storeu_si256(row.as_mut_ptr().add(8 * k).cast::<__m256i>(), v);
            }
        }
        let rest = chunks.remainder();
        let mut row = &mut row[(ic - rest.len()) / 2..pairs];
        let mut rest = rest;
        if rest.len() >= 8 {
            // SAFETY: an 8-byte load of the first 8 remaining channels and a 16-byte store to the
            // 4 u32 slots that follow the full vectors (inside the row: `rest.len() ≥ 8`).
            unsafe {
                let v = _mm_sub_epi16(
                    _mm_cvtepi8_epi16(_mm_loadl_epi64(rest.as_ptr().cast())),
                    _mm256_castsi256_si128(zp16),
                );
                _mm_storeu_si128(row.as_mut_ptr().cast::<__m128i>(), v);
            }
            (row, rest) = (&mut row[4..], &rest[8..]);
        }
        for (v, two) in row.iter_mut().zip(rest.chunks(2)) {
            let lo = (i32::from(two[0]) - zp) as i16 as u16;
            let hi = two.get(1).map_or(0, |&b| (i32::from(b) - zp) as i16 as u16);
            v.write(u32::from(lo) | (u32::from(hi) << 16));
        }
    }
    let zero = _mm_setzero_si128();
    let full = oc - oc % LANES;
    for ob in (0..full).step_by(LANES) {
        // SAFETY (every load and store of this loop): `ob + LANES ≤ oc`, so the 8 lanes of `bias`
        // at `ob` and every 8-byte weight load at `i·oc + ob` with `i < ic` lie inside their
        // slices (lengths checked above); `xp[p][j]` with `j < pairs` was written above.
        let b = unsafe { _mm256_loadu_si256(bias.as_ptr().add(ob).cast::<__m256i>()) };
        let mut acc = [b; R];
        for j in 0..pairs {
            let i = 2 * j;
            let w0 = unsafe { _mm_loadl_epi64(w.as_ptr().add(i * oc + ob).cast()) };
            let w1 =
                if i + 1 < ic { unsafe { _mm_loadl_epi64(w.as_ptr().add((i + 1) * oc + ob).cast()) } } else { zero };
            // (w[i][o], w[i + 1][o]) for the 8 outputs, as int16 pairs.
            let wp = _mm256_cvtepi8_epi16(_mm_unpacklo_epi8(w0, w1));
            for (a, row) in acc.iter_mut().zip(&xp) {
                let xv = _mm256_set1_epi32(unsafe { row[j].assume_init() } as i32);
                *a = _mm256_add_epi32(*a, _mm256_madd_epi16(wp, xv));
            }
        }
        let Some(rq) = q.blocks.get(ob / LANES) else { return };
        for (p, a) in acc.iter().enumerate() {
            requantise(*a, rq, &q.range, &mut out[p * oc + ob..]);
        }
    }
    // The outputs past the last full vector, one at a time.
    for o in full..oc {
        for (p, px) in x.chunks_exact(ic).enumerate() {
            let acc = px
                .iter()
                .enumerate()
                .fold(bias[o], |a, (i, &xi)| a.wrapping_add((i32::from(xi) - zp) * i32::from(w[i * oc + o])));
            out[p * oc + o] = to_i8(q.requant[o], acc, q.zero_point, q.min, q.max);
        }
    }
}
