//! The pointwise convolution for AVX-512 VNNI, register-blocked: the accumulators of up to
//! [`PIXELS`] pixels × 16 output channels stay in registers over the whole input-channel loop, and
//! each `vpdpbusd` multiplies four input channels for 16 outputs at once.
//!
//! `vpdpbusd` multiplies unsigned by signed bytes, so the pixels are staged as `x + 128` (their sign
//! bit flipped, in [0, 255]) and the accumulators end as `bias + Σ (x + 128)·w − (zp + 128)·Σw`, with
//! `Σw` summed by the same instruction against bytes of 1: the same integer as the portable kernel's
//! `(bias − zp·Σw) + Σ x·w`, wrapping alike. The weights, stored `[in][out]`, are interleaved four
//! input rows at a time into the `[out][4]` bytes the instruction reads; rows past the last input
//! channel are zero, so whatever pads the staged pixels contributes nothing. The int32 sums are
//! requantised 16 channels at a time by [`requantise16`] where both halves take the int32 path, else
//! 8 at a time by the AVX2 [`requantise`].

use core::arch::x86_64::{
    __m128i, __m512i, _mm_maskz_loadu_epi8, _mm_setzero_si128, _mm_unpackhi_epi8, _mm_unpackhi_epi16,
    _mm_unpacklo_epi8, _mm_unpacklo_epi16, _mm256_storeu_si256, _mm512_add_epi32, _mm512_castsi128_si512,
    _mm512_castsi512_si256, _mm512_dpbusd_epi32, _mm512_extracti64x4_epi64, _mm512_inserti32x4,
    _mm512_mask_storeu_epi8, _mm512_maskz_loadu_epi8, _mm512_maskz_loadu_epi32, _mm512_mullo_epi32, _mm512_set1_epi8,
    _mm512_set1_epi32, _mm512_setzero_si512, _mm512_sub_epi32, _mm512_xor_si512,
};
use core::mem::MaybeUninit;

use super::MAX_PATCH;
use super::gemm_avx2::Output;
use super::requant_avx2::{LANES, requantise};
use super::requant_avx512::{Requant16, requantise16};
use crate::quant::to_i8;

/// Pixels per register block.
pub(super) const PIXELS: usize = 8;

/// Output channels per vector.
const BLOCK: usize = 16;

/// Writes `out[p·oc + o]`, the requantised `bias[o] + Σ_i (x[p·ic + i] − zp) · w[i·oc + o]`, for the
/// `R ≤ PIXELS` pixels of `x` (`R · ic` values) and every output `o < oc`. Does nothing unless
/// `0 < ic ≤ MAX_PATCH`, `w.len() == ic · oc`, `bias` and `q`'s multipliers hold `oc` values and
/// `out` `R · oc` (the caller checked; this keeps every access in bounds on its own).
#[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl,avx512vnni")]
pub(super) fn pointwise_pixels<const R: usize>(
    x: &[i8],
    zp: i32,
    w: &[i8],
    bias: &[i32],
    q: Output<'_>,
    out: &mut [i8],
) {
    let Some((ic, oc)) = q.shapes(R, PIXELS, x, w, bias, out) else { return };
    let quads = ic.div_ceil(4);
    let mut xs = [[MaybeUninit::<u32>::uninit(); MAX_PATCH / 4]; R];
    for (row, px) in xs.iter_mut().zip(x.chunks_exact(ic)) {
        stage_pixel(px, &mut row[..quads]);
    }
    let ones = _mm512_set1_epi8(1);
    for ob in (0..oc).step_by(BLOCK) {
        let lanes = (oc - ob).min(BLOCK);
        let mask = u16::MAX >> (BLOCK - lanes);
        let mut acc = [_mm512_setzero_si512(); R];
        let mut sum_w = _mm512_setzero_si512();
        for j in 0..quads {
            let wq = weight_quad(w, ic, oc, ob, 4 * j, mask);
            sum_w = _mm512_dpbusd_epi32(sum_w, ones, wq);
            for (a, row) in acc.iter_mut().zip(&xs) {
                // SAFETY: `row[j]` with `j < quads` was written by `stage_pixel`.
                let xv = _mm512_set1_epi32(unsafe { row[j].assume_init() } as i32);
                *a = _mm512_dpbusd_epi32(*a, xv, wq);
            }
        }
        // SAFETY: a masked load of the `lanes ≤ oc − ob` biases at `ob` (the rest are not read).
        let b = unsafe { _mm512_maskz_loadu_epi32(mask, bias.as_ptr().add(ob)) };
        let offset = _mm512_sub_epi32(b, _mm512_mullo_epi32(sum_w, _mm512_set1_epi32(zp + 128)));
        let (lo, hi) = (q.blocks.get(ob / LANES), q.blocks.get(ob / LANES + 1));
        let rq16 = match (lo, hi) {
            (Some(lo), Some(hi)) if lanes == BLOCK => Requant16::new(lo, hi, &q.range),
            _ => None,
        };
        for (p, a) in acc.iter().enumerate() {
            let sums = _mm512_add_epi32(*a, offset);
            if let Some(rq16) = &rq16 {
                requantise16(sums, rq16, &mut out[p * oc + ob..]);
                continue;
            }
            let halves = [_mm512_castsi512_si256(sums), _mm512_extracti64x4_epi64::<1>(sums)];
            for (h, half) in halves.into_iter().enumerate() {
                let o0 = ob + h * LANES;
                let dst = &mut out[p * oc..][..oc];
                match q.blocks.get(o0 / LANES) {
                    Some(rq) if o0 + LANES <= oc => requantise(half, rq, &q.range, &mut dst[o0..]),
                    _ if o0 < oc => {
                        let mut v = [0i32; LANES];
                        // SAFETY: a 32-byte store into a 32-byte array.
                        unsafe { _mm256_storeu_si256(v.as_mut_ptr().cast(), half) };
                        for ((d, &s), &rq) in dst[o0..].iter_mut().zip(&v).zip(&q.requant[o0..]) {
                            *d = to_i8(rq, s, q.zero_point, q.min, q.max);
                        }
                    }
                    _ => {}
                }
            }
        }
    }
}

/// Writes one pixel's channels as `x + 128` bytes into the `row.len()` u32 of `row` (4 channels
/// each; past the last channel the bytes are 128, read only against zero weights).
#[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
fn stage_pixel(px: &[i8], row: &mut [MaybeUninit<u32>]) {
    let flip = _mm512_set1_epi8(i8::MIN);
    for (src, dst) in px.chunks(64).zip(row.chunks_mut(16)) {
        let (n, slots) = (src.len(), dst.len());
        let load = u64::MAX >> (64 - n);
        let store = u64::MAX >> (64 - 4 * slots);
        // SAFETY: a masked load of the `n ≤ 64` bytes of `src` and a masked store of `4 · slots ≤
        // 64` bytes to the `slots` u32 of `dst`: no lane outside either slice is touched.
        unsafe {
            let v = _mm512_xor_si512(_mm512_maskz_loadu_epi8(load, src.as_ptr()), flip);
            _mm512_mask_storeu_epi8(dst.as_mut_ptr().cast(), store, v);
        }
    }
}

/// The weights of inputs `i..i + 4` (rows past `ic` as zero) for the outputs `ob..` that `mask`
/// selects, interleaved as `vpdpbusd` reads them: output `o`'s four bytes in 32-bit lane `o − ob`.
#[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl,avx512vnni")]
#[inline]
fn weight_quad(w: &[i8], ic: usize, oc: usize, ob: usize, i: usize, mask: u16) -> __m512i {
    let row = |k: usize| -> __m128i {
        if i + k < ic {
            // SAFETY: the lanes `mask` selects are outputs `ob..oc` of input row `i + k < ic`, inside
            // `w` (`ic · oc` long); the masked-off ones are not read.
            unsafe { _mm_maskz_loadu_epi8(mask, w.as_ptr().add((i + k) * oc + ob)) }
        } else {
            _mm_setzero_si128()
        }
    };
    let (r0, r1, r2, r3) = (row(0), row(1), row(2), row(3));
    // Bytes of inputs (i, i + 1) and (i + 2, i + 3) paired per output, then the pairs paired.
    let (lo01, hi01) = (_mm_unpacklo_epi8(r0, r1), _mm_unpackhi_epi8(r0, r1));
    let (lo23, hi23) = (_mm_unpacklo_epi8(r2, r3), _mm_unpackhi_epi8(r2, r3));
    let v = _mm512_castsi128_si512(_mm_unpacklo_epi16(lo01, lo23));
    let v = _mm512_inserti32x4::<1>(v, _mm_unpackhi_epi16(lo01, lo23));
    let v = _mm512_inserti32x4::<2>(v, _mm_unpacklo_epi16(hi01, hi23));
    _mm512_inserti32x4::<3>(v, _mm_unpackhi_epi16(hi01, hi23))
}
