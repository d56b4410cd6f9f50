//! The portable inner loops of the kernels whose weights are stored input-major (`[in][out]`, or
//! `[kh][kw][in][out]` over a gathered patch): every input value updates all output accumulators in
//! one contiguous, vectorisable pass.

/// `folded[o] = bias[o] − zp · Σ_i w[i·oc + o]` (wrapping), `oc = folded.len()`: the accumulator
/// start that lets [`accumulate`] multiply raw int8 inputs.
pub(super) fn fold_zero_point(bias: &[i32], weights: &[i8], zp: i32, folded: &mut [i32]) {
    folded.copy_from_slice(bias);
    for row in weights.chunks_exact(folded.len()) {
        for (f, &w) in folded.iter_mut().zip(row) {
            *f = f.wrapping_sub(zp.wrapping_mul(i32::from(w)));
        }
    }
}

/// `acc[o] = folded[o] + Σ_i x[i] · w[i·oc + o]` (wrapping), `oc = acc.len()`.
#[inline(always)]
pub(super) fn accumulate(x: &[i8], weights: &[i8], folded: &[i32], acc: &mut [i32]) {
    acc.copy_from_slice(folded);
    for (&xi, row) in x.iter().zip(weights.chunks_exact(acc.len())) {
        let xi = i32::from(xi);
        for (a, &w) in acc.iter_mut().zip(row) {
            *a = a.wrapping_add(xi * i32::from(w));
        }
    }
}
