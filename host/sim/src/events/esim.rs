//! ESIM-style reference event simulator (after `rpg_esim`'s `event_simulator.cpp`): per pixel a
//! reference log level; for each pair of frames, every crossing of the reference ± C between them
//! emits an event with its time linearly interpolated between the frames, and moves the reference by
//! C. Events closer than the refractory period to the pixel's last event are dropped, but the
//! reference still moves (as in ESIM). Positive and negative thresholds may differ.
//!
//! Timestamps are whole µs: stamp `n` stands for the interval `(n, n + 1]`, the frames' own convention
//! (the crossings in `(t_prev, t]` belong to the frame at `t`), so a level reached exactly at a frame
//! time stays in that frame's window and bin, as the band generator counts it.
//!
//! It outputs sparse `(x, y, t, p)` events, which `evpilot-core`'s accumulator turns into stacks: the
//! slow, memory-hungry path the band generator is checked against.

use evpilot_core::event_stack::Event;

use super::{EventError, check_frames};

/// Reference simulator state for one sensor; thresholds are `f32`, like the band generator's.
#[derive(Clone, Debug)]
pub struct EsimReference {
    width: usize,
    contrast_pos: Vec<f64>,
    contrast_neg: Vec<f64>,
    refractory_us: f64,
    reference_log: Vec<f64>,
    last_log: Vec<f64>,
    last_event_us: Vec<f64>,
    last_frame_us: f64,
}

impl EsimReference {
    /// A simulator whose references are `first_log_frame` (`width` columns) taken at `t0_us`.
    pub fn new(
        width: usize,
        contrast_pos: &[f32],
        contrast_neg: &[f32],
        refractory_us: f64,
        first_log_frame: &[f32],
        t0_us: f64,
    ) -> Result<Self, EventError> {
        let pixels = first_log_frame.len();
        if width == 0 || check_frames(pixels, first_log_frame)? != 1 || !pixels.is_multiple_of(width) {
            return Err(EventError::FrameSize { pixels: width, got: pixels });
        }
        for &c in contrast_pos.iter().chain(contrast_neg) {
            if !(c.is_finite() && c > 0.0) {
                return Err(EventError::Contrast(f64::from(c)));
            }
        }
        if contrast_pos.len() != pixels || contrast_neg.len() != pixels {
            return Err(EventError::FrameSize { pixels, got: contrast_pos.len().min(contrast_neg.len()) });
        }
        let first: Vec<f64> = first_log_frame.iter().map(|&l| f64::from(l)).collect();
        Ok(Self {
            width,
            contrast_pos: contrast_pos.iter().map(|&c| f64::from(c)).collect(),
            contrast_neg: contrast_neg.iter().map(|&c| f64::from(c)).collect(),
            refractory_us,
            reference_log: first.clone(),
            last_log: first,
            last_event_us: vec![f64::NEG_INFINITY; pixels],
            last_frame_us: t0_us,
        })
    }

    /// Processes `log_frames` (`K` frames, the `k`-th at `frame_times_us[k]`), appending events to `out`
    /// in frame order (per frame, by pixel, then by time).
    pub fn frames(
        &mut self,
        log_frames: &[f32],
        frame_times_us: &[f64],
        out: &mut Vec<Event>,
    ) -> Result<(), EventError> {
        let pixels = self.reference_log.len();
        let k = check_frames(pixels, log_frames)?;
        if frame_times_us.len() != k {
            return Err(EventError::FrameSize { pixels: k, got: frame_times_us.len() });
        }
        for (frame, &t_us) in log_frames.chunks_exact(pixels).zip(frame_times_us) {
            let t_prev = self.last_frame_us;
            let dt = t_us - t_prev;
            for (p, &l) in frame.iter().enumerate() {
                let (prev, now) = (self.last_log[p], f64::from(l));
                if now != prev {
                    let positive = now > prev;
                    let (sign, c) = if positive { (1.0, self.contrast_pos[p]) } else { (-1.0, self.contrast_neg[p]) };
                    loop {
                        let cross = self.reference_log[p] + sign * c;
                        let inside = if positive { cross > prev && cross <= now } else { cross < prev && cross >= now };
                        if !inside {
                            break;
                        }
                        let t_event = t_prev + (cross - prev) / (now - prev) * dt;
                        if t_event - self.last_event_us[p] >= self.refractory_us {
                            out.push(Event {
                                x: (p % self.width) as u16,
                                y: (p / self.width) as u16,
                                t_us: (t_event.ceil() - 1.0).max(t_prev.floor()) as u64,
                                positive,
                            });
                            self.last_event_us[p] = t_event;
                        }
                        self.reference_log[p] = cross;
                    }
                }
                self.last_log[p] = now;
            }
            self.last_frame_us = t_us;
        }
        Ok(())
    }
}
