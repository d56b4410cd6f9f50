//! The depthwise convolution for AVX2 on blocks of 8 channels: each tap is one 8-lane multiply-add
//! of `x − zp` (int32) by the tap's weights, the accumulators stay in a register over the window, and
//! [`requantise`] narrows them. The same integers as the portable kernel: `bias + Σ (x − zp)·w`
//! over the window's taps inside the input (padding taps contribute nothing), wrapping int32.

use core::arch::x86_64::{
    __m256i, _mm_loadl_epi64, _mm256_add_epi32, _mm256_cvtepi8_epi32, _mm256_loadu_si256, _mm256_mullo_epi32,
    _mm256_set1_epi32, _mm256_sub_epi32,
};

use super::requant_avx2::{LANES, OutputRange, RequantBlock, requantise};
use super::{Conv2d, MAX_DEPTHWISE_TAPS};
use crate::quant::Requant;

/// Runs the depthwise `conv` (`groups == in_c == out_c`, a multiple of 8, at most
/// [`MAX_DEPTHWISE_TAPS`] taps) on checked buffers; does nothing for any other shape.
#[target_feature(enable = "avx2")]
pub(super) fn depthwise(
    conv: &Conv2d,
    input: &[i8],
    weights: &[i8],
    bias: &[i32],
    requant: &[Requant],
    out: &mut [i8],
) {
    let [ih, iw, c] = conv.in_hwc;
    let [oh, ow, _] = conv.out_hwc;
    let [kh, kw] = conv.kernel_hw;
    let [sh, sw] = conv.stride_hw;
    let [pt, pl] = conv.pad_tl;
    let taps = kh * kw;
    let shapes_ok = c % LANES == 0 && taps <= MAX_DEPTHWISE_TAPS && weights.len() == c * taps;
    if !(shapes_ok && bias.len() == c && requant.len() == c && input.len() == ih * iw * c && out.len() == oh * ow * c) {
        return;
    }
    let zp = _mm256_set1_epi32(conv.input_zp);
    let range = OutputRange::new(conv.output_zp, conv.act_min, conv.act_max);
    let mut w = [_mm256_set1_epi32(0); MAX_DEPTHWISE_TAPS];
    for c0 in (0..c).step_by(LANES) {
        // The block's weights per tap, widened to int32 lanes.
        for (t, wt) in w.iter_mut().enumerate().take(taps) {
            let lanes: [i32; LANES] = core::array::from_fn(|j| i32::from(weights[(c0 + j) * taps + t]));
            // SAFETY: a 32-byte load of a 32-byte array.
            *wt = unsafe { _mm256_loadu_si256(lanes.as_ptr().cast::<__m256i>()) };
        }
        let rq = RequantBlock::new(&requant[c0..c0 + LANES]);
        // SAFETY: `c0 + LANES ≤ c = bias.len()`.
        let b = unsafe { _mm256_loadu_si256(bias.as_ptr().add(c0).cast::<__m256i>()) };
        for oy in 0..oh {
            let y0 = oy * sh;
            let (ky_lo, ky_hi) = (pt.saturating_sub(y0), kh.min((ih + pt).saturating_sub(y0)));
            for ox in 0..ow {
                let x0 = ox * sw;
                let (kx_lo, kx_hi) = (pl.saturating_sub(x0), kw.min((iw + pl).saturating_sub(x0)));
                let mut acc = b;
                let n = kx_hi.saturating_sub(kx_lo);
                for ky in (ky_lo..ky_hi).filter(|_| n > 0) {
                    // The row's valid taps: `n` pixels `c` apart from the first, 8 channels each.
                    let first = ((y0 + ky - pt) * iw + x0 + kx_lo - pl) * c + c0;
                    let run = &input[first..first + (n - 1) * c + LANES];
                    for (k, wt) in w[ky * kw + kx_lo..ky * kw + kx_hi].iter().enumerate() {
                        // SAFETY: an 8-byte load at `k·c` with `k < n`, inside `run` (`(n − 1)·c + 8` long).
                        let x = _mm256_cvtepi8_epi32(unsafe { _mm_loadl_epi64(run.as_ptr().add(k * c).cast()) });
                        acc = _mm256_add_epi32(acc, _mm256_mullo_epi32(_mm256_sub_epi32(x, zp), *wt));
                    }
                }
                requantise(acc, &rq, &range, &mut out[(oy * ow + ox) * c + c0..]);
            }
        }
    }
}
