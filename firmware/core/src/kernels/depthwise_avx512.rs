//! The depthwise convolution for AVX-512 on blocks of 16 channels, as [`depthwise_avx2`] does on
//! blocks of 8 (and does for a last block of 8): each tap one 16-lane multiply-add of `x − zp` by
//! the tap's weights, then [`requantise16`] (or two AVX2 [`requantise`] where a half does not take
//! the int32 path). The same integers as the portable kernel.

use core::arch::x86_64::{
    __m512i, _mm_loadu_si128, _mm512_add_epi32, _mm512_castsi512_si256, _mm512_cvtepi8_epi32,
    _mm512_extracti64x4_epi64, _mm512_loadu_si512, _mm512_mullo_epi32, _mm512_set1_epi32, _mm512_setzero_si512,
    _mm512_sub_epi32,
};

use super::depthwise_avx2::{self, shapes_ok, window};
use super::requant_avx2::{LANES, OutputRange, RequantBlock, requantise};
use super::requant_avx512::{Requant16, requantise16};
use super::{Conv2d, MAX_DEPTHWISE_TAPS};
use crate::quant::Requant;

/// Channels per block.
const BLOCK: usize = 16;

/// Runs the depthwise `conv` (`groups == in_c == out_c`, a multiple of 8, at most
/// [`MAX_DEPTHWISE_TAPS`] taps) on checked buffers; does nothing for any other shape.
#[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl")]
pub(super) fn depthwise(
    conv: &Conv2d,
    input: &[i8],
    weights: &[i8],
    bias: &[i32],
    requant: &[Requant],
    out: &mut [i8],
) {
    if !shapes_ok(conv, input, weights, bias, requant, out) {
        return;
    }
    let c = conv.in_hwc[2];
    let full = c - c % BLOCK;
    for c0 in (0..full).step_by(BLOCK) {
        block(conv, input, weights, bias, requant, out, c0);
    }
    if full < c {
        depthwise_avx2::block(conv, input, weights, bias, requant, out, full);
    }
}

/// Channels `c0..c0 + 16` of the depthwise `conv` on buffers [`shapes_ok`] accepted (`c0 + 16 ≤ c`).
#[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl")]
fn block(conv: &Conv2d, input: &[i8], weights: &[i8], bias: &[i32], requant: &[Requant], out: &mut [i8], c0: usize) {
    let c = conv.in_hwc[2];
    let [oh, ow, _] = conv.out_hwc;
    let kw = conv.kernel_hw[1];
    let taps = conv.kernel_hw[0] * kw;
    let zp = _mm512_set1_epi32(conv.input_zp);
    // The block's weights per tap, widened to int32 lanes.
    let mut w = [_mm512_setzero_si512(); MAX_DEPTHWISE_TAPS];
    for (t, wt) in w.iter_mut().enumerate().take(taps) {
        let lanes: [i32; BLOCK] = core::array::from_fn(|j| i32::from(weights[(c0 + j) * taps + t]));
        // SAFETY: a 64-byte load of a 64-byte array.
        *wt = unsafe { _mm512_loadu_si512(lanes.as_ptr().cast::<__m512i>()) };
    }
    let range = OutputRange::new(conv.output_zp, conv.act_min, conv.act_max);
    let halves = [RequantBlock::new(&requant[c0..c0 + LANES]), RequantBlock::new(&requant[c0 + LANES..c0 + BLOCK])];
    let rq16 = Requant16::new(&halves[0], &halves[1], &range);
    // SAFETY: `c0 + BLOCK ≤ c = bias.len()`.
    let b = unsafe { _mm512_loadu_si512(bias.as_ptr().add(c0).cast::<__m512i>()) };
    for oy in 0..oh {
        for ox in 0..ow {
            let mut acc = b;
            for (ky, [kx_lo, kx_hi], first) in window(conv, oy, ox) {
                // The row's `n = kx_hi − kx_lo` valid taps: pixels `c` apart from the first, 16
                // channels each.
                let run = &input[first * c + c0..][..(kx_hi - kx_lo - 1) * c + BLOCK];
                for (k, wt) in w[ky * kw + kx_lo..ky * kw + kx_hi].iter().enumerate() {
                    // SAFETY: a 16-byte load at `k·c` with `k < n`, inside `run` (`(n − 1)·c + 16`
                    // long).
                    let x = _mm512_cvtepi8_epi32(unsafe { _mm_loadu_si128(run.as_ptr().add(k * c).cast()) });
                    acc = _mm512_add_epi32(acc, _mm512_mullo_epi32(_mm512_sub_epi32(x, zp), *wt));
                }
            }
            let dst = &mut out[(oy * ow + ox) * c + c0..];
            match &rq16 {
                Some(rq16) => requantise16(acc, rq16, dst),
                None => {
                    requantise(_mm512_castsi512_si256(acc), &halves[0], &range, dst);
                    requantise(_mm512_extracti64x4_epi64::<1>(acc), &halves[1], &range, &mut dst[LANES..]);
                }
            }
        }
    }
}
