//! A simulated event camera on one quadrotor: per control step it renders `frames_per_step` frames at
//! poses interpolated along the step's dynamics substeps, feeds their log intensities to the band
//! generator (whose per-pixel state persists across steps), and writes the step's event stack in the
//! `evpilot-core` layout (coordinates divided by `downsample`, `2 × bins` channels). It also gives the
//! three-band camera distance map from the depth of the step's last frame.

use evpilot_core::event_stack::EventStackSpec;
use serde::{Deserialize, Serialize};

use super::band::BandGenerator;
use super::noise::NoiseModel;
use super::{EventError, Sensor};
use crate::dynamics::QuadState;
use crate::error::ConfigError;
use crate::forest::Forest;
use crate::render::camera::Camera;
use crate::render::distance_bands::{bins_per_band, three_band_distance_map};
use crate::render::scene::Scene;
use crate::render::{poses_in_step, render};

/// Floor added to intensities before the logarithm (as ESIM's `log(eps + I)`).
const LOG_EPS: f32 = 1e-3;

/// Settings of the simulated event camera (`[sim.camera]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EventCameraConfig {
    /// Sensor width, px (DVXplorer Micro: 640).
    pub width_px: usize,
    /// Sensor height, px (480).
    pub height_px: usize,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    /// Up-tilt of the optical axis, degrees.
    pub tilt_up_deg: f64,
    /// Optical centre in the body frame (x forward, y left, z up), m; absent: the centre of mass.
    #[serde(skip_serializing_if = "is_origin")]
    pub mount_offset_body_m: [f64; 3],
    /// Integer divisor of event coordinates (paper: 3, 640×480 → 213×160).
    pub downsample: u16,
    /// Temporal bins per control step (channels = 2 × bins).
    pub bins: u16,
    /// Frames rendered per control step (a multiple of `bins`).
    pub frames_per_step: usize,
    /// Contrast threshold, log units.
    pub contrast: f64,
    /// OFF (darkening) threshold, log units; absent: `contrast` (symmetric, the paper's bands).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub contrast_off: Option<f64>,
    /// Per-pixel threshold mismatch σ, log units (0 = none), drawn independently for OFF thresholds
    /// when they are set apart.
    pub mismatch_sigma: f64,
    /// Refractory period, µs; absent: none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refractory_us: Option<f64>,
    /// Bin width of the three-band distance map, degrees (the teacher's 11.25°).
    pub band_bin_deg: f64,
    /// Range cap of the three-band distance map, m.
    pub band_range_m: f64,
}

/// Whether a mounting offset is zero (then it is left out of the resolved config, whose hash it would
/// otherwise change for runs that never set it).
fn is_origin(offset: &[f64; 3]) -> bool {
    offset.iter().all(|&v| v == 0.0)
}

impl Default for EventCameraConfig {
    fn default() -> Self {
        Self {
            width_px: 640,
            height_px: 480,
            hfov_deg: 90.0,
            tilt_up_deg: 0.0,
            mount_offset_body_m: [0.0; 3],
            downsample: 3,
            bins: 2,
            frames_per_step: 8,
            contrast: 0.2,
            contrast_off: None,
            mismatch_sigma: 0.0,
            refractory_us: None,
            band_bin_deg: 11.25,
            band_range_m: 10.0,
        }
    }
}

impl EventCameraConfig {
    /// The pinhole camera.
    pub fn camera(&self) -> Camera {
        Camera::new(self.width_px, self.height_px, self.hfov_deg, self.tilt_up_deg, self.mount_offset_body_m)
    }

    /// The event-stack spec of one control step of `control_dt_s`.
    pub fn spec(&self, control_dt_s: f64) -> EventStackSpec {
        EventStackSpec {
            sensor_width: self.width_px as u16,
            sensor_height: self.height_px as u16,
            downsample: self.downsample,
            bins: self.bins,
            window_us: (control_dt_s * 1e6).round() as u32,
        }
    }

    /// Values of the three-band distance map (3 × bins per band).
    pub fn band_map_len(&self) -> usize {
        3 * bins_per_band(&self.camera(), self.band_bin_deg)
    }

    /// Checks ranges; errors name the field (`sim.camera.<field>`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let oor = ConfigError::out_of_range;
        for (field, v) in [("sim.camera.width_px", self.width_px), ("sim.camera.height_px", self.height_px)] {
            if !(8..=4096).contains(&v) {
                return Err(oor(field, v as f64, "8 ..= 4096"));
            }
        }
        if let Some(&v) = self.mount_offset_body_m.iter().find(|v| !(v.is_finite() && v.abs() <= 1.0)) {
            return Err(oor("sim.camera.mount_offset_body_m", v, "[-1, 1] per axis"));
        }
        if !(self.hfov_deg > 1.0 && self.hfov_deg < 179.0) {
            return Err(oor("sim.camera.hfov_deg", self.hfov_deg, "(1, 179)"));
        }
        if self.downsample == 0 || usize::from(self.downsample) > self.width_px.min(self.height_px) {
            return Err(oor("sim.camera.downsample", f64::from(self.downsample), "1 ..= min(width_px, height_px)"));
        }
        if self.bins == 0 {
            return Err(oor("sim.camera.bins", 0.0, ">= 1"));
        }
        if self.frames_per_step == 0 || !self.frames_per_step.is_multiple_of(usize::from(self.bins)) {
            return Err(oor("sim.camera.frames_per_step", self.frames_per_step as f64, "a positive multiple of bins"));
        }
        if !(self.contrast.is_finite() && self.contrast > 0.0) {
            return Err(oor("sim.camera.contrast", self.contrast, "> 0"));
        }
        if let Some(c) = self.contrast_off
            && !(c.is_finite() && c > 0.0)
        {
            return Err(oor("sim.camera.contrast_off", c, "> 0"));
        }
        for (field, v) in [
            ("sim.camera.mismatch_sigma", self.mismatch_sigma),
            ("sim.camera.refractory_us", self.refractory_us.unwrap_or(0.0)),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(oor(field, v, ">= 0"));
            }
        }
        if self.band_map_len() == 0 {
            return Err(oor("sim.camera.band_bin_deg", self.band_bin_deg, "at least one bin inside the field of view"));
        }
        if !(self.band_range_m.is_finite() && self.band_range_m > 0.0) {
            return Err(oor("sim.camera.band_range_m", self.band_range_m, "> 0"));
        }
        Ok(())
    }
}

/// A deliberate change of appearance and sensor against the simulator's camera, for a synthetic
/// "real-world" domain: texture frequency, lighting (`I' = gain · I^gamma`, clipped to [0, 1]) and
/// v2e-style sensor noise. The default changes nothing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DomainShift {
    /// Spatial frequency multiplier of the bark and ground textures.
    pub texture_scale: f64,
    /// Lighting gain.
    pub light_gain: f64,
    /// Lighting gamma.
    pub light_gamma: f64,
    /// Shot-noise events per pixel per second (half ON, half OFF).
    pub shot_noise_hz: f64,
    /// Leak (ON) events per pixel per second.
    pub leak_noise_hz: f64,
}

impl Default for DomainShift {
    fn default() -> Self {
        Self { texture_scale: 1.0, light_gain: 1.0, light_gamma: 1.0, shot_noise_hz: 0.0, leak_noise_hz: 0.0 }
    }
}

impl DomainShift {
    /// Checks ranges; errors name the field (`real.shift.<field>`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (field, v) in [
            ("real.shift.texture_scale", self.texture_scale),
            ("real.shift.light_gain", self.light_gain),
            ("real.shift.light_gamma", self.light_gamma),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ConfigError::out_of_range(field, v, "> 0"));
            }
        }
        for (field, v) in
            [("real.shift.shot_noise_hz", self.shot_noise_hz), ("real.shift.leak_noise_hz", self.leak_noise_hz)]
        {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ConfigError::out_of_range(field, v, ">= 0"));
            }
        }
        Ok(())
    }

    fn light(&self, i: f32) -> f32 {
        if self.light_gain == 1.0 && self.light_gamma == 1.0 {
            return i;
        }
        (self.light_gain as f32 * i.powf(self.light_gamma as f32)).clamp(0.0, 1.0)
    }
}

/// One event camera flying with one quadrotor (see the module docs).
#[derive(Clone, Debug)]
pub struct EventCamera {
    cfg: EventCameraConfig,
    shift: DomainShift,
    noise: NoiseModel,
    seed: u64,
    windows: u64,
    camera: Camera,
    scene: Scene,
    spec: EventStackSpec,
    band: BandGenerator,
    img: Vec<f32>,
    depth: Vec<f32>,
    log_frames: Vec<f32>,
}

impl EventCamera {
    /// A camera in `forest`, its band references set by a frame rendered at `quad`; `seed` picks the
    /// pixel threshold mismatch and the scene textures.
    pub fn new(
        cfg: &EventCameraConfig,
        control_dt_s: f64,
        forest: &Forest,
        quad: &QuadState<f64>,
        seed: u64,
    ) -> Result<Self, EventError> {
        Self::shifted(cfg, DomainShift::default(), control_dt_s, forest, quad, seed)
    }

    /// [`EventCamera::new`] seeing the world through `shift`.
    pub fn shifted(
        cfg: &EventCameraConfig,
        shift: DomainShift,
        control_dt_s: f64,
        forest: &Forest,
        quad: &QuadState<f64>,
        seed: u64,
    ) -> Result<Self, EventError> {
        cfg.validate().map_err(|e| EventError::Input(e.to_string()))?;
        shift.validate().map_err(|e| EventError::Input(e.to_string()))?;
        let camera = cfg.camera();
        let mut scene = Scene::new(forest, 4.0, 150.0, seed);
        scene.texture_scale = shift.texture_scale;
        let pixels = camera.width * camera.height;
        let mut img = vec![0.0f32; pixels];
        let mut depth = vec![0.0f32; pixels];
        render(&camera, &scene, quad, &mut img, Some(&mut depth));
        let first: Vec<f32> = img.iter().map(|&i| (LOG_EPS + shift.light(i)).ln()).collect();
        let spec = cfg.spec(control_dt_s);
        let contrast = (cfg.contrast, cfg.contrast_off);
        let sensor = Sensor::seeded(pixels, contrast, cfg.mismatch_sigma, cfg.refractory_us.unwrap_or(0.0), seed)?;
        let band = BandGenerator::new(spec, sensor, &first)?;
        Ok(Self {
            cfg: cfg.clone(),
            shift,
            noise: NoiseModel { shot_rate_hz: shift.shot_noise_hz, leak_rate_hz: shift.leak_noise_hz },
            seed,
            windows: 0,
            camera,
            scene,
            spec,
            band,
            img,
            depth,
            log_frames: Vec::with_capacity(cfg.frames_per_step * pixels),
        })
    }

    /// The event-stack spec of one step.
    pub fn spec(&self) -> EventStackSpec {
        self.spec
    }

    /// Renders the step that started at `before` and went through `substeps`, writing its events into
    /// `counts` (`spec().len()`, cleared first).
    pub fn step(
        &mut self,
        before: &QuadState<f64>,
        substeps: &[QuadState<f64>],
        counts: &mut [u16],
    ) -> Result<(), EventError> {
        let poses = poses_in_step(before, substeps, self.cfg.frames_per_step);
        self.log_frames.clear();
        let last = poses.len() - 1;
        for (k, pose) in poses.iter().enumerate() {
            let depth = (k == last).then_some(self.depth.as_mut_slice());
            render(&self.camera, &self.scene, pose, &mut self.img, depth);
            let shift = &self.shift;
            self.log_frames.extend(self.img.iter().map(|&i| (LOG_EPS + shift.light(i)).ln()));
        }
        self.band.window(&self.log_frames, counts)?;
        self.windows += 1;
        let noise_seed = self.seed ^ self.windows.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        self.noise.add(&self.spec, noise_seed, counts);
        Ok(())
    }

    /// The three-band camera distance map of the latest frame into `out` (`band_map_len()` values).
    pub fn band_map(&self, out: &mut [f32]) -> Result<(), EventError> {
        let range = self.cfg.band_range_m as f32;
        three_band_distance_map(&self.camera, &self.depth, self.cfg.band_bin_deg, range, out)
            .map_err(|e| EventError::Input(e.to_string()))
    }

    /// The latest rendered intensity frame (`width × height`, in [0, 1]).
    pub fn frame(&self) -> &[f32] {
        &self.img
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::env::{Env, EnvModel, Scenario};
    use crate::forest::Tree;

    #[test]
    fn options_left_unset_stay_out_of_the_resolved_config() {
        // Run identities hash the resolved config: options added later must not change it when unset.
        let unset = toml::to_string(&EventCameraConfig::default()).unwrap();
        for key in ["contrast_off", "refractory_us", "mount_offset_body_m"] {
            assert!(!unset.contains(key), "{key} in {unset}");
        }
        let set = EventCameraConfig {
            contrast_off: Some(0.3),
            refractory_us: Some(100.0),
            mount_offset_body_m: [0.1, 0.0, 0.02],
            ..EventCameraConfig::default()
        };
        let text = toml::to_string(&set).unwrap();
        assert_eq!(toml::from_str::<EventCameraConfig>(&text).unwrap(), set);
        assert!(EventCameraConfig { mount_offset_body_m: [2.0, 0.0, 0.0], ..set.clone() }.validate().is_err());
        assert!(EventCameraConfig { contrast_off: Some(0.0), ..set.clone() }.validate().is_err());
        assert!(EventCameraConfig { refractory_us: Some(-1.0), ..set }.validate().is_err());
    }

    fn small() -> EventCameraConfig {
        EventCameraConfig { width_px: 96, height_px: 72, frames_per_step: 4, ..Default::default() }
    }

    #[test]
    fn a_turning_camera_sees_events_and_a_still_one_none() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let [x, y, _] = model.start_position();
        let trees = vec![Tree { x_m: x + 6.0, y_m: y + 0.5, radius_m: 0.4 }];
        let forest = Forest::from_trees(&model.cfg.world, trees);
        let scenario = Scenario {
            forest: forest.clone(),
            start_pos_world_m: model.start_position(),
            command_world_mps: [5.0, 0.0, 0.0],
        };
        let mut env = Env::new(model.clone(), scenario);
        let cfg = small();
        let mut cam = EventCamera::new(&cfg, model.quad.control_dt_s, &forest, env.quad(), 3).unwrap();
        let mut counts = vec![0u16; cam.spec().len()];
        let mut band_map = vec![0.0f32; cfg.band_map_len()];
        let mut substeps = Vec::new();
        // Hovering: the image does not change, so no events.
        let before = *env.quad();
        env.step_recording(model.hover_action(), &mut substeps).unwrap();
        cam.step(&before, &substeps, &mut counts).unwrap();
        cam.band_map(&mut band_map).unwrap();
        let hover_events: u64 = counts.iter().map(|&c| u64::from(c)).sum();
        // The tree 6 m ahead shows in the middle band's central bins.
        let n = cfg.band_map_len() / 3;
        let mid = &band_map[n..2 * n];
        assert!(mid.iter().any(|&d| (5.0..6.5).contains(&d)), "{mid:?}");
        // Yawing: the tree edges sweep across the image.
        let mut yaw = model.hover_action();
        yaw[3] = 0.8;
        let mut moving_events = 0u64;
        for _ in 0..3 {
            let before = *env.quad();
            substeps.clear();
            env.step_recording(yaw, &mut substeps).unwrap();
            cam.step(&before, &substeps, &mut counts).unwrap();
            moving_events += counts.iter().map(|&c| u64::from(c)).sum::<u64>();
        }
        assert!(hover_events < 20, "{hover_events} events while hovering");
        assert!(moving_events > 200, "{moving_events} events while yawing");
        assert_eq!(cam.spec().width(), 32);
    }

    #[test]
    fn a_shifted_camera_sees_the_same_scene_differently_and_adds_noise() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let scenario = Scenario::training_from_seed(&model, 4);
        let forest = scenario.forest.clone();
        let mut env = Env::new(model.clone(), scenario);
        let (cfg, dt) = (small(), model.quad.control_dt_s);
        let noisy = DomainShift { texture_scale: 2.0, light_gain: 0.6, shot_noise_hz: 2.0, ..Default::default() };
        let mut plain = EventCamera::new(&cfg, dt, &forest, env.quad(), 3).unwrap();
        let mut shifted = EventCamera::shifted(&cfg, noisy, dt, &forest, env.quad(), 3).unwrap();
        let (mut a, mut b) = (vec![0u16; plain.spec().len()], vec![0u16; plain.spec().len()]);
        let (mut map_a, mut map_b) = (vec![0.0; cfg.band_map_len()], vec![0.0; cfg.band_map_len()]);
        let before = *env.quad();
        let mut substeps = Vec::new();
        env.step_recording(model.hover_action(), &mut substeps).unwrap();
        plain.step(&before, &substeps, &mut a).unwrap();
        shifted.step(&before, &substeps, &mut b).unwrap();
        plain.band_map(&mut map_a).unwrap();
        shifted.band_map(&mut map_b).unwrap();
        assert_eq!(map_a, map_b, "the geometry, hence the distance labels, are the same");
        assert_ne!(plain.frame(), shifted.frame(), "the textures differ");
        let total = |c: &[u16]| c.iter().map(|&v| u64::from(v)).sum::<u64>();
        // Hovering gives (almost) no signal events; 2 Hz shot noise over 96 × 72 px in 20 ms ≈ 276.
        assert!(total(&a) < 20 && (180..380).contains(&total(&b)), "{} vs {}", total(&a), total(&b));
        assert!(noisy.validate().is_ok());
        let bad = DomainShift { light_gamma: 0.0, ..noisy };
        assert!(bad.validate().unwrap_err().to_string().contains("real.shift.light_gamma"));
    }

    #[test]
    fn bad_settings_name_the_field() {
        let cfg = EventCameraConfig { frames_per_step: 3, bins: 2, ..small() };
        assert!(cfg.validate().unwrap_err().to_string().contains("sim.camera.frames_per_step"));
    }
}
