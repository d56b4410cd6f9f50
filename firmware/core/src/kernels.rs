//! Int8 kernels over caller-provided buffers (HWC layout, channels last), with the quantisation and
//! rounding rule of [`crate::quant`]. Every kernel checks its buffer lengths first and returns
//! [`KernelError`] instead of reading or writing out of bounds.
//!
//! Conventions: activations `int8` with a per-tensor zero point; weights `int8` symmetric (zero point
//! 0) per output channel; conv weights `[out_c][kh][kw][in_c / groups]` (or input-major, see
//! [`Pointwise`] and [`Conv2d::run_in_major`]), fully-connected weights
//! `[out][in]`; bias `int32` in the accumulator scale `s_in · s_w[c]`. Positions outside the input
//! (padding) hold the input zero point, i.e. real 0, and contribute nothing. Fused ReLU/ReLU6 are the
//! output clamp `[act_min, act_max]`; sigmoid, tanh and SiLU are 256-entry tables ([`apply_lut`]).
//!
//! On x86-64 with AVX2 (detected at run time) the convolutions and element-wise kernels take the
//! register-blocked versions of the `*_avx2` submodules, and the pointwise products those of
//! `gemm_vnni` where the CPU also has AVX-512 VNNI; all compute the same integers as the portable
//! loops (tested for equality). Like those, they stage per-layer data on the stack, never on the
//! heap: a one-group convolution on these paths needs about 140 KiB of it.

use crate::quant::{Requant, to_i8};

#[cfg(target_arch = "x86_64")]
use core::mem::MaybeUninit;

#[cfg(target_arch = "x86_64")]
mod depthwise_avx2;
#[cfg(target_arch = "x86_64")]
mod depthwise_avx512;
#[cfg(target_arch = "x86_64")]
mod elementwise_avx2;
#[cfg(target_arch = "x86_64")]
mod gemm_avx2;
#[cfg(target_arch = "x86_64")]
mod gemm_vnni;
#[cfg(target_arch = "x86_64")]
mod gemm_x86;
mod in_major;
#[cfg(target_arch = "x86_64")]
mod lut_vbmi;
#[cfg(target_arch = "x86_64")]
mod requant_avx2;
#[cfg(target_arch = "x86_64")]
mod requant_avx512;

/// A buffer whose length does not match the kernel's shapes, or an impossible shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelError {
    /// Which buffer or parameter.
    pub what: &'static str,
}

fn check(ok: bool, what: &'static str) -> Result<(), KernelError> {
    if ok { Ok(()) } else { Err(KernelError { what }) }
}

/// The product of `dims`, or `None` on overflow.
fn product(dims: &[usize]) -> Option<usize> {
    dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
}

/// Whether `zp` is a valid int8 zero point (so `x − zp` cannot overflow).
fn zero_point_ok(zp: i32) -> bool {
    (-128..=127).contains(&zp)
}

/// 2-D convolution (any stride, padding and groups; depthwise when `groups == in_c`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2d {
    /// Input shape `[h, w, c]`.
    pub in_hwc: [usize; 3],
    /// Output shape `[h, w, c]`.
    pub out_hwc: [usize; 3],
    /// Kernel size `[kh, kw]`.
    pub kernel_hw: [usize; 2],
    /// Stride `[sh, sw]`.
    pub stride_hw: [usize; 2],
    /// Padding before the first row and column `[top, left]`.
    pub pad_tl: [usize; 2],
    /// Channel groups (`in_c` and `out_c` divisible by it).
    pub groups: usize,
    /// Input zero point.
    pub input_zp: i32,
    /// Output zero point.
    pub output_zp: i32,
    /// Output clamp low (fused activation).
    pub act_min: i8,
    /// Output clamp high.
    pub act_max: i8,
}

impl Conv2d {
    /// Number of weights the layer has (saturating).
    pub fn weight_len(&self) -> usize {
        let [kh, kw] = self.kernel_hw;
        self.out_hwc[2].saturating_mul(kh).saturating_mul(kw).saturating_mul(self.in_hwc[2] / self.groups.max(1))
    }

    /// Multiply-accumulates per run (saturating).
    pub fn macs(&self) -> usize {
        self.out_hwc[0].saturating_mul(self.out_hwc[1]).saturating_mul(self.weight_len())
    }

    /// Runs the convolution; `requant[c]` maps channel `c`'s accumulator to the output scale.
    pub fn run(
        &self,
        input: &[i8],
        weights: &[i8],
        bias: &[i32],
        requant: &[Requant],
        out: &mut [i8],
    ) -> Result<(), KernelError> {
        self.check_buffers(input, weights, bias, requant, out)?;
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::has_avx2() {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.compute_avx2(input, weights, bias, requant, out) };
            return Ok(());
        }
        self.compute(input, weights, bias, requant, out);
        Ok(())
    }

    /// Runs a one-group convolution whose weights are stored `[kh][kw][in][out]` (the blob's layout 2,
    /// for patches of at most [`MAX_PATCH`] values): each output pixel's patch is gathered and then,
    /// as in [`Pointwise`], every patch value updates all output channels in one pass. The same
    /// integers as [`Conv2d::run`] with the weights `[out][kh][kw][in]`.
    pub fn run_in_major(
        &self,
        input: &[i8],
        weights: &[i8],
        bias: &[i32],
        requant: &[Requant],
        out: &mut [i8],
    ) -> Result<(), KernelError> {
        check(self.groups == 1, "groups")?;
        self.check_buffers(input, weights, bias, requant, out)?;
        check(self.patch_len() <= MAX_PATCH, "patch length")?;
        #[cfg(target_arch = "x86_64")]
        if let Some(gemm) = gemm_x86::Gemm::detect() {
            // SAFETY: the CPU supports AVX2 (a `Gemm` exists only where it does).
            unsafe { self.in_major_avx2(gemm, input, weights, bias, requant, out) };
            return Ok(());
        }
        self.in_major(input, weights, bias, requant, out);
        Ok(())
    }

    /// Values in one output pixel's input window, `kh · kw · in_c / groups`.
    pub fn patch_len(&self) -> usize {
        let [kh, kw] = self.kernel_hw;
        kh.saturating_mul(kw).saturating_mul(self.in_hwc[2] / self.groups.max(1))
    }

    /// Every shape and buffer length `run` and `run_in_major` rely on.
    fn check_buffers(
        &self,
        input: &[i8],
        weights: &[i8],
        bias: &[i32],
        requant: &[Requant],
        out: &[i8],
    ) -> Result<(), KernelError> {
        let [ih, iw, ic] = self.in_hwc;
        let [oh, ow, oc] = self.out_hwc;
        let [kh, kw] = self.kernel_hw;
        let [sh, sw] = self.stride_hw;
        let g = self.groups;
        check(ic >= 1 && oc >= 1, "channels")?;
        check(g >= 1 && ic % g == 0 && oc % g == 0, "groups")?;
        let small = |v: usize| (1..=65_535).contains(&v);
        check(small(kh) && small(kw) && small(sh) && small(sw), "kernel or stride")?;
        check(self.pad_tl.iter().all(|&p| p <= 65_535), "padding")?;
        check(zero_point_ok(self.input_zp) && zero_point_ok(self.output_zp), "zero point")?;
        check(product(&[ih, iw, ic]) == Some(input.len()), "input")?;
        check(product(&[oh, ow, oc]) == Some(out.len()), "output")?;
        check(product(&[oc, kh, kw, ic / g]) == Some(weights.len()), "weights")?;
        check(bias.len() == oc && requant.len() == oc, "bias or requant")?;
        check(oc <= MAX_OUT_CHANNELS, "output channels")?;
        if g == ic && g == oc {
            check(kh * kw <= MAX_DEPTHWISE_TAPS, "depthwise kernel size")?;
        }
        Ok(())
    }

    /// [`Conv2d::compute`] compiled for AVX2, with the depthwise kernel of [`depthwise_avx512`] (or,
    /// without AVX-512, [`depthwise_avx2`]) for channel counts that are multiples of 8.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn compute_avx2(&self, input: &[i8], weights: &[i8], bias: &[i32], requant: &[Requant], out: &mut [i8]) {
        let [_, _, c] = self.in_hwc;
        if self.groups == c && self.out_hwc[2] == c && c % requant_avx2::LANES == 0 {
            if crate::cpu::has_avx512_vnni() {
                // SAFETY: the CPU supports AVX-512 F, BW and VL (and VNNI), checked just above.
                unsafe { depthwise_avx512::depthwise(self, input, weights, bias, requant, out) };
            } else {
                depthwise_avx2::depthwise(self, input, weights, bias, requant, out);
            }
            return;
        }
        self.compute(input, weights, bias, requant, out);
    }

    /// [`Conv2d::run_in_major`] on checked buffers, portable: a patch at a time.
    fn in_major(&self, input: &[i8], weights: &[i8], bias: &[i32], requant: &[Requant], out: &mut [i8]) {
        let oc = self.out_hwc[2];
        let k = self.patch_len();
        let mut folded = [0i32; MAX_OUT_CHANNELS];
        let folded = &mut folded[..oc];
        in_major::fold_zero_point(bias, weights, self.input_zp, folded);
        let mut acc = [0i32; MAX_OUT_CHANNELS];
        let acc = &mut acc[..oc];
        let mut patch = [0i8; MAX_PATCH];
        let patch = &mut patch[..k];
        for (pixel, dst) in out.chunks_exact_mut(oc).enumerate() {
            self.gather_patch(input, pixel, patch);
            in_major::accumulate(patch, weights, folded, acc);
            for ((d, &a), &rq) in dst.iter_mut().zip(acc.iter()).zip(requant) {
                *d = to_i8(rq, a, self.output_zp, self.act_min, self.act_max);
            }
        }
    }

    /// [`Conv2d::run_in_major`] on checked buffers with the register-blocked kernel `gemm`, on the
    /// patches of [`gemm_x86::Gemm::pixels`] output pixels at a time.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn in_major_avx2(
        &self,
        gemm: gemm_x86::Gemm,
        input: &[i8],
        weights: &[i8],
        bias: &[i32],
        requant: &[Requant],
        out: &mut [i8],
    ) {
        let k = self.patch_len();
        let oc = self.out_hwc[2];
        let mut staged = [MaybeUninit::uninit(); MAX_OUT_CHANNELS / requant_avx2::LANES];
        let q = gemm_avx2::Output::new(requant, &mut staged, self.output_zp, self.act_min, self.act_max);
        let mut patches = [0i8; gemm_vnni::PIXELS * MAX_PATCH];
        let mut pixel = 0;
        for dst in out.chunks_mut(gemm.pixels() * oc) {
            let patches = &mut patches[..dst.len() / oc * k];
            for patch in patches.chunks_exact_mut(k) {
                self.gather_patch(input, pixel, patch);
                pixel += 1;
            }
            gemm.pixels_of(patches, self.input_zp, weights, bias, q, dst);
        }
    }

    /// Writes output pixel `pixel`'s input window into `patch` (`patch_len()` values, `[kh][kw][in]`),
    /// the padding taps as the input zero point (real 0). One group.
    #[inline(always)]
    fn gather_patch(&self, input: &[i8], pixel: usize, patch: &mut [i8]) {
        let [ih, iw, ic] = self.in_hwc;
        let ow = self.out_hwc[1];
        let [kh, kw] = self.kernel_hw;
        let [sh, sw] = self.stride_hw;
        let [pt, pl] = self.pad_tl;
        let (y0, x0) = (pixel / ow.max(1) * sh, pixel % ow.max(1) * sw);
        let (ky_lo, ky_hi) = (pt.saturating_sub(y0), kh.min((ih + pt).saturating_sub(y0)));
        let (kx_lo, kx_hi) = (pl.saturating_sub(x0), kw.min((iw + pl).saturating_sub(x0)));
        if !(ky_lo == 0 && ky_hi == kh && kx_lo == 0 && kx_hi == kw) {
            // `input_zp` is an int8 zero point (checked by `check_buffers`).
            patch.fill(self.input_zp as i8);
        }
        // A window wholly in the padding (possible with pads wider than the kernel) has no run.
        let n = kx_hi.saturating_sub(kx_lo) * ic;
        for ky in (ky_lo..ky_hi).filter(|_| n > 0) {
            let src = &input[((y0 + ky - pt) * iw + x0 + kx_lo - pl) * ic..][..n];
            copy_run(&mut patch[(ky * kw + kx_lo) * ic..][..n], src);
        }
    }

    /// The convolution on checked buffers (the same integers whatever the instruction set).
    #[inline(always)]
    fn compute(&self, input: &[i8], weights: &[i8], bias: &[i32], requant: &[Requant], out: &mut [i8]) {
        let [ih, iw, ic] = self.in_hwc;
        let [oh, ow, oc] = self.out_hwc;
        let [kh, kw] = self.kernel_hw;
        let [sh, sw] = self.stride_hw;
        let g = self.groups;
        let (icg, ocg) = (ic / g, oc / g);
        let row_len = kh * kw * icg;
        if g == ic && g == oc {
            self.run_depthwise(input, weights, bias, requant, out);
            return;
        }
        // acc = bias + Σ (x − zp)·w = bias − zp·Σw + Σ x·w (exact in wrapping i32): with the zero
        // point folded into the bias, the inner loops are plain int8 dot products. Padding taps are
        // skipped, so a border output subtracts zp·Σw over its valid taps only.
        let zp = self.input_zp;
        let mut folded = [0i32; MAX_OUT_CHANNELS];
        for (o, f) in folded.iter_mut().enumerate().take(oc) {
            *f = bias[o].wrapping_sub(zp.wrapping_mul(sum_i8(&weights[o * row_len..][..row_len])));
        }
        if g == 1 && row_len <= MAX_PATCH {
            self.run_by_patches(input, weights, &folded[..oc], requant, out);
            return;
        }
        let [pt, pl] = self.pad_tl;
        for oy in 0..oh {
            let y0 = oy * sh;
            let (ky_lo, ky_hi) = (pt.saturating_sub(y0), kh.min((ih + pt).saturating_sub(y0)));
            for ox in 0..ow {
                let x0 = ox * sw;
                let (kx_lo, kx_hi) = (pl.saturating_sub(x0), kw.min((iw + pl).saturating_sub(x0)));
                let full = ky_lo == 0 && ky_hi == kh && kx_lo == 0 && kx_hi == kw;
                let dst = &mut out[(oy * ow + ox) * oc..][..oc];
                for (o, d) in dst.iter_mut().enumerate() {
                    let group = o / ocg;
                    let wrow = &weights[o * row_len..][..row_len];
                    let (mut acc, mut valid_w) = (folded[o], 0i32);
                    for ky in ky_lo..ky_hi {
                        let y = y0 + ky - pt;
                        if g == 1 {
                            // The valid taps of a row and their channels are one contiguous run.
                            let n = kx_hi.saturating_sub(kx_lo) * ic;
                            if n == 0 {
                                continue;
                            }
                            let src = &input[(y * iw + x0 + kx_lo - pl) * ic..][..n];
                            let w = &wrow[(ky * kw + kx_lo) * icg..][..n];
                            acc = acc.wrapping_add(dot_i8(src, w));
                            if !full {
                                valid_w = valid_w.wrapping_add(sum_i8(w));
                            }
                        } else {
                            for kx in kx_lo..kx_hi {
                                let src = &input[(y * iw + x0 + kx - pl) * ic + group * icg..][..icg];
                                let w = &wrow[(ky * kw + kx) * icg..][..icg];
                                acc = acc.wrapping_add(dot_i8(src, w));
                                if !full {
                                    valid_w = valid_w.wrapping_add(sum_i8(w));
                                }
                            }
                        }
                    }
                    if !full {
                        // folded subtracted zp·Σw over every tap; add back the padding taps' share.
                        let all_w = sum_i8(wrow);
                        acc = acc.wrapping_add(zp.wrapping_mul(all_w.wrapping_sub(valid_w)));
                    }
                    *d = to_i8(requant[o], acc, self.output_zp, self.act_min, self.act_max);
                }
            }
        }
    }

    /// One group: each output pixel's input patch gathered into one contiguous run on the stack, the
    /// padding taps filled with the input zero point (real 0, so `folded`, the bias less zp·Σw over
    /// every tap, stays exact), then one dot product of the whole patch per output channel.
    #[inline(always)]
    fn run_by_patches(&self, input: &[i8], weights: &[i8], folded: &[i32], requant: &[Requant], out: &mut [i8]) {
        let oc = self.out_hwc[2];
        let row_len = self.patch_len();
        let mut patch = [0i8; MAX_PATCH];
        let patch = &mut patch[..row_len];
        for (pixel, dst) in out.chunks_exact_mut(oc).enumerate() {
            self.gather_patch(input, pixel, patch);
            for (o, (d, &f)) in dst.iter_mut().zip(folded).enumerate() {
                let acc = f.wrapping_add(dot_i8(patch, &weights[o * row_len..][..row_len]));
                *d = to_i8(requant[o], acc, self.output_zp, self.act_min, self.act_max);
            }
        }
    }

    /// Depthwise (`groups == in_c == out_c`): channels in blocks of [`DEPTHWISE_BLOCK`], the block's
    /// weights transposed to `[tap][channel]` on the stack so every tap is one vectorisable pass.
    #[inline(always)]
    fn run_depthwise(&self, input: &[i8], weights: &[i8], bias: &[i32], requant: &[Requant], out: &mut [i8]) {
        let [ih, iw, c] = self.in_hwc;
        let [oh, ow, _] = self.out_hwc;
        let [kh, kw] = self.kernel_hw;
        let [sh, sw] = self.stride_hw;
        let [pt, pl] = self.pad_tl;
        let kk = kh * kw;
        let zp = self.input_zp;
        let mut wt = [0i32; DEPTHWISE_BLOCK * MAX_DEPTHWISE_TAPS];
        let mut acc = [0i32; DEPTHWISE_BLOCK];
        let mut c0 = 0;
        while c0 < c {
            let n = DEPTHWISE_BLOCK.min(c - c0);
            let taps = kk.min(MAX_DEPTHWISE_TAPS);
            for t in 0..taps {
                for j in 0..n {
                    wt[t * DEPTHWISE_BLOCK + j] = i32::from(weights[(c0 + j) * kk + t]);
                }
            }
            for oy in 0..oh {
                let y0 = oy * sh;
                let (ky_lo, ky_hi) = (pt.saturating_sub(y0), kh.min((ih + pt).saturating_sub(y0)));
                for ox in 0..ow {
                    let x0 = ox * sw;
                    let (kx_lo, kx_hi) = (pl.saturating_sub(x0), kw.min((iw + pl).saturating_sub(x0)));
                    let acc = &mut acc[..n];
                    acc.copy_from_slice(&bias[c0..c0 + n]);
                    for ky in ky_lo..ky_hi {
                        for kx in kx_lo..kx_hi {
                            let t = ky * kw + kx;
                            let src = &input[((y0 + ky - pt) * iw + x0 + kx - pl) * c + c0..][..n];
                            let w = &wt[t * DEPTHWISE_BLOCK..][..n];
                            for ((a, &x), &w) in acc.iter_mut().zip(src).zip(w) {
                                *a = a.wrapping_add((i32::from(x) - zp) * w);
                            }
                        }
                    }
                    let dst = &mut out[(oy * ow + ox) * c + c0..][..n];
                    for (j, (d, &a)) in dst.iter_mut().zip(acc.iter()).enumerate() {
                        *d = to_i8(requant[c0 + j], a, self.output_zp, self.act_min, self.act_max);
                    }
                }
            }
            c0 += n;
        }
    }
}

/// Most output channels a convolution may have (its folded biases are staged on the stack).
pub const MAX_OUT_CHANNELS: usize = 2048;
/// Longest input patch (`kh · kw · in_c`) the one-group kernels gather on the stack; longer ones take
/// the row-by-row path (and cannot use the `[kh][kw][in][out]` weights of [`Conv2d::run_in_major`]).
pub const MAX_PATCH: usize = 4096;
/// Channels per block of the depthwise kernel.
const DEPTHWISE_BLOCK: usize = 64;
/// Most taps (`kh · kw`) of a depthwise kernel.
pub const MAX_DEPTHWISE_TAPS: usize = 49;

/// `dst.copy_from_slice(src)` (equal lengths), with runs of 8 to 16 values (a stem's 3 taps of a
/// few channels) as two overlapping 8-byte moves instead of a `memcpy` call.
#[inline(always)]
fn copy_run(dst: &mut [i8], src: &[i8]) {
    let n = src.len().min(dst.len());
    if (8..=16).contains(&n) {
        dst[..8].copy_from_slice(&src[..8]);
        dst[n - 8..n].copy_from_slice(&src[n - 8..n]);
    } else {
        dst[..n].copy_from_slice(&src[..n]);
    }
}

/// `Σ a·b` over int8 values, wrapping (an int32 accumulator, as the kernels').
#[inline]
fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
    a.iter().zip(b).fold(0i32, |s, (&x, &y)| s.wrapping_add(i32::from(x) * i32::from(y)))
}

/// `Σ a` over int8 values.
#[inline]
fn sum_i8(a: &[i8]) -> i32 {
    a.iter().fold(0i32, |s, &x| s.wrapping_add(i32::from(x)))
}

/// A pointwise (1×1, stride 1, no padding, one group) convolution with weights stored `[in][out]`, so
/// that each input value updates every output channel in one contiguous pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pointwise {
    /// Pixels (`h · w`).
    pub pixels: usize,
    /// Input channels.
    pub in_c: usize,
    /// Output channels.
    pub out_c: usize,
    /// Input zero point.
    pub input_zp: i32,
    /// Output zero point.
    pub output_zp: i32,
    /// Output clamp low (fused activation).
    pub act_min: i8,
    /// Output clamp high.
    pub act_max: i8,
}

impl Pointwise {
    /// Runs the convolution on HWC `input`; `weights` are `[in][out]`, `requant[c]` maps channel `c`'s
    /// accumulator to the output scale. Same integers as [`Conv2d`] with the `[out][in]` weights.
    pub fn run(
        &self,
        input: &[i8],
        weights: &[i8],
        bias: &[i32],
        requant: &[Requant],
        out: &mut [i8],
    ) -> Result<(), KernelError> {
        let (ic, oc) = (self.in_c, self.out_c);
        check(ic >= 1 && oc >= 1, "channels")?;
        check(zero_point_ok(self.input_zp) && zero_point_ok(self.output_zp), "zero point")?;
        check(product(&[self.pixels, ic]) == Some(input.len()), "input")?;
        check(product(&[self.pixels, oc]) == Some(out.len()), "output")?;
        check(product(&[ic, oc]) == Some(weights.len()), "weights")?;
        check(bias.len() == oc && requant.len() == oc && oc <= MAX_OUT_CHANNELS, "bias or requant")?;
        #[cfg(target_arch = "x86_64")]
        if let Some(gemm) = gemm_x86::Gemm::detect() {
            // SAFETY: the CPU supports AVX2 (a `Gemm` exists only where it does).
            unsafe { self.compute_avx2(gemm, input, weights, bias, requant, out) };
            return Ok(());
        }
        self.compute(input, weights, bias, requant, out);
        Ok(())
    }

    /// The register-blocked kernel `gemm` on blocks of pixels; the portable loops for layers wider
    /// than it stages.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn compute_avx2(
        &self,
        gemm: gemm_x86::Gemm,
        input: &[i8],
        weights: &[i8],
        bias: &[i32],
        requant: &[Requant],
        out: &mut [i8],
    ) {
        let (ic, oc) = (self.in_c, self.out_c);
        if ic > MAX_PATCH {
            self.compute(input, weights, bias, requant, out);
            return;
        }
        let mut staged = [MaybeUninit::uninit(); MAX_OUT_CHANNELS / requant_avx2::LANES];
        let q = gemm_avx2::Output::new(requant, &mut staged, self.output_zp, self.act_min, self.act_max);
        let pixels = gemm.pixels();
        for (x, dst) in input.chunks(pixels * ic).zip(out.chunks_mut(pixels * oc)) {
            gemm.pixels_of(x, self.input_zp, weights, bias, q, dst);
        }
    }

    /// The convolution on checked buffers, portable (the same integers as the AVX2 kernel).
    fn compute(&self, input: &[i8], weights: &[i8], bias: &[i32], requant: &[Requant], out: &mut [i8]) {
        let (ic, oc) = (self.in_c, self.out_c);
        let mut folded = [0i32; MAX_OUT_CHANNELS];
        let folded = &mut folded[..oc];
        in_major::fold_zero_point(bias, weights, self.input_zp, folded);
        let mut acc = [0i32; MAX_OUT_CHANNELS];
        let acc = &mut acc[..oc];
        for (x, dst) in input.chunks_exact(ic).zip(out.chunks_exact_mut(oc)) {
            in_major::accumulate(x, weights, folded, acc);
            for ((d, &a), &rq) in dst.iter_mut().zip(acc.iter()).zip(requant) {
                *d = to_i8(rq, a, self.output_zp, self.act_min, self.act_max);
            }
        }
    }
}

/// Fully connected layer `out = W · (x − zp) + b`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FullyConnected {
    /// Input length.
    pub in_len: usize,
    /// Output length.
    pub out_len: usize,
    /// Input zero point.
    pub input_zp: i32,
    /// Output zero point.
    pub output_zp: i32,
    /// Output clamp low.
    pub act_min: i8,
    /// Output clamp high.
    pub act_max: i8,
}

impl FullyConnected {
    /// Runs the layer; `requant[j]` maps output `j`'s accumulator to the output scale.
    pub fn run(
        &self,
        input: &[i8],
        weights: &[i8],
        bias: &[i32],
        requant: &[Requant],
        out: &mut [i8],
    ) -> Result<(), KernelError> {
        check(input.len() == self.in_len, "input")?;
        check(out.len() == self.out_len, "output")?;
        check(zero_point_ok(self.input_zp) && zero_point_ok(self.output_zp), "zero point")?;
        check(product(&[self.in_len, self.out_len]) == Some(weights.len()), "weights")?;
        check(bias.len() == self.out_len && requant.len() == self.out_len, "bias or requant")?;
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::has_avx2() {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.compute_avx2(input, weights, bias, requant, out) };
            return Ok(());
        }
        self.compute(input, weights, bias, requant, out);
        Ok(())
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn compute_avx2(&self, input: &[i8], weights: &[i8], bias: &[i32], requant: &[Requant], out: &mut [i8]) {
        self.compute(input, weights, bias, requant, out);
    }

    /// The layer on checked buffers (the same integers whatever the instruction set).
    #[inline(always)]
    fn compute(&self, input: &[i8], weights: &[i8], bias: &[i32], requant: &[Requant], out: &mut [i8]) {
        for (j, o) in out.iter_mut().enumerate() {
            let row = &weights[j * self.in_len..][..self.in_len];
            // Σ (x − zp)·w = Σ x·w − zp·Σw, exact in wrapping i32.
            let acc = bias[j].wrapping_add(dot_i8(input, row)).wrapping_sub(self.input_zp.wrapping_mul(sum_i8(row)));
            *o = to_i8(requant[j], acc, self.output_zp, self.act_min, self.act_max);
        }
    }
}

/// Quantisation of one operand of an element-wise kernel: its zero point and its multiplier into the
/// output scale.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Operand {
    /// Zero point of the operand.
    pub zero_point: i32,
    /// `s_operand / s_out`, pre-scaled by 2^-[`ADD_LEFT_SHIFT`] for [`add`].
    pub requant: Requant,
}

/// Left shift applied to `(x − zp)` before rescaling in [`add`] and [`concat_channels`], so that the
/// rescaled terms keep 20 fractional bits (as TFLite's add).
pub const ADD_LEFT_SHIFT: u32 = 20;

/// Element-wise `out = a + b` in real terms; each operand's `requant` is `s_x / s_out / 2^20`.
pub fn add(a: &[i8], qa: Operand, b: &[i8], qb: Operand, output_zp: i32, out: &mut [i8]) -> Result<(), KernelError> {
    check(a.len() == out.len() && b.len() == out.len(), "operand length")?;
    check(zero_point_ok(qa.zero_point) && zero_point_ok(qb.zero_point) && zero_point_ok(output_zp), "zero point")?;
    #[cfg(target_arch = "x86_64")]
    let done = if crate::cpu::has_avx2() {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { elementwise_avx2::add(a, qa, b, qb, output_zp, out) }
    } else {
        0
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    add_portable(&a[done..], qa, &b[done..], qb, output_zp, &mut out[done..]);
    Ok(())
}

/// [`add`] on checked buffers, portable (the same integers as the AVX2 kernel).
fn add_portable(a: &[i8], qa: Operand, b: &[i8], qb: Operand, output_zp: i32, out: &mut [i8]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        let ta = qa.requant.apply((i32::from(x) - qa.zero_point) << ADD_LEFT_SHIFT);
        let tb = qb.requant.apply((i32::from(y) - qb.zero_point) << ADD_LEFT_SHIFT);
        *o = (ta.saturating_add(tb).saturating_add(output_zp)).clamp(-128, 127) as i8;
    }
}

/// Element-wise `out = a · b` in real terms; `requant` is `s_a · s_b / s_out`. `b` may also be one
/// value per channel of an HWC `a` (`a.len()` a multiple of `b.len()`): every pixel is scaled by it.
pub fn mul(
    a: &[i8],
    a_zp: i32,
    b: &[i8],
    b_zp: i32,
    requant: Requant,
    output_zp: i32,
    out: &mut [i8],
) -> Result<(), KernelError> {
    check(a.len() == out.len() && !b.is_empty() && a.len().is_multiple_of(b.len()), "operand length")?;
    check(zero_point_ok(a_zp) && zero_point_ok(b_zp) && zero_point_ok(output_zp), "zero point")?;
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx2() {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { elementwise_avx2::mul(a, a_zp, b, b_zp, requant, output_zp, out) };
        return Ok(());
    }
    mul_portable(a, a_zp, b, b_zp, requant, output_zp, out);
    Ok(())
}

/// [`mul`] on checked buffers, portable (the same integers as the AVX2 kernel).
fn mul_portable(a: &[i8], a_zp: i32, b: &[i8], b_zp: i32, requant: Requant, output_zp: i32, out: &mut [i8]) {
    for (x, o) in a.chunks_exact(b.len()).zip(out.chunks_exact_mut(b.len())) {
        for ((o, &x), &y) in o.iter_mut().zip(x).zip(b) {
            let acc = (i32::from(x) - a_zp) * (i32::from(y) - b_zp);
            *o = to_i8(requant, acc, output_zp, -128, 127);
        }
    }
}

/// Concatenates HWC tensors of `pixels` positions along channels: `inputs[k] = (data, channels,
/// operand)`, each rescaled into the output scale (`operand.requant` = `s_k / s_out / 2^20`).
pub fn concat_channels(
    inputs: &[(&[i8], usize, Operand)],
    pixels: usize,
    output_zp: i32,
    out: &mut [i8],
) -> Result<(), KernelError> {
    let total = inputs.iter().try_fold(0usize, |a, (_, c, _)| a.checked_add(*c));
    check(total.and_then(|t| t.checked_mul(pixels)) == Some(out.len()), "output")?;
    let total = total.unwrap_or(0);
    check(zero_point_ok(output_zp), "zero point")?;
    for (data, c, q) in inputs {
        check(product(&[pixels, *c]) == Some(data.len()), "input")?;
        check(zero_point_ok(q.zero_point), "zero point")?;
    }
    let mut offset = 0;
    for &(data, c, q) in inputs {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports AVX2, checked first.
        if crate::cpu::has_avx2() && unsafe { elementwise_avx2::concat_part(data, c, q, total, offset, output_zp, out) }
        {
            offset += c;
            continue;
        }
        concat_part_portable(data, c, q, total, offset, output_zp, out);
        offset += c;
    }
    Ok(())
}

/// One input of [`concat_channels`] on checked buffers, portable: `data` (`c` channels a pixel)
/// rescaled into channels `offset..offset + c` of `total` (the same integers as the AVX2 kernel).
fn concat_part_portable(
    data: &[i8],
    c: usize,
    q: Operand,
    total: usize,
    offset: usize,
    output_zp: i32,
    out: &mut [i8],
) {
    if c == 0 || offset + c > total {
        return;
    }
    for (src, px) in data.chunks_exact(c).zip(out.chunks_exact_mut(total)) {
        for (o, &x) in px[offset..offset + c].iter_mut().zip(src) {
            let t = q.requant.apply((i32::from(x) - q.zero_point) << ADD_LEFT_SHIFT);
            *o = t.saturating_add(output_zp).clamp(-128, 127) as i8;
        }
    }
}

/// Global average pool of an HWC tensor to `c` values; `requant` is `s_in / (s_out · h · w)`.
pub fn global_avg_pool(
    input: &[i8],
    hwc: [usize; 3],
    input_zp: i32,
    requant: Requant,
    output_zp: i32,
    out: &mut [i8],
) -> Result<(), KernelError> {
    let [h, w, c] = hwc;
    check(product(&[h, w, c]) == Some(input.len()) && h * w > 0, "input")?;
    check(out.len() == c, "output")?;
    check(zero_point_ok(input_zp) && zero_point_ok(output_zp), "zero point")?;
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx2() {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { global_avg_pool_avx2(input, c, input_zp, requant, output_zp, out) };
        return Ok(());
    }
    global_avg_pool_sums(input, c, input_zp, requant, output_zp, out);
    Ok(())
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn global_avg_pool_avx2(input: &[i8], c: usize, input_zp: i32, requant: Requant, output_zp: i32, out: &mut [i8]) {
    global_avg_pool_sums(input, c, input_zp, requant, output_zp, out);
}

/// [`global_avg_pool`] on checked buffers: per block of channels, the pixels' values summed in one
/// contiguous pass each, less `zp` per pixel (the same wrapping int32 sum in any order).
#[inline(always)]
fn global_avg_pool_sums(input: &[i8], c: usize, input_zp: i32, requant: Requant, output_zp: i32, out: &mut [i8]) {
    const BLOCK: usize = 64;
    let pixels = input.len() / c.max(1);
    let zp_total = input_zp.wrapping_mul(pixels as i32);
    for (c0, o) in (0..c).step_by(BLOCK).zip(out.chunks_mut(BLOCK)) {
        let mut acc = [0i32; BLOCK];
        let acc = &mut acc[..o.len()];
        for p in 0..pixels {
            for (a, &x) in acc.iter_mut().zip(&input[p * c + c0..][..o.len()]) {
                *a = a.wrapping_add(i32::from(x));
            }
        }
        for (d, &a) in o.iter_mut().zip(acc.iter()) {
            *d = to_i8(requant, a.wrapping_sub(zp_total), output_zp, -128, 127);
        }
    }
}

/// `out[i] = lut[input[i] + 128]` (sigmoid, tanh, SiLU… tabulated at export).
pub fn apply_lut(lut: &[i8; 256], input: &[i8], out: &mut [i8]) -> Result<(), KernelError> {
    check(input.len() == out.len(), "operand length")?;
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx512_vbmi() {
        // SAFETY: the CPU supports AVX-512 F, BW and VBMI, checked just above.
        unsafe { lut_vbmi::apply(lut, input, out) };
        return Ok(());
    }
    apply_lut_portable(lut, input, out);
    Ok(())
}

/// [`apply_lut`] on checked buffers, portable (the same bytes as the VBMI kernel).
fn apply_lut_portable(lut: &[i8; 256], input: &[i8], out: &mut [i8]) {
    for (o, &x) in out.iter_mut().zip(input) {
        *o = lut[usize::from(x as u8 ^ 0x80)];
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec::Vec;

    /// Deterministic xorshift for test data.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn i8(&mut self) -> i8 {
            (self.next() >> 56) as i8
        }
        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * ((self.next() >> 11) as f64 / (1u64 << 53) as f64)
        }
    }

    fn quantise(real: f64, scale: f64, zp: i32) -> i8 {
        ((real / scale).round() as i32 + zp).clamp(-128, 127) as i8
    }

    /// Float reference of the conv on dequantised tensors; returns real outputs.
    #[allow(clippy::too_many_arguments)]
    fn conv_ref(p: &Conv2d, x: &[i8], s_in: f64, w: &[i8], s_w: &[f64], bias_real: &[f64]) -> Vec<f64> {
        let [ih, iw, ic] = p.in_hwc;
        let [oh, ow, oc] = p.out_hwc;
        let [kh, kw] = p.kernel_hw;
        let (icg, ocg) = (ic / p.groups, oc / p.groups);
        let mut out = std::vec![0.0; oh * ow * oc];
        for oy in 0..oh {
            for ox in 0..ow {
                for o in 0..oc {
                    let mut acc = bias_real[o];
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let y = (oy * p.stride_hw[0] + ky) as isize - p.pad_tl[0] as isize;
                            let xx = (ox * p.stride_hw[1] + kx) as isize - p.pad_tl[1] as isize;
                            if y < 0 || xx < 0 || y >= ih as isize || xx >= iw as isize {
                                continue;
                            }
                            for i in 0..icg {
                                let a = f64::from(
                                    i32::from(x[(y as usize * iw + xx as usize) * ic + (o / ocg) * icg + i])
                                        - p.input_zp,
                                ) * s_in;
                                let wt = f64::from(w[((o * kh + ky) * kw + kx) * icg + i]) * s_w[o];
                                acc += a * wt;
                            }
                        }
                    }
                    out[(oy * ow + ox) * oc + o] = acc;
                }
            }
        }
        out
    }

    fn check_conv(p: Conv2d, seed: u64) {
        let mut rng = Rng(seed);
        let s_in = 0.05;
        let x: Vec<i8> = (0..p.in_hwc.iter().product::<usize>()).map(|_| rng.i8()).collect();
        let w: Vec<i8> = (0..p.weight_len()).map(|_| rng.i8()).collect();
        let oc = p.out_hwc[2];
        let s_w: Vec<f64> = (0..oc).map(|_| rng.uniform(0.001, 0.01)).collect();
        let bias_real: Vec<f64> = (0..oc).map(|_| rng.uniform(-1.0, 1.0)).collect();
        let reference = conv_ref(&p, &x, s_in, &w, &s_w, &bias_real);
        let max = reference.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let s_out = max / 100.0;
        let bias: Vec<i32> = (0..oc).map(|c| (bias_real[c] / (s_in * s_w[c])).round() as i32).collect();
        let rq: Vec<Requant> = (0..oc).map(|c| Requant::from_real(s_in * s_w[c] / s_out).unwrap()).collect();
        let mut out = std::vec![0i8; reference.len()];
        let p = Conv2d { output_zp: 3, ..p };
        p.run(&x, &w, &bias, &rq, &mut out).unwrap();
        for (q, r) in out.iter().zip(&reference) {
            // One LSB: the final rounding plus the bias rounding (≤ 0.5 accumulator LSB).
            let expect = quantise(*r, s_out, 3);
            assert!((i32::from(*q) - i32::from(expect)).abs() <= 1, "{q} vs {expect} ({r})");
        }
    }

    fn conv(in_hwc: [usize; 3], out_c: usize, k: usize, stride: usize, pad: usize, groups: usize) -> Conv2d {
        let out = |n: usize| (n + 2 * pad - k) / stride + 1;
        Conv2d {
            in_hwc,
            out_hwc: [out(in_hwc[0]), out(in_hwc[1]), out_c],
            kernel_hw: [k, k],
            stride_hw: [stride, stride],
            pad_tl: [pad, pad],
            groups,
            input_zp: -5,
            output_zp: 0,
            act_min: -128,
            act_max: 127,
        }
    }

    /// The convolution written as directly as possible (every tap, padding as the zero point): the
    /// optimised kernel must give exactly its integers.
    fn conv_direct(p: &Conv2d, x: &[i8], w: &[i8], bias: &[i32], rq: &[Requant]) -> std::vec::Vec<i8> {
        let ([ih, iw, ic], [oh, ow, oc], [kh, kw]) = (p.in_hwc, p.out_hwc, p.kernel_hw);
        let (icg, ocg) = (ic / p.groups, oc / p.groups);
        let mut out = std::vec![0i8; oh * ow * oc];
        for oy in 0..oh {
            for ox in 0..ow {
                for o in 0..oc {
                    let mut acc = bias[o];
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let y = (oy * p.stride_hw[0] + ky) as isize - p.pad_tl[0] as isize;
                            let xx = (ox * p.stride_hw[1] + kx) as isize - p.pad_tl[1] as isize;
                            for i in 0..icg {
                                let a = if (0..ih as isize).contains(&y) && (0..iw as isize).contains(&xx) {
                                    i32::from(x[(y as usize * iw + xx as usize) * ic + (o / ocg) * icg + i])
                                } else {
                                    p.input_zp
                                };
                                acc = acc
                                    .wrapping_add((a - p.input_zp) * i32::from(w[((o * kh + ky) * kw + kx) * icg + i]));
                            }
                        }
                    }
                    out[(oy * ow + ox) * oc + o] = to_i8(rq[o], acc, p.output_zp, p.act_min, p.act_max);
                }
            }
        }
        out
    }

    #[test]
    fn conv2d_equals_the_direct_loop_exactly() {
        let mut rng = Rng(99);
        // (input, out_c, kernel, stride, pad, groups): borders, windows wholly in padding (pad ≥ k),
        // groups, depthwise with and without a multiplier, more channels than a depthwise block.
        let cases = [
            ([7, 9, 3], 8, 3, 1, 1, 1),
            ([8, 8, 4], 6, 3, 2, 1, 1),
            ([6, 5, 8], 8, 3, 1, 1, 8),
            ([6, 6, 8], 16, 3, 2, 1, 8),
            ([5, 5, 6], 9, 1, 1, 0, 3),
            ([4, 4, 16], 5, 1, 1, 0, 1),
            ([9, 7, 2], 4, 5, 2, 2, 2),
            ([3, 3, 4], 4, 1, 1, 2, 1),
            ([5, 4, 130], 130, 5, 2, 2, 130),
            ([2, 3, 5], 7, 3, 1, 3, 1),
        ];
        for (k, &(hwc, oc, kernel, stride, pad, groups)) in cases.iter().enumerate() {
            let p = Conv2d {
                input_zp: k as i32 * 7 - 30,
                output_zp: 2,
                act_min: -100,
                ..conv(hwc, oc, kernel, stride, pad, groups)
            };
            let x: std::vec::Vec<i8> = (0..hwc.iter().product::<usize>()).map(|_| rng.i8()).collect();
            let w: std::vec::Vec<i8> = (0..p.weight_len()).map(|_| rng.i8()).collect();
            let bias: std::vec::Vec<i32> = (0..oc).map(|_| rng.i8() as i32 * 300).collect();
            let rq: std::vec::Vec<Requant> =
                (0..oc).map(|_| Requant::from_real(rng.uniform(1e-4, 3e-3)).unwrap()).collect();
            let mut out = std::vec![0i8; p.out_hwc.iter().product()];
            p.run(&x, &w, &bias, &rq, &mut out).unwrap();
            assert_eq!(out, conv_direct(&p, &x, &w, &bias, &rq), "case {k}");
            assert!(out.iter().any(|&v| v != out[0]), "case {k} is degenerate");
        }
    }

    #[test]
    fn in_major_weights_give_the_same_integers_portable_and_avx2() {
        let mut rng = Rng(31);
        // One group: borders, strides, windows wholly in padding, odd channel counts, output
        // channels below, at and past a vector of 8, pixel counts not a multiple of 4, and an input
        // zero point at both ends of the int8 range (the staged `x − zp` spans [−255, 255]).
        let cases = [
            ([24, 32, 4], 8, 3, 2, 1, -128),
            ([6, 8, 32], 16, 3, 1, 1, 127),
            ([3, 4, 48], 24, 3, 1, 1, 5),
            ([7, 9, 3], 13, 3, 1, 1, -9),
            ([9, 7, 5], 3, 5, 2, 2, 0),
            ([2, 3, 5], 7, 3, 1, 3, 40),
            ([5, 5, 17], 40, 1, 1, 0, -60),
            // Pointwise products past one 64-byte vector of input channels, not a multiple of 4,
            // and the longest patch the kernels stage.
            ([3, 3, 130], 37, 1, 1, 0, 127),
            ([1, 11, 4095], 20, 1, 1, 0, -128),
            ([2, 5, 455], 17, 3, 1, 1, 3),
        ];
        for (k, &(hwc, oc, kernel, stride, pad, zp)) in cases.iter().enumerate() {
            let p = Conv2d { input_zp: zp, output_zp: -3, act_min: -110, ..conv(hwc, oc, kernel, stride, pad, 1) };
            let x: std::vec::Vec<i8> = (0..hwc.iter().product::<usize>()).map(|_| rng.i8()).collect();
            let w: std::vec::Vec<i8> = (0..p.weight_len()).map(|_| rng.i8()).collect();
            let n = p.patch_len();
            let w_io: std::vec::Vec<i8> = (0..n * oc).map(|j| w[(j % oc) * n + j / oc]).collect();
            let bias: std::vec::Vec<i32> = (0..oc).map(|_| rng.i8() as i32 * 300).collect();
            let rq: std::vec::Vec<Requant> =
                (0..oc).map(|_| Requant::from_real(rng.uniform(1e-4, 3e-3)).unwrap()).collect();
            let len = p.out_hwc.iter().product();
            let mut want = std::vec![0i8; len];
            p.run(&x, &w, &bias, &rq, &mut want).unwrap();
            assert!(want.iter().any(|&v| v != want[0]), "case {k} is degenerate");
            let mut got = std::vec![0i8; len];
            p.run_in_major(&x, &w_io, &bias, &rq, &mut got).unwrap();
            assert_eq!(got, want, "case {k}, dispatched");
            got.fill(0);
            p.in_major(&x, &w_io, &bias, &rq, &mut got);
            assert_eq!(got, want, "case {k}, portable");
            #[cfg(target_arch = "x86_64")]
            for (name, gemm) in [("AVX2", gemm_x86::Gemm::avx2()), ("fastest", gemm_x86::Gemm::detect())] {
                let Some(gemm) = gemm else { continue };
                got.fill(0);
                // SAFETY: the CPU supports AVX2 (a `Gemm` exists only where it does).
                unsafe { p.in_major_avx2(gemm, &x, &w_io, &bias, &rq, &mut got) };
                assert_eq!(got, want, "case {k}, {name} ({gemm:?})");
            }
            if kernel == 1 && stride == 1 && pad == 0 {
                let pw = Pointwise {
                    pixels: hwc[0] * hwc[1],
                    in_c: hwc[2],
                    out_c: oc,
                    input_zp: zp,
                    output_zp: -3,
                    act_min: -110,
                    act_max: 127,
                };
                got.fill(0);
                pw.compute(&x, &w_io, &bias, &rq, &mut got);
                assert_eq!(got, want, "case {k}, pointwise portable");
                #[cfg(target_arch = "x86_64")]
                for gemm in [gemm_x86::Gemm::avx2(), gemm_x86::Gemm::detect()].into_iter().flatten() {
                    got.fill(0);
                    // SAFETY: the CPU supports AVX2 (a `Gemm` exists only where it does).
                    unsafe { pw.compute_avx2(gemm, &x, &w_io, &bias, &rq, &mut got) };
                    assert_eq!(got, want, "case {k}, pointwise {gemm:?}");
                }
            }
        }
        let grouped = conv([4, 4, 4], 4, 3, 1, 1, 2);
        let err =
            grouped.run_in_major(&[0; 64], &[0; 72], &[0; 4], &[Requant { multiplier: 0, shift: 0 }; 4], &mut [0; 64]);
        assert_eq!(err, Err(KernelError { what: "groups" }));
    }

    #[test]
    fn mul_and_depthwise_give_the_same_integers_portable_and_avx2() {
        let mut rng = Rng(77);
        // Element-wise, per channel with and without a tail past 8, multipliers below and above 1.
        for (n, period, m) in [(37, 37, 0.004), (96, 12, 0.3), (64, 8, 2.5), (5, 5, 0.02)] {
            let a: std::vec::Vec<i8> = (0..n).map(|_| rng.i8()).collect();
            let b: std::vec::Vec<i8> = (0..period).map(|_| rng.i8()).collect();
            let rq = Requant::from_real(m).unwrap();
            let (mut want, mut got) = (std::vec![0i8; n], std::vec![0i8; n]);
            mul_portable(&a, -128, &b, 17, rq, -5, &mut want);
            mul(&a, -128, &b, 17, rq, -5, &mut got).unwrap();
            assert_eq!(got, want, "mul of {n} by {period}");
            assert!(want.iter().any(|&v| v != want[0]));
        }
        // Depthwise: the vector kernels take channel counts that are multiples of 8 (16 a block with
        // AVX-512, and a last 8); multipliers of ½ and above take the requantisation's 64-bit path.
        let cases = [
            ([24, 32, 8], 3, 1, 1, 2e-2),
            ([7, 9, 48], 3, 2, 1, 2e-2),
            ([3, 4, 16], 5, 1, 2, 2e-2),
            ([5, 6, 24], 3, 1, 1, 2e-2),
            ([4, 5, 40], 5, 2, 2, 3.0),
        ];
        for (hwc, kernel, stride, pad, m_max) in cases {
            let c = hwc[2];
            let p = Conv2d { input_zp: 9, output_zp: -7, act_min: -120, ..conv(hwc, c, kernel, stride, pad, c) };
            let x: std::vec::Vec<i8> = (0..hwc.iter().product::<usize>()).map(|_| rng.i8()).collect();
            let w: std::vec::Vec<i8> = (0..p.weight_len()).map(|_| rng.i8()).collect();
            let bias: std::vec::Vec<i32> = (0..c).map(|_| rng.i8() as i32 * 50).collect();
            let rq: std::vec::Vec<Requant> =
                (0..c).map(|_| Requant::from_real(rng.uniform(1e-3, m_max)).unwrap()).collect();
            let len = p.out_hwc.iter().product();
            let (mut want, mut got) = (std::vec![0i8; len], std::vec![0i8; len]);
            p.compute(&x, &w, &bias, &rq, &mut want);
            p.run(&x, &w, &bias, &rq, &mut got).unwrap();
            assert_eq!(got, want, "depthwise {hwc:?} k{kernel} s{stride} p{pad}");
            assert!(want.iter().any(|&v| v != want[0]));
            #[cfg(target_arch = "x86_64")]
            if crate::cpu::has_avx2() {
                got.fill(0);
                // SAFETY: the CPU supports AVX2, checked just above.
                unsafe { depthwise_avx2::depthwise(&p, &x, &w, &bias, &rq, &mut got) };
                assert_eq!(got, want, "depthwise {hwc:?} k{kernel} s{stride} p{pad}, AVX2");
            }
        }
    }

    #[test]
    fn add_and_concat_give_the_same_integers_portable_and_avx2() {
        let mut rng = Rng(5);
        let op = |m: f64, zp: i32| Operand {
            zero_point: zp,
            requant: Requant::from_real(m / f64::from(1u32 << ADD_LEFT_SHIFT)).unwrap(),
        };
        // Usual scales, one large enough to need the portable loop (its terms pass 2^29), lengths
        // with and without a tail past 8.
        for (n, ma, mb) in [(37, 0.6, 1.3), (64, 0.02, 0.9), (24, 3e6, 0.5), (5, 0.3, 0.3)] {
            let a: std::vec::Vec<i8> = (0..n).map(|_| rng.i8()).collect();
            let b: std::vec::Vec<i8> = (0..n).map(|_| rng.i8()).collect();
            let (qa, qb) = (op(ma, -20), op(mb, 7));
            let (mut want, mut got) = (std::vec![0i8; n], std::vec![0i8; n]);
            add_portable(&a, qa, &b, qb, 3, &mut want);
            add(&a, qa, &b, qb, 3, &mut got).unwrap();
            assert_eq!(got, want, "add of {n}, scales {ma}, {mb}");
            assert!(want.iter().any(|&v| v != want[0]));
        }
        for (pixels, ca, cb, ma) in [(12, 24, 24, 0.8), (7, 16, 5, 1.7), (3, 8, 8, 4e6)] {
            let a: std::vec::Vec<i8> = (0..pixels * ca).map(|_| rng.i8()).collect();
            let b: std::vec::Vec<i8> = (0..pixels * cb).map(|_| rng.i8()).collect();
            let (qa, qb) = (op(ma, 11), op(0.4, -128));
            let total = ca + cb;
            let mut want = std::vec![0i8; pixels * total];
            concat_part_portable(&a, ca, qa, total, 0, -9, &mut want);
            concat_part_portable(&b, cb, qb, total, ca, -9, &mut want);
            let mut got = std::vec![0i8; pixels * total];
            concat_channels(&[(&a, ca, qa), (&b, cb, qb)], pixels, -9, &mut got).unwrap();
            assert_eq!(got, want, "concat of {ca} + {cb}");
            assert!(want.iter().any(|&v| v != want[0]));
        }
    }

    #[test]
    fn global_avg_pool_equals_the_per_channel_sum() {
        let mut rng = Rng(13);
        // Channel counts below, at and past the kernel's block of 64.
        for (hwc, zp) in [([12, 16, 48], -128), ([3, 4, 192], 7), ([5, 3, 70], 127), ([1, 1, 3], 0)] {
            let [h, w, c] = hwc;
            let x: std::vec::Vec<i8> = (0..h * w * c).map(|_| rng.i8()).collect();
            let rq = Requant::from_real(0.9 / (h * w) as f64).unwrap();
            let want: std::vec::Vec<i8> = (0..c)
                .map(|ch| {
                    let acc = (0..h * w).fold(0i32, |acc, p| acc.wrapping_add(i32::from(x[p * c + ch]) - zp));
                    to_i8(rq, acc, 5, -128, 127)
                })
                .collect();
            let mut got = std::vec![0i8; c];
            global_avg_pool(&x, hwc, zp, rq, 5, &mut got).unwrap();
            assert_eq!(got, want, "{hwc:?}");
            got.fill(0);
            global_avg_pool_sums(&x, c, zp, rq, 5, &mut got);
            assert_eq!(got, want, "{hwc:?}, portable");
        }
    }

    #[test]
    fn pointwise_with_transposed_weights_equals_the_conv() {
        let mut rng = Rng(7);
        // Multipliers of ½ and above take the requantisation's 64-bit path.
        let cases = [
            ([3, 5, 8], 48, 1e-2),
            ([3, 2, 5], 37, 1e-2),
            ([2, 2, 130], 7, 1e-2),
            ([4, 1, 1], 3, 1e-2),
            ([3, 3, 20], 32, 3.0),
        ];
        for (hwc, oc, m_max) in cases {
            let p = Conv2d { input_zp: -17, output_zp: 4, act_min: -90, ..conv(hwc, oc, 1, 1, 0, 1) };
            let ic = hwc[2];
            let x: std::vec::Vec<i8> = (0..hwc.iter().product::<usize>()).map(|_| rng.i8()).collect();
            let w: std::vec::Vec<i8> = (0..oc * ic).map(|_| rng.i8()).collect();
            let w_io: std::vec::Vec<i8> = (0..ic * oc).map(|k| w[(k % oc) * ic + k / oc]).collect();
            let bias: std::vec::Vec<i32> = (0..oc).map(|_| rng.i8() as i32 * 100).collect();
            let rq: std::vec::Vec<Requant> =
                (0..oc).map(|_| Requant::from_real(rng.uniform(1e-3, m_max)).unwrap()).collect();
            let mut want = std::vec![0i8; hwc[0] * hwc[1] * oc];
            p.run(&x, &w, &bias, &rq, &mut want).unwrap();
            let pw = Pointwise {
                pixels: hwc[0] * hwc[1],
                in_c: ic,
                out_c: oc,
                input_zp: -17,
                output_zp: 4,
                act_min: -90,
                act_max: 127,
            };
            let mut got = std::vec![0i8; want.len()];
            pw.run(&x, &w_io, &bias, &rq, &mut got).unwrap();
            assert_eq!(got, want);
            assert_eq!(pw.run(&x[1..], &w_io, &bias, &rq, &mut got), Err(KernelError { what: "input" }));
        }
    }

    #[test]
    fn conv2d_matches_the_float_reference_within_one_lsb() {
        check_conv(conv([7, 9, 3], 8, 3, 1, 1, 1), 1); // plain 3×3, same padding
        check_conv(conv([8, 8, 4], 6, 3, 2, 1, 1), 2); // strided
        check_conv(conv([6, 5, 8], 8, 3, 1, 1, 8), 3); // depthwise
        check_conv(conv([6, 6, 8], 16, 3, 2, 1, 8), 4); // depthwise × 2 multiplier, strided
        check_conv(conv([5, 5, 6], 9, 1, 1, 0, 3), 5); // grouped pointwise
        check_conv(conv([4, 4, 16], 5, 1, 1, 0, 1), 6); // pointwise
        check_conv(conv([9, 7, 2], 4, 5, 2, 2, 2), 7); // 5×5 grouped, strided
    }

    #[test]
    fn fully_connected_matches_the_float_reference_and_fused_relu_clamps() {
        let mut rng = Rng(11);
        let (n_in, n_out) = (37, 9);
        let s_in = 0.02;
        let x: Vec<i8> = (0..n_in).map(|_| rng.i8()).collect();
        let w: Vec<i8> = (0..n_in * n_out).map(|_| rng.i8()).collect();
        let s_w: Vec<f64> = (0..n_out).map(|_| rng.uniform(0.001, 0.02)).collect();
        let reference: Vec<f64> = (0..n_out)
            .map(|j| {
                (0..n_in).map(|i| f64::from(i32::from(x[i]) - 7) * s_in * f64::from(w[j * n_in + i]) * s_w[j]).sum()
            })
            .collect();
        let s_out = reference.iter().fold(0.0f64, |m, v| m.max(v.abs())) / 120.0;
        let rq: Vec<Requant> = s_w.iter().map(|s| Requant::from_real(s_in * s / s_out).unwrap()).collect();
        let fc =
            FullyConnected { in_len: n_in, out_len: n_out, input_zp: 7, output_zp: -128, act_min: -128, act_max: 127 };
        let mut out = std::vec![0i8; n_out];
        // Zero point -128 with a ReLU clamp at the zero point: negatives become real 0.
        let relu = FullyConnected { output_zp: 0, act_min: 0, ..fc };
        relu.run(&x, &w, &std::vec![0; n_out], &rq, &mut out).unwrap();
        for (q, r) in out.iter().zip(&reference) {
            let expect = quantise(r.max(0.0), s_out, 0);
            assert!((i32::from(*q) - i32::from(expect)).abs() <= 1, "{q} vs {expect}");
        }
        assert_eq!(fc.run(&x[..5], &w, &[0; 9], &rq, &mut out), Err(KernelError { what: "input" }));
    }

    #[test]
    fn elementwise_pool_concat_and_lut() {
        let mut rng = Rng(5);
        let (sa, sb, so) = (0.03, 0.011, 0.04);
        let a: Vec<i8> = (0..64).map(|_| rng.i8()).collect();
        let b: Vec<i8> = (0..64).map(|_| rng.i8()).collect();
        let op = |s: f64, zp: i32| Operand {
            zero_point: zp,
            requant: Requant::from_real(s / so / f64::from(1u32 << ADD_LEFT_SHIFT)).unwrap(),
        };
        let mut out = [0i8; 64];
        add(&a, op(sa, 2), &b, op(sb, -3), 1, &mut out).unwrap();
        for i in 0..64 {
            let r = f64::from(i32::from(a[i]) - 2) * sa + f64::from(i32::from(b[i]) + 3) * sb;
            assert!((i32::from(out[i]) - i32::from(quantise(r, so, 1))).abs() <= 1);
        }
        let so_mul = 0.05;
        mul(&a, 2, &b, -3, Requant::from_real(sa * sb / so_mul).unwrap(), 0, &mut out).unwrap();
        for i in 0..64 {
            let r = f64::from(i32::from(a[i]) - 2) * sa * f64::from(i32::from(b[i]) + 3) * sb;
            assert!((i32::from(out[i]) - i32::from(quantise(r, so_mul, 0))).abs() <= 1);
        }
        // Per-channel: 16 pixels of 4 channels, each channel scaled by b[c].
        mul(&a, 2, &b[..4], -3, Requant::from_real(sa * sb / so_mul).unwrap(), 0, &mut out).unwrap();
        for i in 0..64 {
            let r = f64::from(i32::from(a[i]) - 2) * sa * f64::from(i32::from(b[i % 4]) + 3) * sb;
            assert!((i32::from(out[i]) - i32::from(quantise(r, so_mul, 0))).abs() <= 1);
        }
        assert_eq!(
            mul(&a, 0, &b[..5], 0, Requant::from_real(0.1).unwrap(), 0, &mut out),
            Err(KernelError { what: "operand length" })
        );
        // 4×4×4 average pool.
        let mut pooled = [0i8; 4];
        global_avg_pool(&a, [4, 4, 4], 2, Requant::from_real(sa / (so * 16.0)).unwrap(), 0, &mut pooled).unwrap();
        for (c, p) in pooled.iter().enumerate() {
            let mean = (0..16).map(|k| f64::from(i32::from(a[k * 4 + c]) - 2) * sa).sum::<f64>() / 16.0;
            assert!((i32::from(*p) - i32::from(quantise(mean, so, 0))).abs() <= 1);
        }
        // Concat 16 pixels of 1 and 3 channels.
        let mut cat = [0i8; 64];
        concat_channels(&[(&a[..16], 1, op(sa, 2)), (&b[..48], 3, op(sb, -3))], 16, 1, &mut cat).unwrap();
        for p in 0..16 {
            let r0 = f64::from(i32::from(a[p]) - 2) * sa;
            assert!((i32::from(cat[p * 4]) - i32::from(quantise(r0, so, 1))).abs() <= 1);
            let r1 = f64::from(i32::from(b[p * 3 + 2]) + 3) * sb;
            assert!((i32::from(cat[p * 4 + 3]) - i32::from(quantise(r1, so, 1))).abs() <= 1);
        }
        // A LUT that negates.
        let mut lut = [0i8; 256];
        for (i, v) in lut.iter_mut().enumerate() {
            *v = (-(i as i32 - 128)).clamp(-128, 127) as i8;
        }
        let mut d = [-128i8, -1, 0, 5, 127];
        let src = d;
        apply_lut(&lut, &src, &mut d).unwrap();
        assert_eq!(d, [127, 1, 0, -5, -127]);
    }

    #[test]
    fn lut_gives_the_same_bytes_portable_and_vectorised() {
        let mut rng = Rng(21);
        let lut: [i8; 256] = core::array::from_fn(|_| rng.i8());
        // Every input value, lengths below, at and past a 64-byte vector.
        for n in [0, 1, 63, 64, 65, 256, 1000] {
            let x: Vec<i8> = (0..n).map(|k| if k < 256 { (k as u8) as i8 } else { rng.i8() }).collect();
            let (mut want, mut got) = (std::vec![0i8; n], std::vec![0i8; n]);
            apply_lut_portable(&lut, &x, &mut want);
            apply_lut(&lut, &x, &mut got).unwrap();
            assert_eq!(got, want, "{n} bytes");
            assert!(want.iter().zip(&x).all(|(&o, &v)| o == lut[usize::from(v as u8 ^ 0x80)]));
        }
        let mut short = [0i8; 3];
        assert_eq!(apply_lut(&lut, &[0; 4], &mut short), Err(KernelError { what: "operand length" }));
    }

    #[test]
    fn shape_errors_instead_of_out_of_bounds() {
        let p = conv([4, 4, 3], 4, 3, 1, 1, 1);
        let x = [0i8; 48];
        let w = std::vec![0i8; p.weight_len()];
        let rq = [Requant::from_real(0.1).unwrap(); 4];
        let mut out = [0i8; 64];
        assert!(p.run(&x, &w, &[0; 4], &rq, &mut out).is_ok());
        assert_eq!(p.run(&x[..47], &w, &[0; 4], &rq, &mut out).unwrap_err().what, "input");
        assert_eq!(p.run(&x, &w[1..], &[0; 4], &rq, &mut out).unwrap_err().what, "weights");
        assert_eq!(p.run(&x, &w, &[0; 3], &rq, &mut out).unwrap_err().what, "bias or requant");
        assert_eq!(p.run(&x, &w, &[0; 4], &rq, &mut out[..63]).unwrap_err().what, "output");
        let bad = Conv2d { groups: 2, ..p };
        assert_eq!(bad.run(&x, &w, &[0; 4], &rq, &mut out).unwrap_err().what, "groups");
        let bad = Conv2d { stride_hw: [0, 1], ..p };
        assert_eq!(bad.run(&x, &w, &[0; 4], &rq, &mut out).unwrap_err().what, "kernel or stride");
        assert_eq!(p.macs(), 4 * 4 * 4 * 27);
        // Zero channels: an error, not an empty loop that slices by zero.
        let none = Conv2d { in_hwc: [4, 4, 0], ..p };
        assert_eq!(none.run(&[], &[], &[0; 4], &rq, &mut out).unwrap_err().what, "channels");
        assert_eq!(none.run_in_major(&[], &[], &[0; 4], &rq, &mut out).unwrap_err().what, "channels");
        let pw = Pointwise { pixels: 4, in_c: 0, out_c: 3, input_zp: 0, output_zp: 0, act_min: -128, act_max: 127 };
        assert_eq!(pw.run(&[], &[], &[0; 3], &rq[..3], &mut [0; 12]).unwrap_err().what, "channels");
    }
}
