//! The element-wise product for AVX2, 8 values at a time: `(a − a_zp)·(b − b_zp)` in int32 lanes
//! (exact: at most 255² in magnitude), then [`requantise`] with the tensor's one multiplier. The same
//! integers as the portable loop.

use core::arch::x86_64::{
    _mm_loadl_epi64, _mm256_cvtepi8_epi32, _mm256_mullo_epi32, _mm256_set1_epi32, _mm256_sub_epi32,
};

use super::requant_avx2::{LANES, OutputRange, RequantBlock, requantise};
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
            o[k..k + LANES].copy_from_slice(&requantise(_mm256_mullo_epi32(xv, yv), &rq, &range));
        }
        for ((d, &xi), &yi) in o[full..].iter_mut().zip(&x[full..]).zip(&b[full..]) {
            *d = to_i8(requant, (i32::from(xi) - a_zp) * (i32::from(yi) - b_zp), output_zp, -128, 127);
        }
    }
}
