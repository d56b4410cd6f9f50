//! Event generation from log-intensity frames: the paper's band generator ([`band`]) that writes event
//! stacks directly, and the ESIM-style reference ([`esim`]) that emits sparse, timestamped events for
//! `evpilot-core`'s accumulator. On continuous inputs both give the same stack.

pub mod band;
pub mod camera_rig;
pub mod convert;
pub mod esim;
mod lanes;
pub mod noise;
mod refractory;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use thiserror::Error;

/// Bad input to an event generator.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum EventError {
    /// A frame buffer has the wrong number of pixels.
    #[error("frame data holds {got} values, expected a multiple of {pixels} (the sensor's pixels)")]
    FrameSize {
        /// Pixels per frame.
        pixels: usize,
        /// Values given.
        got: usize,
    },
    /// A contrast threshold is not finite and positive.
    #[error("contrast threshold {0} must be finite and > 0")]
    Contrast(f64),
    /// A log-intensity value is NaN or infinite.
    #[error("log intensity at pixel {0} is not finite")]
    NonFinite(usize),
    /// The event-stack spec does not match the generator.
    #[error("event stack: {0}")]
    Stack(String),
    /// Malformed input video or timestamps.
    #[error("{0}")]
    Input(String),
}

/// A sensor's contrast thresholds, log units: one for all pixels, or one per pixel (mismatch). The
/// uniform case stores one number, so a generator's memory does not grow by 4 bytes a pixel for it.
#[derive(Clone, Debug, PartialEq)]
pub enum Thresholds {
    /// The same threshold at each of `pixels` pixels.
    Uniform {
        /// Pixels of the sensor.
        pixels: usize,
        /// The threshold, log units.
        contrast: f32,
    },
    /// One threshold per pixel, row-major.
    PerPixel(Vec<f32>),
}

impl Thresholds {
    /// Pixels covered.
    pub fn len(&self) -> usize {
        match self {
            Self::Uniform { pixels, .. } => *pixels,
            Self::PerPixel(c) => c.len(),
        }
    }

    /// Whether no pixel is covered.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The threshold of pixel `p`.
    pub fn at(&self, p: usize) -> f32 {
        match self {
            Self::Uniform { contrast, .. } => *contrast,
            Self::PerPixel(c) => c[p],
        }
    }

    /// Every pixel's threshold (for the ESIM-style reference, which takes slices).
    pub fn to_vec(&self) -> Vec<f32> {
        match self {
            Self::Uniform { pixels, contrast } => vec![*contrast; *pixels],
            Self::PerPixel(c) => c.clone(),
        }
    }

    /// The first threshold that is not finite and positive, if any.
    fn first_invalid(&self) -> Option<f32> {
        match self {
            Self::Uniform { contrast, .. } => Some(*contrast),
            Self::PerPixel(c) => c.iter().copied().find(|c| !(c.is_finite() && *c > 0.0)),
        }
        .filter(|c| !(c.is_finite() && *c > 0.0))
    }
}

/// Contrast thresholds for `pixels` pixels: `contrast` with Gaussian mismatch of standard deviation
/// `mismatch_sigma` (v2e: ~0.03 relative; here absolute, in log units), clamped to ≥ 0.01 as ESIM does;
/// seeded, so the same seed gives the same sensor. Without mismatch they are [`Thresholds::Uniform`].
pub fn pixel_thresholds(
    pixels: usize,
    contrast: f64,
    mismatch_sigma: f64,
    seed: u64,
) -> Result<Thresholds, EventError> {
    if !(contrast.is_finite() && contrast > 0.0) {
        return Err(EventError::Contrast(contrast));
    }
    if mismatch_sigma <= 0.0 {
        return Ok(Thresholds::Uniform { pixels, contrast: contrast as f32 });
    }
    let normal = Normal::new(contrast, mismatch_sigma).map_err(|_| EventError::Contrast(mismatch_sigma))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Ok(Thresholds::PerPixel((0..pixels).map(|_| normal.sample(&mut rng).max(0.01) as f32).collect()))
}

/// A sensor's event model besides its frames: ON and OFF thresholds and the refractory period.
#[derive(Clone, Debug, PartialEq)]
pub struct Sensor {
    /// ON (brightening) thresholds, log units.
    pub on: Thresholds,
    /// OFF (darkening) thresholds, log units; `None`: the ON ones (the paper's symmetric bands).
    pub off: Option<Thresholds>,
    /// Refractory period, µs (0: none): a pixel's event less than this after its last kept event is
    /// dropped, while its reference level still moves (ESIM).
    pub refractory_us: f64,
}

impl From<Thresholds> for Sensor {
    /// Symmetric thresholds, no refractory period.
    fn from(on: Thresholds) -> Self {
        Self { on, off: None, refractory_us: 0.0 }
    }
}

impl Sensor {
    /// A seeded sensor of `pixels` pixels: ON threshold `on`, OFF threshold `off` (`None`: the same
    /// per-pixel thresholds as ON), each with Gaussian mismatch `mismatch_sigma` drawn independently
    /// (as v2e does), and a refractory period.
    pub fn seeded(
        pixels: usize,
        (on, off): (f64, Option<f64>),
        mismatch_sigma: f64,
        refractory_us: f64,
        seed: u64,
    ) -> Result<Self, EventError> {
        let on_thresholds = pixel_thresholds(pixels, on, mismatch_sigma, seed)?;
        let off = match off {
            None => None,
            Some(off) => Some(pixel_thresholds(pixels, off, mismatch_sigma, seed ^ 0x0FF0_0FF0_0FF0_0FF0)?),
        };
        let sensor = Self { on: on_thresholds, off, refractory_us };
        sensor.validate(pixels)?;
        Ok(sensor)
    }

    /// The OFF thresholds (the ON ones when they are not set apart).
    pub fn off(&self) -> &Thresholds {
        self.off.as_ref().unwrap_or(&self.on)
    }

    /// Checks that both thresholds cover `pixels` pixels and are positive, and that the refractory
    /// period is finite and ≥ 0.
    pub fn validate(&self, pixels: usize) -> Result<(), EventError> {
        for c in [&self.on, self.off()] {
            if c.len() != pixels {
                return Err(EventError::FrameSize { pixels, got: c.len() });
            }
            if let Some(c) = c.first_invalid() {
                return Err(EventError::Contrast(f64::from(c)));
            }
        }
        if !(self.refractory_us.is_finite() && self.refractory_us >= 0.0) {
            return Err(EventError::Input(format!(
                "refractory period {} µs must be finite and >= 0",
                self.refractory_us
            )));
        }
        Ok(())
    }

    /// The ESIM-style reference for this sensor, its references at `first_log_frame` (`width` columns)
    /// taken at `t0_us`.
    pub fn reference(
        &self,
        width: usize,
        first_log_frame: &[f32],
        t0_us: f64,
    ) -> Result<esim::EsimReference, EventError> {
        let (on, off) = (self.on.to_vec(), self.off().to_vec());
        esim::EsimReference::new(width, &on, &off, self.refractory_us, first_log_frame, t0_us)
    }
}

/// A seeded synthetic log-intensity video for tests and benchmarks: `pixels` pixels starting uniform in
/// `first_log`, then `frames` frames in which each pixel takes a uniform step in `±step_log`. Returns the
/// first frame and the `frames` frames after it.
pub fn random_walk_video(
    pixels: usize,
    frames: usize,
    first_log: std::ops::Range<f32>,
    step_log: f64,
    seed: u64,
) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let first: Vec<f32> = (0..pixels).map(|_| rng.random_range(first_log.clone())).collect();
    let mut cur = first.clone();
    let mut out = Vec::with_capacity(frames * pixels);
    for _ in 0..frames {
        for v in &mut cur {
            *v += (rng.random_range(-1.0..1.0) * step_log) as f32;
        }
        out.extend_from_slice(&cur);
    }
    (first, out)
}

fn check_frames(pixels: usize, frames: &[f32]) -> Result<usize, EventError> {
    if pixels == 0 || !frames.len().is_multiple_of(pixels) {
        return Err(EventError::FrameSize { pixels, got: frames.len() });
    }
    if let Some(i) = frames.iter().position(|v| !v.is_finite()) {
        return Err(EventError::NonFinite(i % pixels));
    }
    Ok(frames.len() / pixels)
}

#[cfg(test)]
mod tests;
