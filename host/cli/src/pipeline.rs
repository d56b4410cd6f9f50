//! The run config file (`configs/*.toml`): top-level fields plus each crate's section, its content
//! hash, and the stage bookkeeping of a run directory (skip a stage whose output exists for the same
//! config hash; write outputs atomically).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use evpilot_hil::fc_config::FcSettings;
use evpilot_learn::dagger::DaggerConfig;
use evpilot_learn::dataset::DatasetConfig;
use evpilot_learn::eval::EvalConfig;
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
    /// Master seed of every random choice after the teacher's (the dataset's and real set's rollouts,
    /// the students' initialisation and training, the online rollouts); the teacher has its own
    /// `teacher.ppo.seed`, so a second seed of the students reuses the teacher.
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
    /// The simulated flight controllers of the SIL loops.
    #[serde(default)]
    pub fc: FcSettings,
    /// The run report's evaluations beyond the paper's test forests.
    #[serde(default)]
    pub eval: EvalConfig,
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
        cfg.fc.validate().with_context(|| format!("validating config {}", path.display()))?;
        cfg.eval.validate().with_context(|| format!("validating config {}", path.display()))?;
        let stack = cfg.sim.camera.spec(cfg.sim.dynamics.control_dt_s);
        for (field, batch) in [
            ("offline.batch_sequences", cfg.offline.batch_sequences),
            ("dagger.batch_sequences", cfg.dagger.batch_sequences),
        ] {
            cfg.student
                .check_batch_norm(field, batch, stack.height(), stack.width())
                .with_context(|| format!("validating config {}", path.display()))?;
        }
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

    /// [`PipelineConfig::stage_hash`] of this config with `unset` applied (e.g. a trainer's length
    /// zeroed): the identity of a training run whose length may still grow.
    pub fn stage_hash_without(&self, deps: StageDeps, unset: impl FnOnce(&mut Self)) -> Result<String> {
        let mut c = self.clone();
        unset(&mut c);
        c.stage_hash(deps)
    }

    /// FNV-1a 64 of the resolved config sections a stage depends on (dotted paths such as `seed`,
    /// `sim.world`, `teacher`): a stage is re-run only when one of its inputs changed.
    pub fn stage_hash(&self, deps: StageDeps) -> Result<String> {
        let all = toml::Table::try_from(self)?;
        let mut picked = toml::Table::new();
        for path in deps.paths() {
            let mut keys = path.split('.');
            let mut value = keys.next().and_then(|k| all.get(k));
            for key in keys {
                value = value.and_then(|v| v.get(key));
            }
            if let Some(v) = value {
                picked.insert(path.to_owned(), v.clone());
            }
        }
        Ok(fnv1a(toml::to_string(&picked)?.as_bytes()))
    }
}

fn fnv1a(bytes: &[u8]) -> String {
    format!("{:016x}", evpilot_export::student::fnv1a64(bytes))
}

/// The config sections a stage's output depends on: its own and those of the stage it builds on.
#[derive(Clone, Copy, Debug)]
pub struct StageDeps {
    inherits: Option<&'static StageDeps>,
    sections: &'static [&'static str],
}

impl StageDeps {
    /// Flights of the scripted controller: the simulator without the camera.
    pub const REFERENCE: Self = Self {
        inherits: None,
        sections: &["sim.quad", "sim.dynamics", "sim.world", "sim.sensor", "sim.task", "sim.reward"],
    };
    /// The PPO teacher: the simulator without the camera and the teacher section (its own seed).
    pub const TEACHER: Self = Self { inherits: Some(&Self::REFERENCE), sections: &["teacher"] };
    /// The event dataset: the teacher's inputs, the run's seed, the camera and the dataset section.
    pub const DATASET: Self = Self { inherits: Some(&Self::TEACHER), sections: &["seed", "sim.camera", "dataset"] };
    /// The real-world set (the synthetic stand-in is rendered with the teacher, from the run's seed).
    pub const REAL: Self = Self { inherits: Some(&Self::TEACHER), sections: &["seed", "sim.camera", "real"] };
    /// Offline training and the student's evaluation: the dataset, the real set, the student.
    pub const OFFLINE: Self = Self { inherits: Some(&Self::DATASET), sections: &["real", "student", "offline"] };
    /// Online fine-tuning: offline training's inputs and the online section.
    pub const ONLINE: Self = Self { inherits: Some(&Self::OFFLINE), sections: &["online"] };
    /// The DAgger baselines: the online stage's inputs (its budget) and the dagger section.
    pub const DAGGER: Self = Self { inherits: Some(&Self::ONLINE), sections: &["dagger"] };
    /// The fixed-point export of the approximate-IL student: the online stage's inputs.
    pub const EXPORT: Self = Self { inherits: Some(&Self::ONLINE), sections: &[] };
    /// The scripted controller through MSP and the simulated flight controller.
    pub const REFERENCE_MSP: Self = Self { inherits: Some(&Self::REFERENCE), sections: &["fc"] };
    /// The exported blob and its float student in the SIL loop.
    pub const SIL: Self = Self { inherits: Some(&Self::EXPORT), sections: &["fc"] };
    /// The report's evaluation settings (combined with a policy's own inputs by the held-out stage).
    pub const EVAL: Self = Self { inherits: None, sections: &["eval"] };

    /// Every dotted section path, own and inherited.
    pub fn paths(&self) -> Vec<&'static str> {
        let mut out = self.inherits.map(Self::paths).unwrap_or_default();
        out.extend_from_slice(self.sections);
        out
    }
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

    /// Starts (or restarts) the training of a stage: whether it may continue from the checkpoints in
    /// its directory. That holds only when `resume` is asked for and they were written for the same
    /// `key` (the stage's inputs but its length, [`PipelineConfig::stage_hash_without`]) and a length
    /// no longer than `length`, and not for a finished run of this very hash (`--force`): a
    /// checkpoint of another config, or of a longer run, would be taken up where it stopped and its
    /// result passed off as this config's. Raising the length alone continues the run. Records the
    /// key and length in `.started` and clears the finished mark before training.
    pub fn start(&self, resume: bool, key: &str, length: usize) -> Result<bool> {
        let path = self.dir.join(".started");
        let started = std::fs::read_to_string(&path).ok();
        let recorded = started.as_deref().and_then(|s| {
            let (k, n) = s.trim().split_once(' ')?;
            Some((k.to_owned(), n.parse::<usize>().ok()?))
        });
        let fits = recorded.as_ref().is_some_and(|(k, n)| k == key && *n <= length);
        let allowed = resume && fits && !self.is_done();
        if resume && !allowed && std::fs::read_dir(&self.dir).is_ok_and(|mut d| d.next().is_some()) {
            let of = recorded.map_or("an unrecorded config".to_owned(), |(k, n)| format!("config {k}, length {n}"));
            tracing::warn!(
                "{}: checkpoints of {of}, not of config {key} up to length {length} (or finished): starting over",
                self.dir.display()
            );
        }
        std::fs::create_dir_all(&self.dir).with_context(|| format!("creating {}", self.dir.display()))?;
        let done_path = self.dir.join(".done");
        if let Err(e) = std::fs::remove_file(&done_path)
            && e.kind() != std::io::ErrorKind::NotFound
        {
            return Err(e).with_context(|| format!("removing {}", done_path.display()));
        }
        write_atomic(&path, format!("{key} {length}").as_bytes())?;
        Ok(allowed)
    }

    /// Marks the stage finished (atomically: temp file + rename).
    pub fn mark_done(&self) -> Result<()> {
        write_atomic(&self.dir.join(".done"), self.hash.as_bytes())
    }

    /// The stage's `summary.json` when the stage finished for this config hash (`None` otherwise, or
    /// when the summary cannot be parsed).
    pub fn finished_summary<T: serde::de::DeserializeOwned>(&self) -> Result<Option<T>> {
        if !self.is_done() {
            return Ok(None);
        }
        let path = self.dir.join("summary.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        match serde_json::from_str(&text) {
            Ok(summary) => Ok(Some(summary)),
            Err(e) => {
                // An older or damaged summary: the stage runs again rather than stopping the job.
                tracing::warn!("{} is unreadable ({e}); running the stage again", path.display());
                Ok(None)
            }
        }
    }

    /// Writes `summary.json` and marks the stage finished.
    pub fn finish<T: Serialize>(&self, summary: &T) -> Result<()> {
        write_atomic(&self.dir.join("summary.json"), serde_json::to_string_pretty(summary)?.as_bytes())?;
        self.mark_done()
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

/// A progress bar of `len` steps drawn with the indicatif `template`.
pub fn progress_bar(len: usize, template: &str) -> indicatif::ProgressBar {
    indicatif::ProgressBar::new(len as u64).with_style(
        indicatif::ProgressStyle::with_template(template).unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    )
}

/// Flies the event student at `path` on the paper's 20 test forests with events rendered online,
/// writing the report and plots into `out`; returns the report and the wall time, s.
pub fn eval_student_to_dir(
    model: &EnvModel,
    label: &str,
    path: &Path,
    out: &Path,
) -> Result<(evpilot_learn::eval::EvalReport, f64)> {
    let cases = evpilot_learn::eval::paper_cases();
    let bar = progress_bar(cases.len(), "student eval {bar:30} {pos}/{len} forests [{elapsed}]");
    let t0 = std::time::Instant::now();
    let report = evpilot_learn::event_pilot::evaluate_student(model, label, &cases, path, Some(out), &|| bar.inc(1))?;
    bar.finish_and_clear();
    report.write(out)?;
    Ok((report, t0.elapsed().as_secs_f64()))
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
        // The online loss weights: at their default out of the resolved config (older stages keep
        // their hashes), set they are in it, read back and hashed.
        assert!(!quick.resolved_toml().unwrap().contains("[online.weights]"));
        let mut weighted = quick.clone();
        weighted.online.weights.feature = 3.0;
        let back: PipelineConfig = toml::from_str(&weighted.resolved_toml().unwrap()).unwrap();
        assert_eq!(back.online.weights, weighted.online.weights);
        assert_ne!(h(&quick, StageDeps::ONLINE), h(&weighted, StageDeps::ONLINE));
        changed.offline.iterations += 1;
        assert_ne!(h(&quick, StageDeps::OFFLINE), h(&changed, StageDeps::OFFLINE));
        assert_eq!(h(&quick, StageDeps::DATASET), h(&changed, StageDeps::DATASET));
        // The teacher trains from its own seed: another run seed re-renders the data, not the teacher.
        let mut reseeded = quick.clone();
        reseeded.seed += 1;
        assert_eq!(h(&quick, StageDeps::TEACHER), h(&reseeded, StageDeps::TEACHER));
        for deps in [StageDeps::DATASET, StageDeps::REAL, StageDeps::OFFLINE, StageDeps::ONLINE, StageDeps::DAGGER] {
            assert_ne!(h(&quick, deps), h(&reseeded, deps), "{deps:?}");
        }
        reseeded.teacher.ppo.seed += 1;
        assert_ne!(h(&quick, StageDeps::TEACHER), h(&reseeded, StageDeps::TEACHER));
    }

    #[test]
    fn a_stage_resumes_only_an_unfinished_run_of_its_own_config() {
        let run_dir = std::env::temp_dir().join(format!("evpilot-stage-start-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&run_dir);
        // Stages of three config hashes: "a2" and "a3" differ only in their length (key "k").
        let stage = |hash| Stage::new(&run_dir, "online", hash);
        let (a2, a3, b) = (stage("a2"), stage("a3"), stage("b2"));
        assert!(!a2.start(true, "k", 2).unwrap(), "nothing to resume in a new directory");
        std::fs::write(a2.dir.join("last.safetensors"), b"checkpoint").unwrap();
        assert!(a2.start(true, "k", 2).unwrap(), "an interrupted run of the same config resumes");
        assert!(!a2.start(false, "k", 2).unwrap(), "not without --resume");
        assert!(a3.start(true, "k", 3).unwrap(), "a longer run of the same config continues it");
        assert!(!a2.start(true, "k", 2).unwrap(), "a shorter one does not: its checkpoint may be past the end");
        assert!(!b.start(true, "other", 2).unwrap(), "another config's checkpoint is not taken up");
        assert!(!a2.start(true, "k", 2).unwrap(), "nor is the first config's after the second started");
        a2.finish(&"summary").unwrap();
        assert!(a2.is_done());
        assert!(!a2.start(true, "k", 2).unwrap(), "a finished run is trained again from the start (--force)");
        assert!(!a2.is_done(), "and is no longer marked finished while it trains");
        a2.finish(&"summary").unwrap();
        assert!(a3.start(true, "k", 3).unwrap(), "a finished run continues when only its length grew");
        std::fs::remove_dir_all(&run_dir).unwrap();
    }
}
