//! The offline event dataset (`evpilot dataset`, the paper's "render once" step).
//!
//! The teacher flies `n_envs` environments for `steps_per_env` control steps each, with small Gaussian
//! perturbations of its actions ([`crate::action_noise`]); the event camera
//! (`evpilot_sim::events::camera_rig`) renders every step. Row `t` of an episode holds what a
//! student sees and learns at time `t`: the event stack of the control window that ended at `t`
//! (zeros at an episode's first step), the teacher observation, the
//! teacher's clean action (the label), the perturbed action that was flown, the gravity-aligned
//! distance map and the three-band camera distance map at `t`.
//!
//! Shards: shard `(env e, chunk c)` holds `shard_steps` consecutive steps of env `e`, starting a fresh
//! episode drawn from `(seed, e, c)`; episodes that end start new ones inside the shard. Every shard is
//! therefore reproducible on its own, so an interrupted run regenerates only the shards its manifest
//! lacks. Shards are `.npz` files (deflate-compressed `.npy` members, readable with `numpy.load`),
//! written to a temporary name and renamed; the manifest records each shard's size and CRC-32, and
//! reading a shard checks both. Format: `docs/formats.md`.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use evpilot_sim::events::camera_rig::{DomainShift, EventCamera};
use evpilot_sim::{Env, EnvModel, Scenario};
use npyz::WriterBuilder;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::action_noise::ActionNoise;
use crate::checkpoint::write_atomic;
use crate::error::LearnError;
use crate::teacher::TeacherPolicy;

/// `format` of the manifest.
pub const FORMAT: &str = "evpilot-dataset-v1";

/// The `[dataset]` section of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DatasetConfig {
    /// Parallel environments (paper: 25).
    pub n_envs: usize,
    /// Control steps per environment (paper: 40,000).
    pub steps_per_env: usize,
    /// Steps per shard.
    pub shard_steps: usize,
    /// Stationary standard deviation of the Gaussian perturbation of the teacher's normalised actions.
    pub action_noise_std: f64,
    /// Correlation time of that perturbation, s (0: independent draws every step; see
    /// [`crate::action_noise`]).
    pub action_noise_tau_s: f64,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        Self { n_envs: 25, steps_per_env: 40_000, shard_steps: 500, action_noise_std: 0.05, action_noise_tau_s: 0.0 }
    }
}

impl DatasetConfig {
    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), LearnError> {
        let bad = |field, value: String, allowed| Err(LearnError::Hyper { field, value, allowed });
        if self.n_envs == 0 {
            return bad("dataset.n_envs", self.n_envs.to_string(), "≥ 1");
        }
        if self.steps_per_env == 0 {
            return bad("dataset.steps_per_env", self.steps_per_env.to_string(), "≥ 1");
        }
        if self.shard_steps == 0 {
            return bad("dataset.shard_steps", self.shard_steps.to_string(), "≥ 1");
        }
        if !(self.action_noise_std.is_finite() && self.action_noise_std >= 0.0) {
            return bad("dataset.action_noise_std", self.action_noise_std.to_string(), "≥ 0");
        }
        if !(self.action_noise_tau_s.is_finite() && self.action_noise_tau_s >= 0.0) {
            return bad("dataset.action_noise_tau_s", self.action_noise_tau_s.to_string(), "≥ 0");
        }
        Ok(())
    }

    /// Chunks per environment.
    pub fn chunks_per_env(&self) -> usize {
        self.steps_per_env.div_ceil(self.shard_steps)
    }
}

/// Shapes shared by every shard.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shapes {
    /// Event stack height, width, channels (HWC, u16 counts).
    pub events_hwc: [usize; 3],
    /// Teacher observation values.
    pub obs_dim: usize,
    /// Gravity-aligned distance-map bins.
    pub distance_bins: usize,
    /// Three-band map values (3 × bins per band).
    pub band_map_len: usize,
}

/// One shard's entry in the manifest.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// File name inside the dataset directory.
    pub file: String,
    /// Environment index.
    pub env: usize,
    /// Chunk index within the environment.
    pub chunk: usize,
    /// Rows.
    pub steps: usize,
    /// Episodes that start in the shard.
    pub episodes: usize,
    /// File size, bytes.
    pub bytes: u64,
    /// CRC-32 (ISO-HDLC) of the file.
    pub crc32: u32,
}

/// `manifest.json` of a dataset directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`FORMAT`].
    pub format: String,
    /// Hash of the run config the dataset was made for.
    pub config_hash: String,
    /// Generation settings.
    pub config: DatasetConfig,
    /// Array shapes.
    pub shapes: Shapes,
    /// Finished shards, sorted by (env, chunk).
    pub shards: Vec<ShardEntry>,
}

impl Manifest {
    /// Rows over all shards.
    pub fn total_steps(&self) -> usize {
        self.shards.iter().map(|s| s.steps).sum()
    }

    /// Reads `dir/manifest.json`.
    pub fn read(dir: &Path) -> Result<Self, LearnError> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|source| LearnError::Io { path: path.clone(), source })?;
        let m: Self = serde_json::from_str(&text).map_err(|e| corrupt(&path, format!("unreadable manifest: {e}")))?;
        if m.format != FORMAT {
            return Err(corrupt(&path, format!("format `{}`, expected `{FORMAT}`", m.format)));
        }
        Ok(m)
    }

    fn write(&self, dir: &Path) -> Result<(), LearnError> {
        let json = serde_json::to_string_pretty(self).map_err(|e| corrupt(dir, e.to_string()))?;
        write_atomic(&dir.join("manifest.json"), json.as_bytes())
    }
}

/// The rows of one shard, flat and row-major.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Shard {
    /// Event stacks, `steps × H × W × C`.
    pub events: Vec<u16>,
    /// Teacher observations, `steps × obs_dim`.
    pub obs: Vec<f32>,
    /// Teacher (clean) actions, `steps × 4`.
    pub action: Vec<f32>,
    /// Flown (perturbed) actions, `steps × 4`.
    pub applied_action: Vec<f32>,
    /// Gravity-aligned distance maps, `steps × distance_bins`, m.
    pub distance_map: Vec<f32>,
    /// Three-band camera distance maps, `steps × band_map_len`, m.
    pub band_map: Vec<f32>,
    /// Episode index within the shard.
    pub episode: Vec<u32>,
    /// Step index within the episode.
    pub step: Vec<u32>,
}

impl Shard {
    /// Rows.
    pub fn len(&self) -> usize {
        self.episode.len()
    }

    /// Whether it has no rows.
    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }
}

fn corrupt(path: &Path, why: String) -> LearnError {
    LearnError::Data { path: path.to_path_buf(), why }
}

const CRC32: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// Encodes a shard as `.npz` bytes.
fn encode(shard: &Shard, shapes: &Shapes) -> Result<Vec<u8>, String> {
    let n = shard.len() as u64;
    let [h, w, c] = shapes.events_hwc.map(|v| v as u64);
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    // A fixed entry time (1980-01-01, the zip epoch): the same data gives the same bytes whenever it
    // is written (a dependency may turn on zip's `time` feature, which stamps entries with now).
    let opts = zip::write::FileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .last_modified_time(zip::DateTime::default());
    macro_rules! member {
        ($name:expr, $shape:expr, $data:expr) => {{
            zip.start_file(format!("{}.npy", $name), opts).map_err(|e| e.to_string())?;
            // npyz writes element by element, and every write into flate2's encoder zeroes its
            // 32 KiB buffer: buffered, the encoder sees 64 KiB at a time.
            let mut buf = std::io::BufWriter::with_capacity(1 << 16, &mut zip);
            let mut wr = npyz::WriteOptions::new()
                .default_dtype()
                .shape(&$shape)
                .writer(&mut buf)
                .begin_nd()
                .map_err(|e| e.to_string())?;
            wr.extend($data.iter().copied()).map_err(|e| e.to_string())?;
            wr.finish().map_err(|e| e.to_string())?;
            std::io::Write::flush(&mut buf).map_err(|e| e.to_string())?;
        }};
    }
    member!("events", [n, h, w, c], shard.events);
    member!("obs", [n, shapes.obs_dim as u64], shard.obs);
    member!("action", [n, 4], shard.action);
    member!("applied_action", [n, 4], shard.applied_action);
    member!("distance_map", [n, shapes.distance_bins as u64], shard.distance_map);
    member!("band_map", [n, shapes.band_map_len as u64], shard.band_map);
    member!("episode", [n], shard.episode);
    member!("step", [n], shard.step);
    let cursor = zip.finish().map_err(|e| e.to_string())?;
    Ok(cursor.into_inner())
}

type Npz<'a> = zip::ZipArchive<std::io::Cursor<&'a [u8]>>;

/// Reads member `name` of an `.npz`, checking that its shape is `[n, row…]`; returns `n` and the data.
fn member<T: npyz::Deserialize>(zip: &mut Npz<'_>, name: &str, row: &[u64]) -> Result<(u64, Vec<T>), String> {
    let mut raw = Vec::new();
    zip.by_name(&format!("{name}.npy"))
        .map_err(|e| format!("{name}: {e}"))?
        .read_to_end(&mut raw)
        .map_err(|e| e.to_string())?;
    let npy = npyz::NpyFile::new(&raw[..]).map_err(|e| format!("{name}: {e}"))?;
    let shape = npy.shape().to_vec();
    if shape.len() != row.len() + 1 || shape[1..] != *row {
        return Err(format!("{name}: shape {shape:?}, expected [n, {row:?}]"));
    }
    Ok((shape[0], npy.into_vec::<T>().map_err(|e| format!("{name}: {e}"))?))
}

/// Decodes only the observation and teacher-action members of `.npz` bytes.
fn decode_labels(bytes: &[u8], shapes: &Shapes) -> Result<(Vec<f32>, Vec<f32>), String> {
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes)).map_err(|e| e.to_string())?;
    let (n_obs, obs) = member::<f32>(&mut zip, "obs", &[shapes.obs_dim as u64])?;
    let (n_act, action) = member::<f32>(&mut zip, "action", &[4])?;
    if n_obs != n_act {
        return Err(format!("obs has {n_obs} rows, action {n_act}"));
    }
    Ok((obs, action))
}

/// Decodes `.npz` bytes, checking every member's shape against `shapes`.
fn decode(bytes: &[u8], shapes: &Shapes) -> Result<Shard, String> {
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes)).map_err(|e| e.to_string())?;
    let [h, w, c] = shapes.events_hwc.map(|v| v as u64);
    let (n, events) = member::<u16>(&mut zip, "events", &[h, w, c])?;
    let parts = (
        member::<f32>(&mut zip, "obs", &[shapes.obs_dim as u64])?,
        member::<f32>(&mut zip, "action", &[4])?,
        member::<f32>(&mut zip, "applied_action", &[4])?,
        member::<f32>(&mut zip, "distance_map", &[shapes.distance_bins as u64])?,
        member::<f32>(&mut zip, "band_map", &[shapes.band_map_len as u64])?,
        member::<u32>(&mut zip, "episode", &[])?,
        member::<u32>(&mut zip, "step", &[])?,
    );
    let rows = [parts.0.0, parts.1.0, parts.2.0, parts.3.0, parts.4.0, parts.5.0, parts.6.0];
    if rows.iter().any(|&r| r != n) {
        return Err(format!("members disagree on the row count: {n} events rows vs {rows:?}"));
    }
    Ok(Shard {
        events,
        obs: parts.0.1,
        action: parts.1.1,
        applied_action: parts.2.1,
        distance_map: parts.3.1,
        band_map: parts.4.1,
        episode: parts.5.1,
        step: parts.6.1,
    })
}

/// A dataset directory opened for reading.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// The directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
}

impl Dataset {
    /// Opens `dir` (reads the manifest).
    pub fn open(dir: &Path) -> Result<Self, LearnError> {
        Ok(Self { dir: dir.to_path_buf(), manifest: Manifest::read(dir)? })
    }

    /// Reads shard `i` of the manifest, checking its size, CRC-32 and shapes.
    pub fn shard(&self, i: usize) -> Result<Shard, LearnError> {
        let (path, bytes) = self.checked_bytes(i)?;
        let entry = &self.manifest.shards[i];
        let shard =
            decode(&bytes, &self.manifest.shapes).map_err(|why| corrupt(&path, format!("corrupted shard: {why}")))?;
        if shard.len() != entry.steps {
            return Err(corrupt(&path, format!("{} rows, the manifest says {}", shard.len(), entry.steps)));
        }
        Ok(shard)
    }

    /// The teacher observations and actions of shard `i` (`steps × obs_dim`, `steps × 4`), without
    /// decompressing its event stacks.
    pub fn labels(&self, i: usize) -> Result<(Vec<f32>, Vec<f32>), LearnError> {
        let (path, bytes) = self.checked_bytes(i)?;
        let (obs, action) = decode_labels(&bytes, &self.manifest.shapes)
            .map_err(|why| corrupt(&path, format!("corrupted shard: {why}")))?;
        if action.len() != 4 * self.manifest.shards[i].steps {
            return Err(corrupt(
                &path,
                format!("{} rows, the manifest says {}", action.len() / 4, self.manifest.shards[i].steps),
            ));
        }
        Ok((obs, action))
    }

    /// The bytes of shard `i` after checking its size and CRC-32 against the manifest.
    fn checked_bytes(&self, i: usize) -> Result<(PathBuf, Vec<u8>), LearnError> {
        let entry = &self.manifest.shards[i];
        let path = self.dir.join(&entry.file);
        let bytes = std::fs::read(&path).map_err(|source| LearnError::Io { path: path.clone(), source })?;
        if bytes.len() as u64 != entry.bytes || CRC32.checksum(&bytes) != entry.crc32 {
            return Err(corrupt(
                &path,
                format!(
                    "corrupted shard: {} bytes with CRC-32 {:08x}, the manifest says {} bytes, {:08x}; delete it and run `evpilot dataset` again to regenerate it",
                    bytes.len(),
                    CRC32.checksum(&bytes),
                    entry.bytes,
                    entry.crc32
                ),
            ));
        }
        Ok((path, bytes))
    }
}

/// What a generation run did.
#[derive(Clone, Debug, PartialEq)]
pub struct GenerateReport {
    /// Shards written by this run.
    pub written: usize,
    /// Shards found finished and kept.
    pub kept: usize,
    /// Rows written by this run.
    pub steps_written: usize,
    /// Total bytes of the dataset's shards.
    pub bytes: u64,
}

/// The shapes the dataset of `model` has.
pub fn shapes_of(model: &EnvModel) -> Shapes {
    let spec = model.cfg.camera.spec(model.quad.control_dt_s);
    Shapes {
        events_hwc: [spec.height(), spec.width(), spec.channels()],
        obs_dim: model.obs_dim(),
        distance_bins: model.cfg.sensor.n_bins,
        band_map_len: model.cfg.camera.band_map_len(),
    }
}

/// Generates (or completes) the dataset in `dir`, the camera seeing the world through `shift` (the
/// default for the simulated dataset); `on_shard` is called after each shard with its rows.
#[allow(clippy::too_many_arguments)]
pub fn generate(
    model: &EnvModel,
    teacher: &TeacherPolicy,
    cfg: &DatasetConfig,
    shift: DomainShift,
    seed: u64,
    config_hash: &str,
    dir: &Path,
    on_shard: &(dyn Fn(usize) + Sync),
) -> Result<GenerateReport, LearnError> {
    cfg.validate()?;
    teacher.check_obs_dim(model.obs_dim())?;
    std::fs::create_dir_all(dir).map_err(|source| LearnError::Io { path: dir.to_path_buf(), source })?;
    let shapes = shapes_of(model);
    // Keep the shards of an earlier run of the same config that are intact on disk.
    let mut done: BTreeMap<(usize, usize), ShardEntry> = BTreeMap::new();
    if let Ok(old) = Manifest::read(dir)
        && old.config_hash == config_hash
        && old.shapes == shapes
        && old.config.shard_steps == cfg.shard_steps
    {
        for e in old.shards {
            let intact = std::fs::metadata(dir.join(&e.file)).is_ok_and(|m| m.len() == e.bytes);
            if intact && e.env < cfg.n_envs && e.chunk < cfg.chunks_per_env() {
                done.insert((e.env, e.chunk), e);
            }
        }
    }
    let kept = done.len();
    let todo: Vec<(usize, usize)> = (0..cfg.n_envs)
        .flat_map(|e| (0..cfg.chunks_per_env()).map(move |c| (e, c)))
        .filter(|k| !done.contains_key(k))
        .collect();
    let manifest = std::sync::Mutex::new(Manifest {
        format: FORMAT.into(),
        config_hash: config_hash.into(),
        config: cfg.clone(),
        shapes: shapes.clone(),
        shards: done.into_values().collect(),
    });
    let written = todo
        .par_iter()
        .map(|&(env, chunk)| {
            let steps = cfg.shard_steps.min(cfg.steps_per_env - chunk * cfg.shard_steps);
            let shard = fly_shard(model, teacher, cfg, shift, seed, env, chunk, steps)?;
            let bytes = encode(&shard, &shapes).map_err(|e| corrupt(dir, e))?;
            let file = format!("shard-e{env:03}-c{chunk:04}.npz");
            write_atomic(&dir.join(&file), &bytes)?;
            let entry = ShardEntry {
                file,
                env,
                chunk,
                steps,
                episodes: shard.episode.last().map_or(0, |&e| e as usize + 1),
                bytes: bytes.len() as u64,
                crc32: CRC32.checksum(&bytes),
            };
            let mut m = manifest.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            m.shards.push(entry);
            m.shards.sort_by_key(|s| (s.env, s.chunk));
            m.write(dir)?;
            drop(m);
            on_shard(steps);
            Ok(steps)
        })
        .collect::<Result<Vec<usize>, LearnError>>()?;
    let m = manifest.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner);
    m.write(dir)?;
    Ok(GenerateReport {
        written: written.len(),
        kept,
        steps_written: written.iter().sum(),
        bytes: m.shards.iter().map(|s| s.bytes).sum(),
    })
}

/// Flies one shard: `steps` rows of env `env`, chunk `chunk`.
#[allow(clippy::too_many_arguments)]
fn fly_shard(
    model: &EnvModel,
    teacher: &TeacherPolicy,
    cfg: &DatasetConfig,
    shift: DomainShift,
    seed: u64,
    env: usize,
    chunk: usize,
    steps: usize,
) -> Result<Shard, LearnError> {
    let shapes = shapes_of(model);
    let stack_len = shapes.events_hwc.iter().product::<usize>();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream((env as u64) << 32 | chunk as u64);
    let dt = model.quad.control_dt_s;
    let mut noise = ActionNoise::new(cfg.action_noise_std, cfg.action_noise_tau_s, dt)?;
    let mut teacher = teacher.clone();
    let mut shard = Shard::default();
    let mut counts = vec![0u16; stack_len];
    let mut band_map = vec![0.0f32; shapes.band_map_len];
    let mut substeps = Vec::new();
    let (mut episode, mut t) = (0u32, 0u32);
    let start = |rng: &mut ChaCha8Rng| -> Result<(Env, EventCamera), LearnError> {
        let scenario = Scenario::sample_training(model, rng);
        let cam_seed = rand::Rng::random::<u64>(rng);
        let env = Env::new(model.clone(), scenario);
        let cam =
            EventCamera::shifted(&model.cfg.camera, shift, dt, &env.state().scenario.forest, env.quad(), cam_seed)?;
        Ok((env, cam))
    };
    let (mut sim, mut cam) = start(&mut rng)?;
    counts.fill(0);
    cam.band_map(&mut band_map)?;
    for _ in 0..steps {
        let obs = sim.observation();
        let clean = teacher.action(obs);
        let applied = if cfg.action_noise_std > 0.0 { noise.perturb(clean, &mut rng) } else { clean };
        shard.events.extend_from_slice(&counts);
        shard.obs.extend_from_slice(obs);
        shard.action.extend_from_slice(&clean);
        shard.applied_action.extend_from_slice(&applied);
        shard.distance_map.extend(sim.state().distance_map_m.iter().map(|&d| d as f32));
        shard.band_map.extend_from_slice(&band_map);
        shard.episode.push(episode);
        shard.step.push(t);
        let before = *sim.quad();
        substeps.clear();
        let out = sim.step_recording(applied, &mut substeps)?;
        if out.done.is_some() {
            noise.reset();
            (sim, cam) = start(&mut rng)?;
            counts.fill(0);
            cam.band_map(&mut band_map)?;
            episode += 1;
            t = 0;
        } else {
            cam.step(&before, &substeps, &mut counts)?;
            cam.band_map(&mut band_map)?;
            t += 1;
        }
    }
    Ok(shard)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::ppo::{Ppo, PpoConfig};
    use evpilot_sim::SimConfig;
    use evpilot_sim::events::camera_rig::EventCameraConfig;

    /// A 48×36 camera (12×16×2 stacks), an untrained teacher and a 2 × 7-step dataset config.
    pub(crate) fn tiny() -> (EnvModel, TeacherPolicy, DatasetConfig) {
        let camera =
            EventCameraConfig { width_px: 48, height_px: 36, frames_per_step: 2, bins: 1, ..Default::default() };
        let sim = SimConfig { camera, ..Default::default() };
        let model = EnvModel::new(sim).unwrap();
        let cfg = PpoConfig { hidden: vec![8], n_envs: 1, rollout_steps: 1, minibatches: 1, ..Default::default() };
        let teacher = Ppo::new(cfg, model.obs_dim(), &model.hover_action()).unwrap().policy().unwrap();
        (
            model,
            teacher,
            DatasetConfig {
                n_envs: 2,
                steps_per_env: 7,
                shard_steps: 3,
                action_noise_std: 0.05,
                action_noise_tau_s: 0.0,
            },
        )
    }

    /// A fresh temporary directory for test `name`.
    pub(crate) fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("evpilot-dataset-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
        let m = Manifest::read(dir).unwrap();
        m.shards.iter().map(|s| (s.file.clone(), std::fs::read(dir.join(&s.file)).unwrap())).collect()
    }

    #[test]
    fn written_shards_read_back_identically() {
        let (model, teacher, cfg) = tiny();
        let dir = tmp("roundtrip");
        let r = generate(&model, &teacher, &cfg, DomainShift::default(), 5, "h", &dir, &|_| ()).unwrap();
        assert_eq!((r.written, r.kept, r.steps_written), (6, 0, 14), "2 envs × 3 chunks (3 + 3 + 1 steps)");
        let ds = Dataset::open(&dir).unwrap();
        assert_eq!(ds.manifest.total_steps(), 14);
        let shapes = shapes_of(&model);
        assert_eq!(shapes.events_hwc, [12, 16, 2]);
        for (i, e) in ds.manifest.shards.iter().enumerate() {
            let read = ds.shard(i).unwrap();
            let again = fly_shard(&model, &teacher, &cfg, DomainShift::default(), 5, e.env, e.chunk, e.steps).unwrap();
            assert_eq!(read, again, "shard {i}");
            assert_eq!(read.events.len(), e.steps * 12 * 16 * 2);
            assert_eq!(read.step[0], 0);
            assert!(read.events[..12 * 16 * 2].iter().all(|&c| c == 0), "no events before the first window");
            assert_eq!(ds.labels(i).unwrap(), (read.obs.clone(), read.action.clone()), "labels alone");
        }
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn numpy_reads_the_shards() {
        let (model, teacher, cfg) = tiny();
        let dir = tmp("numpy");
        generate(&model, &teacher, &cfg, DomainShift::default(), 9, "h", &dir, &|_| ()).unwrap();
        let ds = Dataset::open(&dir).unwrap();
        let shard = ds.shard(0).unwrap();
        let path = dir.join(&ds.manifest.shards[0].file).display().to_string();
        let lines = evpilot_tests::python_peer("dataset_numpy.py", &[path], "");
        let n = shard.len();
        let sum = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>();
        let want = [
            ("action", "<f4", format!("{n},4"), sum(&shard.action)),
            ("applied_action", "<f4", format!("{n},4"), sum(&shard.applied_action)),
            ("band_map", "<f4", format!("{n},24"), sum(&shard.band_map)),
            ("distance_map", "<f4", format!("{n},10"), sum(&shard.distance_map)),
            ("episode", "<u4", format!("{n}"), shard.episode.iter().map(|&e| f64::from(e)).sum()),
            ("events", "<u2", format!("{n},12,16,2"), shard.events.iter().map(|&e| f64::from(e)).sum()),
            ("obs", "<f4", format!("{n},33"), sum(&shard.obs)),
            ("step", "<u4", format!("{n}"), shard.step.iter().map(|&e| f64::from(e)).sum()),
        ];
        assert_eq!(lines.len(), want.len(), "{lines:?}");
        for (line, (name, dtype, shape, total)) in lines.iter().zip(want) {
            let f: Vec<&str> = line.split(' ').collect();
            assert_eq!((f[0], f[1], f[2]), (name, dtype, shape.as_str()), "{line}");
            let got: f64 = f[3].parse().unwrap();
            assert!((got - total).abs() <= 1e-6 * total.abs().max(1.0), "{name}: numpy {got}, ours {total}");
        }
        assert!(shard.events.iter().any(|&e| e > 0), "the teacher flies, so the camera sees events");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn an_interrupted_run_resumes_and_corruption_is_detected() {
        let (model, teacher, cfg) = tiny();
        let dir = tmp("resume");
        generate(&model, &teacher, &cfg, DomainShift::default(), 5, "h", &dir, &|_| ()).unwrap();
        let complete = files(&dir);
        // Every zip entry carries the zip epoch (time 0, date 1980-01-01), not the time it was written:
        // a resume in another second must give the same bytes.
        for bytes in complete.values() {
            assert_eq!(&bytes[10..14], &[0, 0, 0x21, 0], "the first entry's modification time and date");
        }
        // A writer killed mid-run: one shard never listed, one torn, a stray temporary file.
        let mut m = Manifest::read(&dir).unwrap();
        let lost = m.shards.remove(2);
        std::fs::remove_file(dir.join(&lost.file)).unwrap();
        m.write(&dir).unwrap();
        let torn = dir.join(&m.shards[0].file);
        let bytes = std::fs::read(&torn).unwrap();
        std::fs::write(&torn, &bytes[..bytes.len() / 2]).unwrap();
        std::fs::write(dir.join("shard-e001-c0002.npz.tmp"), b"partial").unwrap();
        let r = generate(&model, &teacher, &cfg, DomainShift::default(), 5, "h", &dir, &|_| ()).unwrap();
        assert_eq!((r.written, r.kept), (2, 4));
        assert_eq!(files(&dir), complete, "the resumed dataset is byte-identical");

        // A flipped byte is caught by the CRC when reading.
        let ds = Dataset::open(&dir).unwrap();
        let path = dir.join(&ds.manifest.shards[1].file);
        let mut bytes = std::fs::read(&path).unwrap();
        let k = bytes.len() / 2;
        bytes[k] ^= 0x40;
        std::fs::write(&path, bytes).unwrap();
        let err = ds.shard(1).unwrap_err().to_string();
        assert!(err.contains("corrupted shard") && err.contains(&ds.manifest.shards[1].file), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
