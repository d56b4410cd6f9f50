//! The paper's band event generator (Alg. 1), streaming across control windows.
//!
//! Per pixel, log intensity `L` is quantised into contrast bands `b = ⌊(L − L₀)/C⌋` around the pixel's
//! reference `L₀` (its first frame). Between consecutive frames the band changes by `Δb`; zero changes
//! are dropped, and an event is triggered for each band crossed except the first one after a reversal
//! of direction (the paper's "second difference is zero" rule, generalised to several crossings per
//! frame): `events = |Δb| − [sign(Δb) ≠ sign of the previous non-zero Δb]`, with an initial previous
//! sign of +1. This equals ESIM's reference-level rule exactly on continuous inputs. The kernel
//! counts it from the reference level this implies (`m = b` after a rise, `b + 1` after a fall):
//! `⌊x⌋ − m` ON or `m − ⌈x⌉` OFF events when positive, `x = (L − L₀)/C`, so that a frame landing
//! exactly on a level crosses it either way, as in ESIM.
//!
//! Unlike the paper's batch version, each pixel's band and last crossing direction persist across
//! calls, so consecutive windows give exactly what one long simulation gives. Counts go straight into
//! an `evpilot-core` event stack: interval `k` of a window of `K` frames (between frame `k − 1` and
//! frame `k`) lands in temporal bin `⌊k · bins / K⌋`. This matches the reference's timestamps (floored
//! to µs) exactly when `K` is a multiple of `bins` and `window_us / K` is a whole number of µs.
//!
//! Two sensor options leave the lattice: with different ON and OFF thresholds `C⁺ ≠ C⁻` the reference
//! no longer moves on one lattice, so each pixel keeps its ON and OFF event counts instead and its
//! reference is `L₀ + ups·C⁺ − downs·C⁻` (still no per-event work); with a refractory period the
//! crossings of each frame interval, equally spaced in time, are thinned in closed form
//! ([`super::refractory`]), which needs the previous frame and the last event time of each pixel.
//!
//! Memory per pixel, independent of the number of events: 7 bytes (reference 4, band 2, direction 1;
//! plus a few rows of scratch); 2 more once a pixel's band outgrows `i16` (32,767 thresholds from its
//! reference: the storage is widened then, once); 4 more per threshold set that varies by pixel; with
//! `C⁺ ≠ C⁻` 12 instead of 7 (reference 4, two counts 8); 12 more with a refractory period.

use evpilot_core::event_stack::EventStackSpec;

use super::lanes::{bands_of_row, crossings_of_row, fits_i16, level_crossings_of_row};
use super::refractory::Crossings;
use super::{EventError, Sensor, Thresholds, check_frames};

/// Every pixel's current band, narrow until a band outgrows `i16`, then widened once.
#[derive(Clone, Debug)]
enum Bands {
    Narrow(Vec<i16>),
    Wide(Vec<i32>),
}

/// ON and OFF thresholds that differ, both uniform or both per pixel (so a row kernel sees one kind).
#[derive(Clone, Debug)]
enum SplitThresholds {
    Uniform { on: f32, off: f32 },
    PerPixel { on: Vec<f32>, off: Vec<f32> },
}

/// Each pixel's position relative to its reference, in the form the thresholds allow.
#[derive(Clone, Debug)]
enum Levels {
    /// `C⁺ = C⁻`: the current band and last crossing direction (1 up, 0 down), the paper's lattice.
    Bands { contrast: Thresholds, band: Bands, rising: Vec<u8> },
    /// `C⁺ ≠ C⁻`: the ON and OFF events so far.
    Counts { contrast: SplitThresholds, ups: Vec<u32>, downs: Vec<u32> },
}

/// Adds one sensor row's ON and OFF counts to its stack row (`chans` counts a stack pixel), one add per
/// polarity for each group of `d` pixels sharing a stack pixel, into `channels` (OFF, ON); columns past
/// the stack's emit nothing. Out of line (inlined, it shared registers with the row passes), and
/// specialised for the usual divisors so the group sums unroll.
#[inline(never)]
fn add_row_to_stack(stack_row: &mut [u16], chans: usize, counts: (&[u32], &[u32]), d: usize, channels: [usize; 2]) {
    match d {
        1 => add_groups(stack_row, chans, counts, 1, channels),
        2 => add_groups(stack_row, chans, counts, 2, channels),
        3 => add_groups(stack_row, chans, counts, 3, channels),
        4 => add_groups(stack_row, chans, counts, 4, channels),
        _ => add_groups(stack_row, chans, counts, d, channels),
    }
}

#[inline(always)]
fn add_groups(stack_row: &mut [u16], chans: usize, (on, off): (&[u32], &[u32]), d: usize, channels: [usize; 2]) {
    let groups = stack_row.chunks_exact_mut(chans).zip(on.chunks_exact(d).zip(off.chunks_exact(d)));
    for (px, (on, off)) in groups {
        for (sum, ch) in [off.iter().sum::<u32>(), on.iter().sum::<u32>()].into_iter().zip(channels) {
            px[ch] = px[ch].saturating_add(sum.min(u32::from(u16::MAX)) as u16);
        }
    }
}

impl Levels {
    /// The levels of a sensor of `pixels` pixels at its references.
    fn new(on: Thresholds, off: Option<Thresholds>, pixels: usize) -> Self {
        let contrast = match (on, off) {
            (on, None) => return Self::symmetric(on, pixels),
            (on, Some(off)) if off == on => return Self::symmetric(on, pixels),
            (Thresholds::Uniform { contrast: on, .. }, Some(Thresholds::Uniform { contrast: off, .. })) => {
                SplitThresholds::Uniform { on, off }
            }
            (on, Some(off)) => SplitThresholds::PerPixel { on: on.to_vec(), off: off.to_vec() },
        };
        Self::Counts { contrast, ups: vec![0; pixels], downs: vec![0; pixels] }
    }

    fn symmetric(contrast: Thresholds, pixels: usize) -> Self {
        Self::Bands { contrast, band: Bands::Narrow(vec![0; pixels]), rising: vec![1; pixels] }
    }

    /// Pixel `p`'s reference level after its last crossing, relative to its first frame, and its OFF
    /// and ON thresholds.
    #[inline(always)]
    fn reference(&self, p: usize) -> (f64, [f64; 2]) {
        match self {
            Self::Bands { contrast, band, rising } => {
                let c = f64::from(contrast.at(p));
                let band = match band {
                    Bands::Narrow(b) => i32::from(b[p]),
                    Bands::Wide(b) => b[p],
                };
                // After a rise the reference is the band's floor, after a fall its ceiling.
                (f64::from(band + 1 - i32::from(rising[p])) * c, [c, c])
            }
            Self::Counts { contrast, ups, downs } => {
                let (c_on, c_off) = match contrast {
                    SplitThresholds::Uniform { on, off } => (f64::from(*on), f64::from(*off)),
                    SplitThresholds::PerPixel { on, off } => (f64::from(on[p]), f64::from(off[p])),
                };
                (f64::from(ups[p]) * c_on - f64::from(downs[p]) * c_off, [c_off, c_on])
            }
        }
    }

    /// The ON and OFF events of each pixel of one row (pixels `r` of the sensor) at its new log
    /// intensities `row`, moving the pixels' levels; `scratch` holds one row of bands.
    fn crossings(
        &mut self,
        (row, origin): (&[f32], &[f32]),
        r: std::ops::Range<usize>,
        scratch: &mut [i32],
        (on, off): (&mut [u32], &mut [u32]),
    ) {
        match self {
            Self::Bands { contrast, band, rising } => {
                // Pass 1, vectorised: the new band of every pixel of the row.
                match contrast {
                    Thresholds::Uniform { contrast, .. } => bands_of_row(row, origin, *contrast, scratch),
                    Thresholds::PerPixel(c) => bands_of_row(row, origin, &c[r.clone()], scratch),
                }
                if let Bands::Narrow(b) = band
                    && !fits_i16(scratch)
                {
                    *band = Bands::Wide(b.iter().map(|&b| i32::from(b)).collect());
                }
                // Pass 2, vectorised: crossings per pixel and polarity, and the direction memory.
                let rising = &mut rising[r.clone()];
                match band {
                    Bands::Narrow(b) => crossings_of_row(scratch, &mut b[r], rising, on, off),
                    Bands::Wide(b) => crossings_of_row(scratch, &mut b[r], rising, on, off),
                }
            }
            Self::Counts { contrast, ups, downs } => {
                let counts = (&mut ups[r.clone()], &mut downs[r.clone()]);
                match contrast {
                    SplitThresholds::Uniform { on: up, off: down } => {
                        level_crossings_of_row(row, origin, (*up, *down), counts, on, off);
                    }
                    SplitThresholds::PerPixel { on: up, off: down } => {
                        level_crossings_of_row(row, origin, (&up[r.clone()], &down[r]), counts, on, off);
                    }
                }
            }
        }
    }
}

/// The refractory period and the per-pixel state it needs.
#[derive(Clone, Debug)]
struct Refractory {
    period_us: f64,
    /// Each pixel's log intensity in the previous frame.
    last_log: Vec<f32>,
    /// Each pixel's last kept event, µs since the first frame.
    last_event_us: Vec<f64>,
}

/// Band generator state for one sensor (see the module docs).
#[derive(Clone, Debug)]
pub struct BandGenerator {
    spec: EventStackSpec,
    width: usize,
    origin_log: Vec<f32>,
    levels: Levels,
    refractory: Option<Refractory>,
    /// Time of the last frame, µs since the first.
    frame_us: f64,
    /// One row of new band indices (scratch, reused).
    row_bands: Vec<i32>,
    /// One row of ON then OFF event counts (scratch, reused).
    row_counts: Vec<u32>,
}

impl BandGenerator {
    /// A generator for `sensor` whose per-pixel references are `first_log_frame` (`width × height`
    /// values, at time 0).
    pub fn new(spec: EventStackSpec, sensor: Sensor, first_log_frame: &[f32]) -> Result<Self, EventError> {
        spec.validate().map_err(|e| EventError::Stack(format!("{e:?}")))?;
        let (w, h) = (usize::from(spec.sensor_width), usize::from(spec.sensor_height));
        let pixels = w * h;
        if check_frames(pixels, first_log_frame)? != 1 {
            return Err(EventError::FrameSize { pixels, got: first_log_frame.len() });
        }
        sensor.validate(pixels)?;
        let Sensor { on, off, refractory_us } = sensor;
        let levels = Levels::new(on, off, pixels);
        let refractory = (refractory_us > 0.0).then(|| Refractory {
            period_us: refractory_us,
            last_log: first_log_frame.to_vec(),
            last_event_us: vec![f64::NEG_INFINITY; pixels],
        });
        Ok(Self {
            spec,
            width: w,
            origin_log: first_log_frame.to_vec(),
            levels,
            refractory,
            frame_us: 0.0,
            row_bands: vec![0; w],
            row_counts: vec![0; 2 * w],
        })
    }

    /// Whether the bands have been widened to `i32`.
    #[cfg(test)]
    pub(crate) fn bands_are_wide(&self) -> bool {
        matches!(self.levels, Levels::Bands { band: Bands::Wide(_), .. })
    }

    /// Whether ON and OFF thresholds differ (the counting form, not the band lattice).
    #[cfg(test)]
    pub(crate) fn counts_levels(&self) -> bool {
        matches!(self.levels, Levels::Counts { .. })
    }

    /// Sensor width, px.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Accumulates the events between the previous frame and each of the `K` frames in `log_frames`
    /// (`K × width × height`, equally spaced over the window that starts at the previous frame) into
    /// `counts` (cleared first; length `spec.len()`).
    pub fn window(&mut self, log_frames: &[f32], counts: &mut [u16]) -> Result<(), EventError> {
        let pixels = self.origin_log.len();
        let k_frames = check_frames(pixels, log_frames)?;
        self.check_counts(counts)?;
        counts.fill(0);
        let bins = usize::from(self.spec.bins);
        let (start_us, window_us) = (self.frame_us, f64::from(self.spec.window_us));
        let dt_us = window_us / k_frames as f64;
        for (k, frame) in log_frames.chunks_exact(pixels).enumerate() {
            self.advance(frame, start_us + (k + 1) as f64 * dt_us, k * bins / k_frames, counts);
        }
        self.frame_us = start_us + window_us;
        Ok(())
    }

    /// Adds the events between the previous frame and `log_frame`, taken at `t_us` (µs since the first
    /// frame, after the previous one), to temporal bin `bin` of `counts` (not cleared), for callers that
    /// place frames in windows themselves (irregular frame times).
    pub fn frame(&mut self, log_frame: &[f32], t_us: f64, bin: usize, counts: &mut [u16]) -> Result<(), EventError> {
        if check_frames(self.origin_log.len(), log_frame)? != 1 {
            return Err(EventError::FrameSize { pixels: self.origin_log.len(), got: log_frame.len() });
        }
        self.check_counts(counts)?;
        if bin >= usize::from(self.spec.bins) {
            return Err(EventError::Stack(format!("bin {bin} out of 0..{}", self.spec.bins)));
        }
        if !(t_us > self.frame_us && t_us.is_finite()) {
            return Err(EventError::Input(format!(
                "frame at {t_us} µs does not follow the previous one at {} µs",
                self.frame_us
            )));
        }
        self.advance(log_frame, t_us, bin, counts);
        Ok(())
    }

    fn check_counts(&self, counts: &[u16]) -> Result<(), EventError> {
        if counts.len() == self.spec.len() {
            Ok(())
        } else {
            Err(EventError::Stack(format!("count buffer holds {}, spec needs {}", counts.len(), self.spec.len())))
        }
    }

    /// One frame interval, ending at `t_us`, into `bin` (inputs checked by the callers).
    fn advance(&mut self, frame: &[f32], t_us: f64, bin: usize, counts: &mut [u16]) {
        let w = self.width;
        let (d, stack_w, stack_h, chans) =
            (usize::from(self.spec.downsample), self.spec.width(), self.spec.height(), self.spec.channels());
        let channels = [self.spec.channel(false, bin), self.spec.channel(true, bin)];
        let (t_prev_us, dt_us) = (self.frame_us, t_us - self.frame_us);
        for (y, row) in frame.chunks_exact(w).enumerate() {
            // Rows past the last stack row still advance their levels; they only emit nothing.
            let sy = y / d;
            let r = y * w..(y + 1) * w;
            let (on, off) = self.row_counts.split_at_mut(w);
            let origin = &self.origin_log[r.clone()];
            self.levels.crossings((row, origin), r.clone(), &mut self.row_bands, (on, off));
            if let Some(rf) = &mut self.refractory {
                let interval = RowInterval { row, origin, first_pixel: r.start, t_prev_us, dt_us };
                rf.thin(&self.levels, &interval, (on, off));
            }
            // Rows past the stack's emit nothing.
            if sy < stack_h {
                let stack_row = &mut counts[sy * stack_w * chans..(sy + 1) * stack_w * chans];
                add_row_to_stack(stack_row, chans, (on, off), d, channels);
            }
        }
        self.frame_us = t_us;
    }
}

/// One row's refractory pass (see [`Refractory::thin`]), the row and time it covers.
struct RowInterval<'a> {
    row: &'a [f32],
    origin: &'a [f32],
    first_pixel: usize,
    t_prev_us: f64,
    dt_us: f64,
}

impl Refractory {
    /// Drops the events of one row that fall within the period after each pixel's last event; `levels`
    /// have already moved past this frame's crossings. Compiled for AVX2 when the CPU has it (rounding
    /// instructions instead of libm calls; the same IEEE results).
    fn thin(&mut self, levels: &Levels, interval: &RowInterval<'_>, counts: (&mut [u32], &mut [u32])) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.thin_avx2(levels, interval, counts) };
            return;
        }
        self.thin_generic(levels, interval, counts);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn thin_avx2(&mut self, levels: &Levels, interval: &RowInterval<'_>, counts: (&mut [u32], &mut [u32])) {
        self.thin_generic(levels, interval, counts);
    }

    #[inline(always)]
    fn thin_generic(&mut self, levels: &Levels, interval: &RowInterval<'_>, (on, off): (&mut [u32], &mut [u32])) {
        let RowInterval { row, origin, first_pixel, t_prev_us, dt_us } = *interval;
        let last_log = &mut self.last_log[first_pixel..first_pixel + row.len()];
        let last_event = &mut self.last_event_us[first_pixel..first_pixel + row.len()];
        for i in 0..row.len().min(origin.len()).min(on.len()).min(off.len()) {
            let (prev, now) = (f64::from(last_log[i]), f64::from(row[i]));
            last_log[i] = row[i];
            let (count, positive) = if on[i] > 0 { (on[i], true) } else { (off[i], false) };
            if count == 0 {
                continue;
            }
            let (reference, c) = levels.reference(first_pixel + i);
            let c = c[usize::from(positive)];
            // The last crossed level is the reference; the first lies `count − 1` levels before it.
            let last_level = f64::from(origin[i]) + reference;
            let first_level =
                if positive { last_level - f64::from(count - 1) * c } else { last_level + f64::from(count - 1) * c };
            let crossings =
                Crossings { count, lead_log: (first_level - prev).abs(), spacing_log: c, span_log: (now - prev).abs() };
            let kept = crossings.kept(t_prev_us, dt_us, self.period_us, &mut last_event[i]);
            if positive {
                on[i] = kept;
            } else {
                off[i] = kept;
            }
        }
    }
}
