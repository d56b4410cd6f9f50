//! The 256-entry table lookup for AVX-512 VBMI, 64 bytes at a time: the table's two halves (for
//! negative and non-negative inputs) are two 128-byte `vpermi2b` tables indexed by the low 7 bits,
//! and the sign bit picks between them. The same bytes as the portable loop.

use core::arch::x86_64::{
    __m512i, _mm512_loadu_si512, _mm512_mask_blend_epi8, _mm512_mask_storeu_epi8, _mm512_maskz_loadu_epi8,
    _mm512_movepi8_mask, _mm512_permutex2var_epi8,
};

/// Writes `out[k] = lut[x + 128]` for `x = input[k]`, over the shorter of the two slices.
#[target_feature(enable = "avx512f,avx512bw,avx512vbmi")]
pub(super) fn apply(lut: &[i8; 256], input: &[i8], out: &mut [i8]) {
    // SAFETY: four 64-byte loads at offsets 0, 64, 128 and 192 of the 256-byte table.
    let t: [__m512i; 4] = core::array::from_fn(|k| unsafe { _mm512_loadu_si512(lut.as_ptr().add(64 * k).cast()) });
    for (src, dst) in input.chunks(64).zip(out.chunks_mut(64)) {
        let n = src.len().min(dst.len());
        let mask = u64::MAX >> (64 - n);
        // SAFETY: a masked load of the first `n` bytes of `src` and a masked store of the first `n`
        // of `dst` (`n ≤ 64` and both slices hold at least `n`); other lanes are not touched.
        unsafe {
            let x = _mm512_maskz_loadu_epi8(mask, src.as_ptr());
            // Negative inputs index `lut[0..128]`, the others `lut[128..256]`, by their low 7 bits.
            let negative = _mm512_permutex2var_epi8(t[0], x, t[1]);
            let other = _mm512_permutex2var_epi8(t[2], x, t[3]);
            let v = _mm512_mask_blend_epi8(_mm512_movepi8_mask(x), other, negative);
            _mm512_mask_storeu_epi8(dst.as_mut_ptr(), mask, v);
        }
    }
}
