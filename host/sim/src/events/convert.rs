//! Converting a high-frame-rate video (intensities in [0, 1] with timestamps) into event stacks with
//! the band generator, or into sparse events with the reference simulator — the library side of
//! `evpilot events`.
//!
//! Log intensity is `ln(LOG_EPS + I)` as in ESIM. The first frame is every pixel's reference. Windows
//! of `window_us` start at the first frame's time; the events between frames `k − 1` and `k` go to the
//! window and temporal bin containing `t_k − 1 µs` (exactly the reference's binning when frame times
//! fall on a grid that divides the bins).

use evpilot_core::event_stack::{Event, EventStackSpec};

use super::band::BandGenerator;
use super::noise::NoiseModel;
use super::{EventError, Sensor};

/// Offset added to intensities before the logarithm (ESIM's `log_eps`).
pub const LOG_EPS: f32 = 1e-3;

/// A video: `frames × height × width` intensities in [0, 1], one timestamp per frame.
#[derive(Clone, Copy, Debug)]
pub struct Video<'a> {
    /// Frame width, px.
    pub width: usize,
    /// Frame height, px.
    pub height: usize,
    /// Intensities, row-major per frame.
    pub intensity: &'a [f32],
    /// Frame timestamps, µs, strictly increasing.
    pub times_us: &'a [u64],
}

/// Sensor and stack settings of a conversion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConvertOptions {
    /// Contrast threshold C, log units (> 0); the ON threshold when `contrast_off` is set.
    pub contrast: f64,
    /// OFF threshold, log units (> 0); `None`: `contrast`.
    pub contrast_off: Option<f64>,
    /// Standard deviation of the per-pixel threshold mismatch (0: none).
    pub mismatch_sigma: f64,
    /// Seed of the mismatch.
    pub seed: u64,
    /// Temporal bins per stack.
    pub bins: u16,
    /// Window per stack, µs.
    pub window_us: u32,
    /// Integer divisor of coordinates.
    pub downsample: u16,
    /// Refractory period, µs (0: none).
    pub refractory_us: f64,
    /// Shot and leak noise added to the stacks (stacks only).
    pub noise: NoiseModel,
}

impl Video<'_> {
    fn check(&self) -> Result<usize, EventError> {
        let pixels = self.width * self.height;
        if pixels == 0 || self.width > usize::from(u16::MAX) || self.height > usize::from(u16::MAX) {
            return Err(EventError::Input(format!(
                "frame size {}×{} must be 1..=65535 per side",
                self.width, self.height
            )));
        }
        if !self.intensity.len().is_multiple_of(pixels) {
            return Err(EventError::FrameSize { pixels, got: self.intensity.len() });
        }
        let frames = self.intensity.len() / pixels;
        if frames < 2 {
            return Err(EventError::Input(format!("{frames} frame(s): a video needs at least 2")));
        }
        if self.times_us.len() != frames {
            return Err(EventError::Input(format!("{} timestamps for {frames} frames", self.times_us.len())));
        }
        if let Some(k) = self.times_us.windows(2).position(|w| w[1] <= w[0]) {
            return Err(EventError::Input(format!(
                "timestamps must increase strictly: frame {} at {} µs follows {} µs",
                k + 1,
                self.times_us[k + 1],
                self.times_us[k]
            )));
        }
        if let Some(i) = self.intensity.iter().position(|v| !(v.is_finite() && (0.0..=1.0).contains(v))) {
            return Err(EventError::Input(format!(
                "intensity {} at frame {}, pixel {} is outside [0, 1]",
                self.intensity[i],
                i / pixels,
                i % pixels
            )));
        }
        Ok(frames)
    }

    fn log_frames(&self) -> Vec<f32> {
        self.intensity.iter().map(|&i| (LOG_EPS + i).ln()).collect()
    }
}

/// The stack spec a conversion of `video` with `opts` produces.
pub fn stack_spec(video: &Video<'_>, opts: &ConvertOptions) -> Result<EventStackSpec, EventError> {
    let spec = EventStackSpec {
        sensor_width: u16::try_from(video.width).map_err(|_| EventError::Input("frame too wide".into()))?,
        sensor_height: u16::try_from(video.height).map_err(|_| EventError::Input("frame too tall".into()))?,
        downsample: opts.downsample,
        bins: opts.bins,
        window_us: opts.window_us,
    };
    spec.validate().map_err(|e| EventError::Stack(format!("{e:?} (bins, window and downsample must be ≥ 1)")))?;
    Ok(spec)
}

/// A validated video with its log frames and sensor, computed once for both outputs.
#[derive(Clone, Debug)]
pub struct Prepared<'a> {
    video: Video<'a>,
    frames: usize,
    logs: Vec<f32>,
    sensor: Sensor,
}

/// Checks `video` and computes its log frames and `opts`' sensor (thresholds, refractory period).
pub fn prepare<'a>(video: &Video<'a>, opts: &ConvertOptions) -> Result<Prepared<'a>, EventError> {
    let frames = video.check()?;
    let pixels = video.width * video.height;
    let contrast = (opts.contrast, opts.contrast_off);
    let sensor = Sensor::seeded(pixels, contrast, opts.mismatch_sigma, opts.refractory_us, opts.seed)?;
    Ok(Prepared { video: *video, frames, logs: video.log_frames(), sensor })
}

impl Prepared<'_> {
    /// Event stacks of consecutive windows (`windows × spec.len()` counts, HWC each) and their spec.
    pub fn stacks(&self, opts: &ConvertOptions) -> Result<(Vec<u16>, EventStackSpec, usize), EventError> {
        let (video, frames, logs) = (&self.video, self.frames, &self.logs);
        let spec = stack_spec(video, opts)?;
        let pixels = video.width * video.height;
        let mut band = BandGenerator::new(spec, self.sensor.clone(), &logs[..pixels])?;
        let t0 = video.times_us[0];
        let window = u64::from(spec.window_us);
        let n_windows = ((video.times_us[frames - 1] - t0 - 1) / window + 1) as usize;
        let mut counts = vec![0u16; n_windows * spec.len()];
        for k in 1..frames {
            let rel = video.times_us[k] - t0 - 1;
            let n = (rel / window) as usize;
            let bin = spec.bin_of(rel - n as u64 * window).unwrap_or(0);
            let stack = &mut counts[n * spec.len()..(n + 1) * spec.len()];
            band.frame(&logs[k * pixels..(k + 1) * pixels], (video.times_us[k] - t0) as f64, bin, stack)?;
        }
        for (n, stack) in counts.chunks_exact_mut(spec.len()).enumerate() {
            opts.noise.add(&spec, opts.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ n as u64, stack);
        }
        Ok((counts, spec, n_windows))
    }

    /// Sparse events of the whole video from the reference simulator (the same thresholds).
    pub fn events(&self) -> Result<Vec<Event>, EventError> {
        let (video, pixels) = (&self.video, self.video.width * self.video.height);
        let t0 = video.times_us[0] as f64;
        let mut sim = self.sensor.reference(video.width, &self.logs[..pixels], t0)?;
        let times: Vec<f64> = video.times_us[1..].iter().map(|&t| t as f64).collect();
        let mut events = Vec::new();
        sim.frames(&self.logs[pixels..self.frames * pixels], &times, &mut events)?;
        Ok(events)
    }
}
