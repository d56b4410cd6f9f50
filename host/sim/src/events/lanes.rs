//! The band generator's row kernels: branch-free loops over one sensor row that the compiler runs in
//! SIMD lanes, each compiled for AVX2 when the CPU has it (the same IEEE operations either way, so the
//! same counts on every machine).

/// `⌊x⌋` without a libm call (the x86-64 baseline has no rounding instruction), saturating at the
/// `i32` range; bands beyond ±2³¹ thresholds do not occur for finite log intensities.
#[inline(always)]
pub(super) fn floor_i32(x: f64) -> i32 {
    let t = x as i32; // truncates toward zero, saturates
    t.saturating_sub(i32::from(x < f64::from(t)))
}

/// A row's contrast thresholds as the lane loops read them: one for all, or one per pixel.
pub(super) trait RowContrast: Copy {
    /// The threshold of pixel `i` of the row.
    fn at(self, i: usize) -> f32;
}

impl RowContrast for f32 {
    #[inline(always)]
    fn at(self, _: usize) -> f32 {
        self
    }
}

impl RowContrast for &[f32] {
    #[inline(always)]
    fn at(self, i: usize) -> f32 {
        self[i]
    }
}

/// `out[i] = 2⌊x⌋ + [x ∉ ℤ]` for `x = (log[i] − origin[i]) / contrast(i)`: the band and whether `x`
/// lies strictly inside it, so that [`crossings_of_row`] has `⌈x⌉` too (a level reached exactly is
/// crossed, rising or falling, as in ESIM); bands beyond ±2³⁰ thresholds do not occur for finite log
/// intensities. Compiled for AVX2 when the CPU has it (the same IEEE operations, so the same bands
/// either way).
pub(super) fn bands_of_row<C: RowContrast>(log: &[f32], origin: &[f32], contrast: C, out: &mut [i32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { bands_of_row_avx2(log, origin, contrast, out) };
        return;
    }
    bands_of_row_generic(log, origin, contrast, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn bands_of_row_avx2<C: RowContrast>(log: &[f32], origin: &[f32], contrast: C, out: &mut [i32]) {
    bands_of_row_generic(log, origin, contrast, out);
}

#[inline(always)]
fn bands_of_row_generic<C: RowContrast>(log: &[f32], origin: &[f32], contrast: C, out: &mut [i32]) {
    let n = out.len().min(log.len()).min(origin.len());
    let (out, log, origin) = (&mut out[..n], &log[..n], &origin[..n]);
    for i in 0..n {
        let x = (f64::from(log[i]) - f64::from(origin[i])) / f64::from(contrast.at(i));
        let band = floor_i32(x);
        out[i] = band.wrapping_mul(2) | i32::from(x != f64::from(band));
    }
}

/// A pixel's stored band: `i16` while every band fits (2 bytes a pixel), `i32` once one does not.
pub(super) trait BandCell: Copy {
    /// The band.
    fn get(self) -> i32;
    /// `band` stored (the caller knows it fits).
    fn of(band: i32) -> Self;
}

impl BandCell for i16 {
    #[inline(always)]
    fn get(self) -> i32 {
        i32::from(self)
    }
    #[inline(always)]
    fn of(band: i32) -> Self {
        band as i16
    }
}

impl BandCell for i32 {
    #[inline(always)]
    fn get(self) -> i32 {
        self
    }
    #[inline(always)]
    fn of(band: i32) -> Self {
        band
    }
}

/// Whether every band that [`crossings_of_row`] can store from `row` (the output of
/// [`bands_of_row`]: `⌊x⌋` or `⌈x⌉ − 1`) fits an `i16`.
pub(super) fn fits_i16(row: &[i32]) -> bool {
    let (lo, hi) = row.iter().fold((0, 0), |(lo, hi): (i32, i32), &b| (lo.min(b >> 1), hi.max(b >> 1)));
    lo > i32::from(i16::MIN) && hi <= i32::from(i16::MAX)
}

/// Events per pixel of one row from its new bands (`new`: [`bands_of_row`]'s output) and the updated
/// bands and directions (`rising`: 1 up, 0 down). A pixel's reference level is `m = band` after a
/// rise and `band + 1` after a fall; a frame at `x` fires `max(0, ⌊x⌋ − m)` ON or `max(0, m − ⌈x⌉)` OFF
/// events — ESIM's crossings, a level reached exactly included — and moves the band only when it
/// fires. Branch-free so it runs in lanes, compiled for AVX2 when the CPU has it.
pub(super) fn crossings_of_row<B: BandCell>(
    new: &[i32],
    band: &mut [B],
    rising: &mut [u8],
    on: &mut [u32],
    off: &mut [u32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { crossings_of_row_avx2(new, band, rising, on, off) };
        return;
    }
    crossings_of_row_generic(new, band, rising, on, off);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn crossings_of_row_avx2<B: BandCell>(new: &[i32], band: &mut [B], rising: &mut [u8], on: &mut [u32], off: &mut [u32]) {
    crossings_of_row_generic(new, band, rising, on, off);
}

#[inline(always)]
fn crossings_of_row_generic<B: BandCell>(
    new: &[i32],
    band: &mut [B],
    rising: &mut [u8],
    on: &mut [u32],
    off: &mut [u32],
) {
    let n = new.len().min(band.len()).min(rising.len()).min(on.len()).min(off.len());
    let (new, band, rising, on, off) = (&new[..n], &mut band[..n], &mut rising[..n], &mut on[..n], &mut off[..n]);
    for i in 0..n {
        let (floor, ceil) = (new[i] >> 1, (new[i] >> 1) + (new[i] & 1));
        let (b, r) = (band[i].get(), i32::from(rising[i]));
        let level = b + 1 - r;
        let ups = (floor - level).max(0);
        let downs = (level - ceil).max(0);
        on[i] = ups as u32;
        off[i] = downs as u32;
        let (fired_up, fired_down) = (i32::from(ups > 0), i32::from(downs > 0));
        let quiet = 1 - fired_up - fired_down;
        band[i] = B::of(fired_up * floor + fired_down * (ceil - 1) + quiet * b);
        rising[i] = (fired_up + quiet * r) as u8;
    }
}

/// Events per pixel of one row when ON and OFF thresholds differ: each pixel's reference is
/// `L₀ + ups·C⁺ − downs·C⁻` (its ON and OFF events so far), and a frame at `L` fires
/// `⌊(L − ref)/C⁺⌋` ON or `⌊(ref − L)/C⁻⌋` OFF events (at most one is positive: the previous frame lay
/// strictly between `ref − C⁻` and `ref + C⁺`), exactly ESIM's crossings of a monotone segment.
pub(super) fn level_crossings_of_row<C: RowContrast>(
    log: &[f32],
    origin: &[f32],
    (c_on, c_off): (C, C),
    (ups, downs): (&mut [u32], &mut [u32]),
    on: &mut [u32],
    off: &mut [u32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { level_crossings_of_row_avx2(log, origin, (c_on, c_off), (ups, downs), on, off) };
        return;
    }
    level_crossings_of_row_generic(log, origin, (c_on, c_off), (ups, downs), on, off);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn level_crossings_of_row_avx2<C: RowContrast>(
    log: &[f32],
    origin: &[f32],
    contrast: (C, C),
    counts: (&mut [u32], &mut [u32]),
    on: &mut [u32],
    off: &mut [u32],
) {
    level_crossings_of_row_generic(log, origin, contrast, counts, on, off);
}

#[inline(always)]
fn level_crossings_of_row_generic<C: RowContrast>(
    log: &[f32],
    origin: &[f32],
    (c_on, c_off): (C, C),
    (ups, downs): (&mut [u32], &mut [u32]),
    on: &mut [u32],
    off: &mut [u32],
) {
    let n = log.len().min(origin.len()).min(ups.len()).min(downs.len()).min(on.len()).min(off.len());
    let (log, origin, ups, downs, on, off) =
        (&log[..n], &origin[..n], &mut ups[..n], &mut downs[..n], &mut on[..n], &mut off[..n]);
    for i in 0..n {
        let (c_up, c_down) = (f64::from(c_on.at(i)), f64::from(c_off.at(i)));
        let x = f64::from(log[i]) - f64::from(origin[i]);
        let reference = f64::from(ups[i]) * c_up - f64::from(downs[i]) * c_down;
        let n_on = floor_i32((x - reference) / c_up).max(0) as u32;
        let n_off = floor_i32((reference - x) / c_down).max(0) as u32;
        ups[i] = ups[i].wrapping_add(n_on);
        downs[i] = downs[i].wrapping_add(n_off);
        on[i] = n_on;
        off[i] = n_off;
    }
}
