//! The real-world auxiliary data of offline training (`[real]`): event stacks paired with three-band
//! distance maps, from M3ED recordings (`source = "m3ed"`, needs the `hdf5` feature) or from the
//! synthetic shifted-domain stand-in (`source = "synthetic"`): our renderer with another camera tilt,
//! contrast threshold and threshold mismatch, other textures and lighting, and sensor noise, flown
//! by the teacher with larger action noise. The stand-in is synthetic and says so in every report;
//! it exists because M3ED cannot be downloaded on every machine. Both load into
//! [`EventSequences`] without simulation labels, so the trainer cannot tell them apart.

use std::path::{Path, PathBuf};

use evpilot_sim::events::camera_rig::{DomainShift, EventCameraConfig};
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, DatasetConfig};
use crate::error::LearnError;
use crate::sequences::EventSequences;

/// The synthetic stand-in: how its camera and world differ from the simulator's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SyntheticReal {
    /// Size of the stand-in dataset (same layout as the simulated one).
    pub dataset: DatasetConfig,
    /// Camera up-tilt, degrees (replaces `sim.camera.tilt_up_deg`).
    pub tilt_up_deg: f64,
    /// Contrast threshold, log units (replaces `sim.camera.contrast`).
    pub contrast: f64,
    /// Per-pixel threshold mismatch σ (replaces `sim.camera.mismatch_sigma`).
    pub mismatch_sigma: f64,
    /// Textures, lighting and sensor noise.
    pub shift: DomainShift,
}

impl Default for SyntheticReal {
    fn default() -> Self {
        Self {
            dataset: DatasetConfig {
                n_envs: 4,
                steps_per_env: 2000,
                shard_steps: 500,
                action_noise_std: 0.15,
                action_noise_tau_s: 0.0,
            },
            tilt_up_deg: 10.0,
            contrast: 0.3,
            mismatch_sigma: 0.03,
            shift: DomainShift {
                texture_scale: 1.7,
                light_gain: 0.7,
                light_gamma: 1.3,
                shot_noise_hz: 1.0,
                leak_noise_hz: 0.1,
            },
        }
    }
}

impl SyntheticReal {
    /// The stand-in camera: the simulator's with this tilt, threshold and mismatch (same resolution,
    /// field of view and binning, so stacks and three-band maps keep their shapes).
    pub fn camera(&self, sim: &EventCameraConfig) -> EventCameraConfig {
        EventCameraConfig {
            tilt_up_deg: self.tilt_up_deg,
            contrast: self.contrast,
            mismatch_sigma: self.mismatch_sigma,
            ..sim.clone()
        }
    }
}

/// The `[real]` section of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "source", rename_all = "snake_case", deny_unknown_fields)]
pub enum RealConfig {
    /// The synthetic shifted-domain stand-in, generated into the run directory.
    Synthetic(SyntheticReal),
    /// M3ED recordings.
    M3ed {
        /// `*_data.h5` files; each needs its `*_depth_gt.h5` beside it.
        files: Vec<PathBuf>,
        /// Control windows read per file, from its start.
        #[serde(default = "default_m3ed_windows")]
        max_windows: usize,
    },
}

fn default_m3ed_windows() -> usize {
    3000
}

impl Default for RealConfig {
    fn default() -> Self {
        Self::Synthetic(SyntheticReal::default())
    }
}

impl RealConfig {
    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), LearnError> {
        match self {
            Self::Synthetic(s) => {
                s.dataset.validate()?;
                s.shift.validate().map_err(|e| LearnError::Hyper {
                    field: "real.shift",
                    value: e.to_string(),
                    allowed: "see the message",
                })?;
                if !(s.contrast.is_finite() && s.contrast > 0.0) {
                    return Err(LearnError::Hyper {
                        field: "real.contrast",
                        value: s.contrast.to_string(),
                        allowed: "> 0",
                    });
                }
                if !(s.mismatch_sigma.is_finite() && s.mismatch_sigma >= 0.0) {
                    return Err(LearnError::Hyper {
                        field: "real.mismatch_sigma",
                        value: s.mismatch_sigma.to_string(),
                        allowed: "≥ 0",
                    });
                }
                Ok(())
            }
            Self::M3ed { files, .. } if files.is_empty() => Err(LearnError::Hyper {
                field: "real.files",
                value: "[]".into(),
                allowed: "at least one M3ED `*_data.h5` file",
            }),
            Self::M3ed { .. } => Ok(()),
        }
    }

    /// A label for reports ("synthetic shifted-domain stand-in" or "M3ED").
    pub fn label(&self) -> &'static str {
        match self {
            Self::Synthetic(_) => "synthetic shifted-domain stand-in (not real data)",
            Self::M3ed { .. } => "M3ED",
        }
    }
}

/// Loads every row of a generated stand-in dataset in `dir` (without simulation labels).
pub fn load_synthetic(dir: &Path) -> Result<EventSequences, LearnError> {
    let ds = Dataset::open(dir)?;
    EventSequences::from_dataset(&ds, &(0..ds.manifest.shards.len()).collect::<Vec<_>>(), false)
}

/// M3ED recordings as event sequences (one episode per file, at most `max_windows` rows each); see
/// [`crate::m3ed`].
#[cfg(feature = "hdf5")]
pub fn load_m3ed(
    files: &[PathBuf],
    camera: &EventCameraConfig,
    control_dt_s: f64,
    max_windows: usize,
) -> Result<EventSequences, LearnError> {
    crate::m3ed::load(files, camera, control_dt_s, max_windows)
}

/// Without the `hdf5` feature there is no HDF5 reader: an error that says how to get one.
#[cfg(not(feature = "hdf5"))]
pub fn load_m3ed(
    files: &[PathBuf],
    _camera: &EventCameraConfig,
    _control_dt_s: f64,
    _max_windows: usize,
) -> Result<EventSequences, LearnError> {
    Err(LearnError::Data {
        path: files.first().cloned().unwrap_or_default(),
        why: "this evpilot was built without the `hdf5` feature: rebuild with `cargo build --release -p evpilot \
              --features hdf5` (needs libhdf5-dev), or use `[real] source = \"synthetic\"`"
            .into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_sources_parse_and_bad_fields_are_named() {
        let m3ed: RealConfig = toml::from_str("source = \"m3ed\"\nfiles = [\"a_data.h5\"]\n").unwrap();
        assert_eq!(m3ed, RealConfig::M3ed { files: vec!["a_data.h5".into()], max_windows: 3000 });
        let synthetic: RealConfig = toml::from_str("source = \"synthetic\"\ncontrast = 0.4\n").unwrap();
        let RealConfig::Synthetic(s) = &synthetic else { panic!("{synthetic:?}") };
        assert_eq!((s.contrast, s.tilt_up_deg), (0.4, 10.0), "unset fields keep the stand-in defaults");
        assert!(toml::from_str::<RealConfig>("source = \"synthetic\"\ncontrst = 0.4\n").is_err());
        let empty = RealConfig::M3ed { files: vec![], max_windows: 1 };
        assert!(empty.validate().unwrap_err().to_string().contains("real.files"));
        let camera = s.camera(&EventCameraConfig::default());
        assert_eq!(
            (camera.width_px, camera.tilt_up_deg, camera.contrast),
            (640, 10.0, 0.4),
            "same sensor, other optics"
        );
    }
}
