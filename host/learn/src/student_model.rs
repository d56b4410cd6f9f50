//! A student as one unit: the networks of [`crate::student`], the observation normalisation their
//! vector inputs use, the scales of the auxiliary distance targets, and the shapes of the data they
//! were built for; saved to and loaded from safetensors (`student.safetensors`, format in
//! `docs/formats.md`).

use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::nn::Module;
use tch::{Device, Tensor};

use crate::checkpoint::Checkpoint;
use crate::error::LearnError;
use crate::normalize::RunningNorm;
use crate::student::{StudentConfig, StudentNets};

/// `format` metadata of a student checkpoint.
pub const FORMAT: &str = "evpilot-student-v1";

/// Clip of the normalised observation values.
const OBS_CLIP: f64 = 10.0;

/// Shapes of the data a student reads and predicts.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StudentShapes {
    /// Event stack height, width, channels.
    pub events_hwc: [usize; 3],
    /// Teacher observation values.
    pub obs_dim: usize,
    /// Values of the three-band camera distance map (D's output).
    pub band_len: usize,
    /// Bins of the gravity-aligned distance map (D_o's output).
    pub distance_bins: usize,
}

/// Divisors that bring the distance targets of D and D_o to about [0, 1].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapScales {
    /// Three-band maps, m.
    pub band_m: f64,
    /// Gravity-aligned maps, m.
    pub distance_m: f64,
}

/// Networks plus everything needed to feed them (see the module docs).
#[derive(Debug)]
pub struct Student {
    /// Network sizes.
    pub cfg: StudentConfig,
    /// Data shapes.
    pub shapes: StudentShapes,
    /// The networks.
    pub nets: StudentNets,
    /// Normalisation of the teacher observation before F̂_S and A.
    pub obs_norm: RunningNorm,
    /// Target scales of the auxiliary decoders.
    pub scales: MapScales,
}

impl Student {
    /// Fresh networks (initialised from LibTorch's generator seeded with `seed`) with the given
    /// normalisation and scales.
    pub fn new(
        cfg: &StudentConfig,
        shapes: StudentShapes,
        obs_norm: RunningNorm,
        scales: MapScales,
        seed: u64,
        device: Device,
    ) -> Result<Self, LearnError> {
        cfg.validate()?;
        if obs_norm.dim() != shapes.obs_dim {
            return Err(LearnError::ObservationSize { policy: obs_norm.dim(), env: shapes.obs_dim });
        }
        let s = &shapes;
        let nets = crate::with_torch_seed(seed, || {
            StudentNets::new(cfg, s.events_hwc[2], s.obs_dim, s.band_len, s.distance_bins, device)
        });
        Ok(Self { cfg: cfg.clone(), shapes, nets, obs_norm, scales })
    }

    /// Normalisation statistics of `obs` rows (`obs_dim` values each).
    pub fn fit_obs_norm(obs: &[f32], obs_dim: usize) -> RunningNorm {
        let mut n = RunningNorm::new(obs_dim, OBS_CLIP);
        n.update(obs);
        n
    }

    /// Normalised observation rows as a `[B, obs_dim]` tensor.
    pub fn obs_tensor(&self, mut rows: Vec<f32>) -> Tensor {
        self.obs_norm.apply_rows(&mut rows);
        let b = (rows.len() / self.shapes.obs_dim) as i64;
        Tensor::from_slice(&rows).view([b, self.shapes.obs_dim as i64]).to_device(self.nets.vs.device())
    }

    /// The approximate student's actions A(F̂_S(o), o) for the observation rows `obs` (`obs_dim`
    /// values each), 4 per row: the policy the online stage rolls out and trains, no events needed.
    pub fn approximate_actions(&self, obs: Vec<f32>) -> Vec<f32> {
        tch::no_grad(|| {
            let o = self.obs_tensor(obs);
            crate::mlp::tensor_to_vec(&self.nets.decoder.forward(&self.nets.approx.forward(&o), &o))
        })
    }

    /// Observation indices of the deployed step's vector input (`evpilot_core::policy`): command in
    /// the body frame (3), previous action (4), then the decoder's state inputs.
    pub fn vector_obs_indices(&self) -> Vec<usize> {
        use evpilot_sim::observation::{CMD_BODY, PREV_ACTION};
        (CMD_BODY..CMD_BODY + 3).chain(PREV_ACTION..PREV_ACTION + 4).chain(self.cfg.state.obs_indices()).collect()
    }

    /// The deployed vector input for observation `obs`.
    pub fn deployed_vector(&self, obs: &[f32]) -> Vec<f32> {
        self.vector_obs_indices().iter().map(|&i| obs[i]).collect()
    }

    /// `(offset, gain, clip)` of each deployed vector value: the observation normalisation
    /// `clip((x − mean) / sqrt(var + 1e-8))` the decoder was trained with.
    pub fn deployed_vector_norm(&self) -> Vec<(f32, f32, f32)> {
        let n = &self.obs_norm;
        let triple = |i: usize| (n.mean[i] as f32, (1.0 / (n.var[i] + 1e-8).sqrt()) as f32, n.clip as f32);
        self.vector_obs_indices().into_iter().map(triple).collect()
    }

    /// The weights, normalisation and shapes as a checkpoint (metadata `format`, `student`, `shapes`,
    /// `scales`).
    pub fn checkpoint(&self) -> Checkpoint {
        let mut c = Checkpoint::default();
        c.put_vars(&self.nets.vs);
        crate::teacher::put_norm(&mut c, "obs_norm", &self.obs_norm);
        let m = &mut c.metadata;
        m.insert("format".into(), FORMAT.into());
        m.insert("student".into(), toml::to_string(&self.cfg).unwrap_or_default());
        m.insert("shapes".into(), serde_json::to_string(&self.shapes).unwrap_or_default());
        m.insert("scales".into(), serde_json::to_string(&self.scales).unwrap_or_default());
        c
    }

    /// Rebuilds a student from [`Student::checkpoint`] output read from `path`.
    pub fn from_checkpoint(c: &Checkpoint, path: &Path, device: Device) -> Result<Self, LearnError> {
        let bad = |why: String| LearnError::Checkpoint { path: path.to_path_buf(), why };
        let format = c.meta(path, "format")?;
        if format != FORMAT {
            return Err(bad(format!("format `{format}`, expected `{FORMAT}` (is this a student checkpoint?)")));
        }
        let cfg: StudentConfig =
            toml::from_str(c.meta(path, "student")?).map_err(|e| bad(format!("student config: {e}")))?;
        let shapes: StudentShapes =
            serde_json::from_str(c.meta(path, "shapes")?).map_err(|e| bad(format!("shapes: {e}")))?;
        let scales: MapScales =
            serde_json::from_str(c.meta(path, "scales")?).map_err(|e| bad(format!("scales: {e}")))?;
        let norm = crate::teacher::get_norm(c, "obs_norm")?;
        let s = Self::new(&cfg, shapes, norm, scales, 0, device)?;
        c.load_vars(&s.nets.vs)?;
        Ok(s)
    }

    /// Loads `student.safetensors` (or a training checkpoint) from `path`.
    pub fn load(path: &Path, device: Device) -> Result<Self, LearnError> {
        Self::from_checkpoint(&Checkpoint::load(path)?, path, device)
    }
}
