//! Element-wise kernels for AVX2, 8 values at a time, with the same integers as the portable loops:
//!
//! - the product: `(a − a_zp)·(b − b_zp)` in int32 lanes (exact: at most 255² in magnitude), then
//!   [`requantise`] with the tensor's one multiplier;
//! - the sum and the rescaling of a concatenation: `((x − zp) << 20)` through each operand's
//!   multiplier with [`apply_narrow`], for layers whose multipliers keep every rescaled term below
//!   2^29 in magnitude (so neither the portable code's int32 saturations nor an int32 sum of two
//!   terms can come into play); other layers take the portable loops.

use core::arch::x86_64::{
    __m256i, _mm_loadl_epi64, _mm256_add_epi32, _mm256_cvtepi8_epi32, _mm256_mullo_epi32, _mm256_set1_epi32,
    _mm256_sllv_epi32, _mm256_sub_epi32,
};

use super::requant_avx2::{LANES, OutputRange, RequantBlock, apply_narrow, requantise, store8};
use super::{ADD_LEFT_SHIFT, Operand};
use crate::quant::{Requant, to_i8};

/// `out = a · b` in real terms (see [`super::mul`]); `b` repeats over `a` (`a.len()` a multiple of
/// `b.len()`, checked by the caller; nothing is written otherwise).
#[target_feature(enable = "avx2")]
pub(super) fn mul(a: &[i8], a_zp: i32, b: &[i8], b_zp: i32, requant: Requant, output_zp: i32, out: &mut [i8]) {
    if b.is_empty() || !a.len().is_multiple_of(b.len()) || out.len() != a.len() {
        return;
    }
    let rq = RequantBlock::splat(requant);
    let range = OutputRange::new(output_zp, -128, 127);
    let (za, zb) = (_mm256_set1_epi32(a_zp), _mm256_set1_epi32(b_zp));
    let full = b.len() - b.len() % LANES;
    for (x, o) in a.chunks_exact(b.len()).zip(out.chunks_exact_mut(b.len())) {
        for k in (0..full).step_by(LANES) {
            // SAFETY: 8-byte loads at `k + 8 ≤ full ≤ b.len() = x.len()`.
            let (xv, yv) =
                unsafe { (_mm_loadl_epi64(x.as_ptr().add(k).cast()), _mm_loadl_epi64(b.as_ptr().add(k).cast())) };
            let xv = _mm256_sub_epi32(_mm256_cvtepi8_epi32(xv), za);
            let yv = _mm256_sub_epi32(_mm256_cvtepi8_epi32(yv), zb);
            requantise(_mm256_mullo_epi32(xv, yv), &rq, &range, &mut o[k..]);
        }
        for ((d, &xi), &yi) in o[full..].iter_mut().zip(&x[full..]).zip(&b[full..]) {
            *d = to_i8(requant, (i32::from(xi) - a_zp) * (i32::from(yi) - b_zp), output_zp, -128, 127);
        }
    }
}

/// An operand of [`add`] or of a concatenation in vector form: zero point and multiplier block.
struct Rescale {
    zero_point: __m256i,
    block: RequantBlock,
}

impl Rescale {
    /// The vector form of `q`, if its rescaled terms stay below 2^29 in magnitude (see the module docs).
    #[target_feature(enable = "avx2")]
    fn new(q: Operand) -> Option<Self> {
        let block = RequantBlock::splat(q.requant);
        // |x − zp| ≤ 255, so a term is at most 255 · 2^20 · M, plus one for the rounding.
        let bound = 255.0 * f64::from(1u32 << ADD_LEFT_SHIFT) * q.requant.to_real() + 1.0;
        (block.is_narrow() && bound < f64::from(1u32 << 29))
            .then(|| Self { zero_point: _mm256_set1_epi32(q.zero_point), block })
    }

    /// The rescaled terms of the 8 int8 values at `x[..8]` (needs `x.len() ≥ 8`).
    #[target_feature(enable = "avx2")]
    #[inline]
    fn terms(&self, x: &[i8]) -> __m256i {
        let x = &x[..LANES];
        // SAFETY: an 8-byte load of an 8-byte slice.
        let v = _mm256_cvtepi8_epi32(unsafe { _mm_loadl_epi64(x.as_ptr().cast()) });
        let shift = _mm256_set1_epi32(ADD_LEFT_SHIFT as i32);
        apply_narrow(_mm256_sllv_epi32(_mm256_sub_epi32(v, self.zero_point), shift), &self.block)
    }
}

/// `t + zp` narrowed to int8 (saturating), 8 lanes into `out[..8]`.
#[target_feature(enable = "avx2")]
#[inline]
fn store_i8(t: __m256i, zp: __m256i, out: &mut [i8]) {
    store8(_mm256_add_epi32(t, zp), out);
}

/// [`super::add`] on checked buffers for the vectors of 8; returns how many leading values it wrote
/// (0 when an operand's multiplier is outside the vector path; the caller finishes the rest).
#[target_feature(enable = "avx2")]
pub(super) fn add(a: &[i8], qa: Operand, b: &[i8], qb: Operand, output_zp: i32, out: &mut [i8]) -> usize {
    let (Some(ra), Some(rb)) = (Rescale::new(qa), Rescale::new(qb)) else { return 0 };
    let zp = _mm256_set1_epi32(output_zp);
    let full = out.len().min(a.len()).min(b.len()) / LANES * LANES;
    for k in (0..full).step_by(LANES) {
        store_i8(_mm256_add_epi32(ra.terms(&a[k..]), rb.terms(&b[k..])), zp, &mut out[k..]);
    }
    full
}

/// One part of [`super::concat_channels`]: `src` (`pixels` × `c` values) rescaled into `out`'s
/// channels `offset..offset + c` of `total` per pixel; returns whether it ran (`false`: the
/// multiplier is outside the vector path or `c` is not a multiple of 8; the caller runs the portable loop).
#[target_feature(enable = "avx2")]
pub(super) fn concat_part(
    src: &[i8],
    c: usize,
    q: Operand,
    total: usize,
    offset: usize,
    output_zp: i32,
    out: &mut [i8],
) -> bool {
    let Some(r) = Rescale::new(q) else { return false };
    if c == 0 || !c.is_multiple_of(LANES) || offset + c > total || src.len() / c * total > out.len() {
        return false;
    }
    let zp = _mm256_set1_epi32(output_zp);
    for (p, px) in src.chunks_exact(c).enumerate() {
        let dst = &mut out[p * total + offset..][..c];
        for k in (0..c).step_by(LANES) {
            store_i8(r.terms(&px[k..]), zp, &mut dst[k..]);
        }
    }
    true
}
