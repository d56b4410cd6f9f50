//! Which register-blocked pointwise kernel an x86-64 CPU runs: [`gemm_vnni`] with AVX-512 VNNI,
//! else [`gemm_avx2`] with AVX2 (the same integers either way).

use super::gemm_avx2::{self, Output};
use super::gemm_vnni;

/// A pointwise kernel the CPU supports; only [`Gemm::detect`] makes one, so holding one proves the
/// instructions are there.
#[derive(Clone, Copy, Debug)]
pub(super) struct Gemm(Kind);

#[derive(Clone, Copy, Debug)]
enum Kind {
    Avx2,
    Vnni,
}

impl Gemm {
    /// The fastest kernel this CPU runs, or `None` without AVX2.
    pub(super) fn detect() -> Option<Self> {
        if crate::cpu::has_avx512_vnni() {
            Some(Self(Kind::Vnni))
        } else if crate::cpu::has_avx2() {
            Some(Self(Kind::Avx2))
        } else {
            None
        }
    }

    /// The AVX2 kernel where the CPU has AVX2 (to test it on a CPU that would take VNNI).
    #[cfg(test)]
    pub(super) fn avx2() -> Option<Self> {
        crate::cpu::has_avx2().then_some(Self(Kind::Avx2))
    }

    /// Pixels per full block.
    pub(super) fn pixels(self) -> usize {
        match self.0 {
            Kind::Avx2 => gemm_avx2::PIXELS,
            Kind::Vnni => gemm_vnni::PIXELS,
        }
    }

    /// Writes `out[p·oc + o]`, the requantised `bias[o] + Σ_i (x[p·ic + i] − zp) · w[i·oc + o]`, for
    /// the `rows = out.len() / oc` pixels of `x` (at most [`Gemm::pixels`]; `ic = x.len() / rows`);
    /// does nothing for shapes the kernels reject (see [`gemm_avx2::pointwise_pixels`]).
    pub(super) fn pixels_of(self, x: &[i8], zp: i32, w: &[i8], bias: &[i32], q: Output<'_>, out: &mut [i8]) {
        let oc = bias.len().max(1);
        let rows = out.len() / oc;
        let ic = x.len() / rows.max(1);
        match self.0 {
            // SAFETY (both arms): a `Gemm` of this kind exists only where `detect` found its
            // instructions.
            Kind::Avx2 if rows == gemm_avx2::PIXELS => unsafe {
                gemm_avx2::pointwise_pixels::<{ gemm_avx2::PIXELS }>(x, zp, w, bias, q, out)
            },
            Kind::Vnni if rows == gemm_vnni::PIXELS => unsafe {
                gemm_vnni::pointwise_pixels::<{ gemm_vnni::PIXELS }>(x, zp, w, bias, q, out)
            },
            Kind::Vnni if rows > 4 => {
                let (head, tail) = out.split_at_mut(4 * oc);
                let (x_head, x_tail) = x.split_at(4 * ic);
                self.pixels_of(x_head, zp, w, bias, q, head);
                self.pixels_of(x_tail, zp, w, bias, q, tail);
            }
            Kind::Vnni if rows == 4 => unsafe { gemm_vnni::pointwise_pixels::<4>(x, zp, w, bias, q, out) },
            _ => {
                for (x, d) in x.chunks_exact(ic.max(1)).zip(out.chunks_exact_mut(oc)) {
                    match self.0 {
                        Kind::Avx2 => unsafe { gemm_avx2::pointwise_pixels::<1>(x, zp, w, bias, q, d) },
                        Kind::Vnni => unsafe { gemm_vnni::pointwise_pixels::<1>(x, zp, w, bias, q, d) },
                    }
                }
            }
        }
    }
}
