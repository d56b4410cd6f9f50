//! The run config file (`configs/*.toml`): top-level fields plus each crate's section, its content
//! hash, and the stage bookkeeping of a run directory (skip a stage whose output exists for the same
//! config hash; write outputs atomically).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use evpilot_learn::dagger::DaggerConfig;
use evpilot_learn::dataset::DatasetConfig;
use evpilot_learn::offline::OfflineConfig;
use evpilot_learn::online::OnlineConfig;
use evpilot_learn::real::RealConfig;
use evpilot_learn::student::StudentConfig;
use evpilot_learn::teacher_train::TeacherConfig;
use evpilot_sim::{EnvModel, Scenario, SimConfig, testset};
use serde::{Deserialize, Serialize};

/// A whole run config.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Run name: outputs go to `runs/<name>/`.
    pub name: String,
    /// Master seed of every random choice in the run.
    pub seed: u64,
    /// Simulator section.
    #[serde(default)]
    pub sim: SimConfig,
    /// State-teacher (PPO) section.
    #[serde(default)]
    pub teacher: TeacherConfig,
    /// Offline event dataset section.
    #[serde(default)]
    pub dataset: DatasetConfig,
    /// Student network sizes.
    #[serde(default)]
    pub student: StudentConfig,
    /// Real-world auxiliary data of offline training.
    #[serde(default)]
    pub real: RealConfig,
    /// Offline training section.
    #[serde(default)]
    pub offline: OfflineConfig,
    /// Online approximate imitation learning section (also the budget of the DAgger baselines).
    #[serde(default)]
    pub online: OnlineConfig,
    /// How the DAgger baselines train their event student.
    #[serde(default)]
    pub dagger: DaggerConfig,
}

impl PipelineConfig {
    /// Reads and validates a config file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
        let cfg: Self = toml::from_str(&text).with_context(|| format!("parsing config {}", path.display()))?;
        if cfg.name.is_empty() || !cfg.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            anyhow::bail!("config {}: field `name` = {:?} must be non-empty [A-Za-z0-9_-]", path.display(), cfg.name);
        }
        cfg.sim.validate().with_context(|| format!("validating config {}", path.display()))?;
        cfg.teacher.validate().with_context(|| format!("validating config {}", path.display()))?;
        cfg.dataset.validate().with_context(|| format!("validating config {}", path.display()))?;
        cfg.student.validate().with_context(|| format!("validating config {}", path.display()))?;
        cfg.real.validate().with_context(|| format!("validating config {}", path.display()))?;
        cfg.offline.validate().with_context(|| format!("validating config {}", path.display()))?;
        cfg.online.validate().with_context(|| format!("validating config {}", path.display()))?;
        cfg.dagger.validate().with_context(|| format!("validating config {}", path.display()))?;
        Ok(cfg)
    }

    /// The fully resolved config (defaults filled in) as TOML.
    pub fn resolved_toml(&self) -> Result<String> {
        Ok(toml::to_string(self)?)
    }

    /// FNV-1a 64 of the resolved TOML: the identity of the whole run.
    pub fn hash(&self) -> Result<String> {
        Ok(fnv1a(self.resolved_toml()?.as_bytes()))
    }

    /// FNV-1a 64 of the resolved config sections a stage depends on (dotted paths such as `seed`,
    /// `sim.world`, `teacher`): a stage is re-run only when one of its inputs changed.
    pub fn stage_hash(&self, deps: StageDeps) -> Result<String> {
        let all = toml::Table::try_from(self)?;
        let mut picked = toml::Table::new();
        for path in deps.0 {
            let mut keys = path.split('.');
            let mut value = keys.next().and_then(|k| all.get(k));
            for key in keys {
                value = value.and_then(|v| v.get(key));
            }
            if let Some(v) = value {
                picked.insert((*path).to_owned(), v.clone());
            }
        }
        Ok(fnv1a(toml::to_string(&picked)?.as_bytes()))
    }
}

fn fnv1a(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

/// The config sections a stage's output depends on.
#[derive(Clone, Copy, Debug)]
pub struct StageDeps(pub &'static [&'static str]);

impl StageDeps {
    /// Flights of the scripted controller: the simulator without the camera.
    pub const REFERENCE: Self =
        Self(&["sim.quad", "sim.dynamics", "sim.world", "sim.sensor", "sim.task", "sim.reward"]);
    /// The PPO teacher: seed, simulator without the camera, teacher.
    pub const TEACHER: Self =
        Self(&["seed", "sim.quad", "sim.dynamics", "sim.world", "sim.sensor", "sim.task", "sim.reward", "teacher"]);
    /// The event dataset: everything the teacher depends on, the camera and the dataset section.
    pub const DATASET: Self = Self(&[
        "seed",
        "sim.quad",
        "sim.dynamics",
        "sim.world",
        "sim.sensor",
        "sim.task",
        "sim.reward",
        "sim.camera",
        "teacher",
        "dataset",
    ]);
    /// The real-world set (the synthetic stand-in is rendered with the teacher).
    pub const REAL: Self = Self(&[
        "seed",
        "sim.quad",
        "sim.dynamics",
        "sim.world",
        "sim.sensor",
        "sim.task",
        "sim.reward",
        "sim.camera",
        "teacher",
        "real",
    ]);
    /// Offline training and the student's evaluation: the dataset, the real set, the student.
    pub const OFFLINE: Self = Self(&[
        "seed",
        "sim.quad",
        "sim.dynamics",
        "sim.world",
        "sim.sensor",
        "sim.task",
        "sim.reward",
        "sim.camera",
        "teacher",
        "dataset",
        "real",
        "student",
        "offline",
    ]);
    /// Online fine-tuning: everything offline training depends on, and the online section.
    pub const ONLINE: Self = Self(&[
        "seed",
        "sim.quad",
        "sim.dynamics",
        "sim.world",
        "sim.sensor",
        "sim.task",
        "sim.reward",
        "sim.camera",
        "teacher",
        "dataset",
        "real",
        "student",
        "offline",
        "online",
    ]);
    /// The DAgger baselines: the online stage's inputs and the dagger section.
    pub const DAGGER: Self = Self(&[
        "seed",
        "sim.quad",
        "sim.dynamics",
        "sim.world",
        "sim.sensor",
        "sim.task",
        "sim.reward",
        "sim.camera",
        "teacher",
        "dataset",
        "real",
        "student",
        "offline",
        "online",
        "dagger",
    ]);
}

/// A stage's output directory inside a run directory.
pub struct Stage {
    /// Output directory of the stage.
    pub dir: PathBuf,
    hash: String,
}

impl Stage {
    /// The stage `name` of the run in `run_dir` for config hash `hash`.
    pub fn new(run_dir: &Path, name: &str, hash: &str) -> Self {
        Self { dir: run_dir.join(name), hash: hash.to_owned() }
    }

    /// Whether the stage finished before for the same config hash.
    pub fn is_done(&self) -> bool {
        std::fs::read_to_string(self.dir.join(".done")).is_ok_and(|h| h.trim() == self.hash)
    }

    /// Marks the stage finished (atomically: temp file + rename).
    pub fn mark_done(&self) -> Result<()> {
        write_atomic(&self.dir.join(".done"), self.hash.as_bytes())
    }

    /// Records the stage's wall time in seconds, exactly (a re-run reports the same figure).
    pub fn write_wall_s(&self, wall_s: f64) -> Result<()> {
        write_atomic(&self.dir.join("wall_s.txt"), wall_s.to_string().as_bytes())
    }

    /// The wall time in seconds recorded by [`Stage::write_wall_s`], or 0 when there is none.
    pub fn wall_s(&self) -> f64 {
        std::fs::read_to_string(self.dir.join("wall_s.txt")).ok().and_then(|w| w.trim().parse().ok()).unwrap_or(0.0)
    }
}

/// Writes `bytes` to `path` through a temporary file and a rename, so a crash never leaves a torn file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    Ok(evpilot_learn::checkpoint::write_atomic(path, bytes)?)
}

/// The scenario a one-flight command (`sim`, `render`) flies: test forest `test_forest` of the
/// paper's test set, or the training scenario of `seed`; with a label for output directories.
pub fn pick_scenario(model: &EnvModel, test_forest: Option<usize>, seed: u64) -> Result<(Scenario, String)> {
    Ok(match test_forest {
        Some(k) => {
            let forests = testset::test_forests();
            let t = forests.get(k).with_context(|| format!("--test-forest {k}: must be 0..{}", forests.len()))?;
            (testset::scenario(model, t), format!("test{k}"))
        }
        None => (Scenario::training_from_seed(model, seed), format!("seed{seed}")),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_presets_load_and_stage_hashes_depend_only_on_their_sections() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let quick = PipelineConfig::load(&root.join("quick.toml")).unwrap();
        let paper = PipelineConfig::load(&root.join("paper.toml")).unwrap();
        assert_eq!((paper.dataset.steps_per_env, paper.offline.iterations), (40_000, 20_000));
        let mut changed = quick.clone();
        changed.online.rounds += 1;
        let h = |c: &PipelineConfig, d| c.stage_hash(d).unwrap();
        assert_eq!(
            h(&quick, StageDeps::OFFLINE),
            h(&changed, StageDeps::OFFLINE),
            "online settings leave offline alone"
        );
        assert_ne!(h(&quick, StageDeps::ONLINE), h(&changed, StageDeps::ONLINE));
        changed.offline.iterations += 1;
        assert_ne!(h(&quick, StageDeps::OFFLINE), h(&changed, StageDeps::OFFLINE));
        assert_eq!(h(&quick, StageDeps::DATASET), h(&changed, StageDeps::DATASET));
    }
}
