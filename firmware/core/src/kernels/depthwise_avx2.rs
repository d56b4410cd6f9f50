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
    if shapes_ok(conv, input, weights, bias, requant, out) {
        for c0 in (0..conv.in_hwc[2]).step_by(LANES) {
            block(conv, input, weights, bias, requant, out, c0);
        }
    }
}

/// Whether `conv` and the buffers have the shapes the vector depthwise kernels take: `groups == in_c
/// == out_c`, a multiple of 8, at most [`MAX_DEPTHWISE_TAPS`] taps, every length as the shapes say.
pub(super) fn shapes_ok(
    conv: &Conv2d,
    input: &[i8],
    weights: &[i8],
    bias: &[i32],
    requant: &[Requant],
    out: &[i8],
) -> bool {
    let [ih, iw, c] = conv.in_hwc;
    let [oh, ow, oc] = conv.out_hwc;
    let taps = conv.kernel_hw[0] * conv.kernel_hw[1];
    let channels_ok = conv.groups == c && oc == c && c % LANES == 0;
    channels_ok
        && taps <= MAX_DEPTHWISE_TAPS
        && weights.len() == c * taps
        && bias.len() == c
        && requant.len() == c
        && input.len() == ih * iw * c
        && out.len() == oh * ow * c
}

/// The taps of output pixel `(oy, ox)`'s window that lie inside the input: rows `ky` of the range,
/// each with its columns `kx_lo..kx_hi` and the input pixel of its first one.
#[inline(always)]
pub(super) fn window(conv: &Conv2d, oy: usize, ox: usize) -> impl Iterator<Item = (usize, [usize; 2], usize)> {
    let [ih, iw, _] = conv.in_hwc;
    let [kh, kw] = conv.kernel_hw;
    let [pt, pl] = conv.pad_tl;
    let (y0, x0) = (oy * conv.stride_hw[0], ox * conv.stride_hw[1]);
    let (ky_lo, ky_hi) = (pt.saturating_sub(y0), kh.min((ih + pt).saturating_sub(y0)));
    let (kx_lo, kx_hi) = (pl.saturating_sub(x0), kw.min((iw + pl).saturating_sub(x0)));
    // A window wholly in the padding (possible with pads wider than the kernel) has no run.
    let rows = if kx_hi > kx_lo { ky_lo..ky_hi } else { 0..0 };
    rows.map(move |ky| (ky, [kx_lo, kx_hi], (y0 + ky - pt) * iw + x0 + kx_lo - pl))
}

/// Channels `c0..c0 + 8` of the depthwise `conv` on buffers [`shapes_ok`] accepted (`c0 + 8 ≤ c`).
#[target_feature(enable = "avx2")]
pub(super) fn block(
    conv: &Conv2d,
    input: &[i8],
    weights: &[i8],
    bias: &[i32],
    requant: &[Requant],
    out: &mut [i8],
    c0: usize,
) {
    let c = conv.in_hwc[2];
    let [oh, ow, _] = conv.out_hwc;
    let kw = conv.kernel_hw[1];
    let taps = conv.kernel_hw[0] * kw;
    let zp = _mm256_set1_epi32(conv.input_zp);
    let range = OutputRange::new(conv.output_zp, conv.act_min, conv.act_max);
    // The block's weights per tap, widened to int32 lanes.
    let mut w = [_mm256_set1_epi32(0); MAX_DEPTHWISE_TAPS];
    for (t, wt) in w.iter_mut().enumerate().take(taps) {
        let lanes: [i32; LANES] = core::array::from_fn(|j| i32::from(weights[(c0 + j) * taps + t]));
        // SAFETY: a 32-byte load of a 32-byte array.
        *wt = unsafe { _mm256_loadu_si256(lanes.as_ptr().cast::<__m256i>()) };
    }
    let rq = RequantBlock::new(&requant[c0..c0 + LANES]);
    // SAFETY: `c0 + LANES ≤ c = bias.len()`.
    let b = unsafe { _mm256_loadu_si256(bias.as_ptr().add(c0).cast::<__m256i>()) };
    for oy in 0..oh {
        for ox in 0..ow {
            let mut acc = b;
            for (ky, [kx_lo, kx_hi], first) in window(conv, oy, ox) {
                // The row's `n = kx_hi − kx_lo` valid taps: pixels `c` apart from the first, 8
                // channels each.
                let run = &input[first * c + c0..][..(kx_hi - kx_lo - 1) * c + LANES];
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
