//! The paper's band event generator (Alg. 1), streaming across control windows.
//!
//! Per pixel, log intensity `L` is quantised into contrast bands `b = ⌊(L − L₀)/C⌋` around the pixel's
//! reference `L₀` (its first frame). Between consecutive frames the band changes by `Δb`; zero changes
//! are dropped, and an event is triggered for each band crossed except the first one after a reversal
//! of direction (the paper's "second difference is zero" rule, generalised to several crossings per
//! frame): `events = |Δb| − [sign(Δb) ≠ sign of the previous non-zero Δb]`, with an initial previous
//! sign of +1. This equals ESIM's reference-level rule exactly on continuous inputs.
//!
//! Unlike the paper's batch version, each pixel's band and last crossing direction persist across
//! calls, so consecutive windows give exactly what one long simulation gives. Counts go straight into
//! an `evpilot-core` event stack: interval `k` of a window of `K` frames (between frame `k − 1` and
//! frame `k`) lands in temporal bin `⌊k · bins / K⌋`. This matches the reference's timestamps (floored
//! to µs) exactly when `K` is a multiple of `bins` and `window_us / K` is a whole number of µs.
//! Memory: 7 bytes per pixel (reference 4, band 2, direction 1; plus a few rows of scratch),
//! independent of the number of events; 4 more with per-pixel thresholds, and 2 more once a pixel's
//! band outgrows `i16` (32,767 thresholds from its reference: the storage is widened then, once).

use evpilot_core::event_stack::EventStackSpec;

use super::{EventError, Thresholds, check_frames};

/// `⌊x⌋` without a libm call (the x86-64 baseline has no rounding instruction), saturating at the
/// `i32` range; bands beyond ±2³¹ thresholds do not occur for finite log intensities.
#[inline(always)]
fn floor_i32(x: f64) -> i32 {
    let t = x as i32; // truncates toward zero, saturates
    t.saturating_sub(i32::from(x < f64::from(t)))
}

/// A row's contrast thresholds as the lane loops read them: one for all, or one per pixel.
trait RowContrast: Copy {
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

/// `out[i] = ⌊(log[i] − origin[i]) / contrast(i)⌋`, compiled for AVX2 when the CPU has it (the same
/// IEEE operations, so the same bands either way).
fn bands_of_row<C: RowContrast>(log: &[f32], origin: &[f32], contrast: C, out: &mut [i32]) {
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
        out[i] = floor_i32((f64::from(log[i]) - f64::from(origin[i])) / f64::from(contrast.at(i)));
    }
}

/// A pixel's stored band: `i16` while every band fits (2 bytes a pixel), `i32` once one does not.
trait BandCell: Copy {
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

/// Every pixel's current band, narrow until a band outgrows `i16`, then widened once.
#[derive(Clone, Debug)]
enum Bands {
    Narrow(Vec<i16>),
    Wide(Vec<i32>),
}

/// Whether every band of `row` fits an `i16`.
fn fits_i16(row: &[i32]) -> bool {
    let (lo, hi) = row.iter().fold((0, 0), |(lo, hi): (i32, i32), &b| (lo.min(b), hi.max(b)));
    lo >= i32::from(i16::MIN) && hi <= i32::from(i16::MAX)
}

/// Events per pixel of one row from its new bands: `|Δb| − [direction reversed]` ON or OFF, and the
/// updated bands and directions (`rising`: 1 up, 0 down). Branch-free so it runs in lanes, compiled
/// for AVX2 when the CPU has it.
fn crossings_of_row<B: BandCell>(new: &[i32], band: &mut [B], rising: &mut [u8], on: &mut [u32], off: &mut [u32]) {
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
        let delta = new[i].wrapping_sub(band[i].get());
        let up = u32::from(delta > 0);
        let changed = u32::from(delta != 0);
        let reversed = changed & (up ^ u32::from(rising[i]));
        let count = delta.unsigned_abs() - reversed;
        on[i] = count * up;
        off[i] = count * (1 - up);
        band[i] = B::of(new[i]);
        rising[i] = ((changed & up) | ((1 - changed) & u32::from(rising[i]))) as u8;
    }
}

/// Band generator state for one sensor (see the module docs).
#[derive(Clone, Debug)]
pub struct BandGenerator {
    spec: EventStackSpec,
    width: usize,
    contrast: Thresholds,
    origin_log: Vec<f32>,
    band: Bands,
    rising: Vec<u8>,
    /// One row of new band indices (scratch, reused).
    row_bands: Vec<i32>,
    /// One row of ON then OFF event counts (scratch, reused).
    row_counts: Vec<u32>,
}

impl BandGenerator {
    /// A generator whose per-pixel references are `first_log_frame` (`width × height` values), with
    /// per-pixel thresholds `contrast` (log units).
    pub fn new(spec: EventStackSpec, contrast: Thresholds, first_log_frame: &[f32]) -> Result<Self, EventError> {
        spec.validate().map_err(|e| EventError::Stack(format!("{e:?}")))?;
        let (w, h) = (usize::from(spec.sensor_width), usize::from(spec.sensor_height));
        let pixels = w * h;
        if check_frames(pixels, first_log_frame)? != 1 {
            return Err(EventError::FrameSize { pixels, got: first_log_frame.len() });
        }
        if contrast.len() != pixels {
            return Err(EventError::FrameSize { pixels, got: contrast.len() });
        }
        if let Some(c) = contrast.first_invalid() {
            return Err(EventError::Contrast(f64::from(c)));
        }
        Ok(Self {
            spec,
            width: w,
            contrast,
            origin_log: first_log_frame.to_vec(),
            band: Bands::Narrow(vec![0; pixels]),
            rising: vec![1; pixels],
            row_bands: vec![0; w],
            row_counts: vec![0; 2 * w],
        })
    }

    /// Whether the bands have been widened to `i32`.
    #[cfg(test)]
    pub(crate) fn bands_are_wide(&self) -> bool {
        matches!(self.band, Bands::Wide(_))
    }

    /// Sensor width, px.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Accumulates the events between the previous frame and each of the `K` frames in `log_frames`
    /// (`K × width × height`, equally spaced over the window) into `counts` (cleared first; length
    /// `spec.len()`).
    pub fn window(&mut self, log_frames: &[f32], counts: &mut [u16]) -> Result<(), EventError> {
        let pixels = self.origin_log.len();
        let k_frames = check_frames(pixels, log_frames)?;
        self.check_counts(counts)?;
        counts.fill(0);
        let bins = usize::from(self.spec.bins);
        for (k, frame) in log_frames.chunks_exact(pixels).enumerate() {
            self.advance(frame, k * bins / k_frames, counts);
        }
        Ok(())
    }

    /// Adds the events between the previous frame and `log_frame` to temporal bin `bin` of `counts`
    /// (not cleared), for callers that place frames in windows themselves (irregular frame times).
    pub fn frame(&mut self, log_frame: &[f32], bin: usize, counts: &mut [u16]) -> Result<(), EventError> {
        if check_frames(self.origin_log.len(), log_frame)? != 1 {
            return Err(EventError::FrameSize { pixels: self.origin_log.len(), got: log_frame.len() });
        }
        self.check_counts(counts)?;
        if bin >= usize::from(self.spec.bins) {
            return Err(EventError::Stack(format!("bin {bin} out of 0..{}", self.spec.bins)));
        }
        self.advance(log_frame, bin, counts);
        Ok(())
    }

    fn check_counts(&self, counts: &[u16]) -> Result<(), EventError> {
        if counts.len() == self.spec.len() {
            Ok(())
        } else {
            Err(EventError::Stack(format!("count buffer holds {}, spec needs {}", counts.len(), self.spec.len())))
        }
    }

    /// One frame interval into `bin` (inputs checked by the callers).
    fn advance(&mut self, frame: &[f32], bin: usize, counts: &mut [u16]) {
        let w = self.width;
        let (d, stack_w, stack_h, chans) =
            (usize::from(self.spec.downsample), self.spec.width(), self.spec.height(), self.spec.channels());
        let channels = [self.spec.channel(false, bin), self.spec.channel(true, bin)];
        for (y, row) in frame.chunks_exact(w).enumerate() {
            // Rows past the last stack row still advance their bands; they only emit nothing.
            let sy = y / d;
            let r = y * w..(y + 1) * w;
            // Pass 1, vectorised: the new band of every pixel of the row.
            let origin = &self.origin_log[r.clone()];
            match &self.contrast {
                Thresholds::Uniform { contrast, .. } => bands_of_row(row, origin, *contrast, &mut self.row_bands),
                Thresholds::PerPixel(c) => bands_of_row(row, origin, &c[r.clone()], &mut self.row_bands),
            }
            if let Bands::Narrow(b) = &self.band
                && !fits_i16(&self.row_bands)
            {
                self.band = Bands::Wide(b.iter().map(|&b| i32::from(b)).collect());
            }
            // Pass 2, vectorised: crossings per pixel and polarity, and the direction memory.
            let (on, off) = self.row_counts.split_at_mut(w);
            let rising = &mut self.rising[r.clone()];
            match &mut self.band {
                Bands::Narrow(b) => crossings_of_row(&self.row_bands, &mut b[r], rising, on, off),
                Bands::Wide(b) => crossings_of_row(&self.row_bands, &mut b[r], rising, on, off),
            }
            // Pass 3: one add per polarity for each group of `d` pixels sharing a stack pixel; rows
            // and columns past the stack's emit nothing.
            if sy < stack_h {
                let stack_row = &mut counts[sy * stack_w * chans..(sy + 1) * stack_w * chans];
                let groups = stack_row.chunks_exact_mut(chans).zip(on.chunks_exact(d).zip(off.chunks_exact(d)));
                for (px, (on, off)) in groups {
                    for (sum, ch) in [off.iter().sum::<u32>(), on.iter().sum::<u32>()].into_iter().zip(channels) {
                        px[ch] = px[ch].saturating_add(sum.min(u32::from(u16::MAX)) as u16);
                    }
                }
            }
        }
    }
}
