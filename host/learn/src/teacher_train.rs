//! Training the state teacher (`evpilot teacher`): PPO on the vectorised forest environments, one log
//! row per update, an evaluation on the validation forests (never the test forests) every
//! `eval_every` updates that keeps the best checkpoint so far, a resumable checkpoint every
//! `checkpoint_every` updates, and at the end the teacher (the best validation checkpoint) and the
//! training-curve plot.
//!
//! Files in the output directory: `last.safetensors` (resume point), `best.safetensors` (best
//! validation score), `teacher.safetensors` (the final teacher), `log.csv`, `curve.svg`, `curve.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use evpilot_sim::EnvModel;
use serde::{Deserialize, Serialize};

use crate::checkpoint::Checkpoint;
use crate::curve::{self, LogRow};
use crate::error::LearnError;
use crate::eval::{self, EvalReport};
use crate::ppo::{Ppo, PpoConfig};
use crate::task::ForestTask;
use crate::teacher::TeacherPolicy;

/// The `[teacher]` section of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TeacherConfig {
    /// PPO hyperparameters.
    pub ppo: PpoConfig,
    /// Evaluate on the validation forests every this many updates (and after the last).
    pub eval_every: usize,
    /// Validation forests per test density (the checkpoint choice is only as good as this sample).
    pub validation_forests: usize,
    /// Write the resume checkpoint every this many updates (and after the last).
    pub checkpoint_every: usize,
}

impl Default for TeacherConfig {
    fn default() -> Self {
        Self { ppo: PpoConfig::default(), eval_every: 25, validation_forests: 25, checkpoint_every: 10 }
    }
}

impl TeacherConfig {
    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), LearnError> {
        self.ppo.validate()?;
        for (field, v) in [("teacher.eval_every", self.eval_every), ("teacher.checkpoint_every", self.checkpoint_every)]
        {
            if v == 0 {
                return Err(LearnError::Hyper { field, value: v.to_string(), allowed: "≥ 1" });
            }
        }
        Ok(())
    }
}

/// Paths of a teacher output directory.
#[derive(Clone, Debug)]
pub struct TeacherFiles {
    /// Resume checkpoint.
    pub last: PathBuf,
    /// Best validation checkpoint.
    pub best: PathBuf,
    /// Final checkpoint.
    pub teacher: PathBuf,
    /// Training log.
    pub log: PathBuf,
    /// Training-curve plot.
    pub curve: PathBuf,
}

impl TeacherFiles {
    /// The files inside `dir`.
    pub fn in_dir(dir: &Path) -> Self {
        Self {
            last: dir.join("last.safetensors"),
            best: dir.join("best.safetensors"),
            teacher: dir.join("teacher.safetensors"),
            log: dir.join("log.csv"),
            curve: dir.join("curve.svg"),
        }
    }
}

/// Evaluates `policy` on `per_density` validation forests per test density (no files written).
pub fn validate(model: &EnvModel, policy: &TeacherPolicy, per_density: usize) -> Result<EvalReport, LearnError> {
    let make = || Box::new(policy.clone()) as Box<dyn evpilot_sim::Policy>;
    eval::evaluate_policy(model, "teacher", &eval::validation_cases(per_density), &make, None, &|| ())
}

/// Checkpoint ranking: mean success over the densities, then mean velocity.
fn score(r: &EvalReport) -> (f64, f64) {
    let n = r.per_density.len().max(1) as f64;
    (
        r.per_density.iter().map(|s| s.success_rate).sum::<f64>() / n,
        r.per_density.iter().map(|s| s.mean_velocity_mps).sum::<f64>() / n,
    )
}

fn best_score(path: &Path) -> Option<(f64, f64)> {
    let c = Checkpoint::load(path).ok()?;
    let p = |k: &str| c.metadata.get(k).and_then(|v| v.parse().ok());
    Some((p("val_success")?, p("val_velocity_mps")?))
}

/// Trains (or, with `resume`, continues from `last.safetensors`) until `cfg.ppo.updates`; calls
/// `on_update` after every update. Returns the final policy.
pub fn train(
    model: &EnvModel,
    cfg: &TeacherConfig,
    dir: &Path,
    resume: bool,
    on_update: &mut dyn FnMut(&LogRow),
) -> Result<TeacherPolicy, LearnError> {
    cfg.validate()?;
    std::fs::create_dir_all(dir).map_err(|source| LearnError::Io { path: dir.to_path_buf(), source })?;
    let files = TeacherFiles::in_dir(dir);
    let resuming = resume && files.last.exists();
    let mut best = if resuming { best_score(&files.best) } else { None };
    let (mut ppo, wall_offset_s) = if resuming {
        let c = Checkpoint::load(&files.last)?;
        let ppo = Ppo::resume(cfg.ppo.clone(), &c, &files.last)?;
        let wall = c.metadata.get("wall_s").and_then(|w| w.parse().ok()).unwrap_or(0.0);
        curve::truncate(&files.log, ppo.update)?;
        tracing::info!(update = ppo.update, "resuming from {}", files.last.display());
        (ppo, wall)
    } else {
        let _ = std::fs::remove_file(&files.log);
        let _ = std::fs::remove_file(&files.best);
        (Ppo::new(cfg.ppo.clone(), model.obs_dim(), &model.hover_action())?, 0.0)
    };
    let mut task = ForestTask::new(model.clone(), cfg.ppo.n_envs);
    let t0 = Instant::now();
    let wall = |t0: &Instant| wall_offset_s + t0.elapsed().as_secs_f64();
    let save = |ppo: &Ppo, wall_s: f64, val: Option<(f64, f64)>, path: &Path| -> Result<(), LearnError> {
        let mut c = ppo.checkpoint()?;
        c.metadata.insert("wall_s".into(), format!("{wall_s:.3}"));
        if let Some((success, velocity)) = val {
            c.metadata.insert("val_success".into(), success.to_string());
            c.metadata.insert("val_velocity_mps".into(), velocity.to_string());
        }
        c.save(path)
    };
    while ppo.update < cfg.ppo.updates {
        let stats = ppo.iterate(&mut task)?;
        let done = stats.update + 1;
        let last = done == cfg.ppo.updates;
        let val = if done % cfg.eval_every == 0 || last {
            let r = validate(model, &ppo.policy()?, cfg.validation_forests)?;
            Some((r.clone(), score(&r)))
        } else {
            None
        };
        let eval = val.as_ref().map(|(r, (_, vel))| {
            let at = |d| r.at(d).map_or(0.0, |s| s.success_rate);
            [at(0.04), at(0.05), *vel]
        });
        let row = LogRow { stats, wall_s: wall(&t0), eval };
        if let Some((_, s)) = val
            && best.is_none_or(|b| s > b)
        {
            best = Some(s);
            save(&ppo, row.wall_s, Some(s), &files.best)?;
        }
        curve::append(&files.log, std::slice::from_ref(&row))?;
        on_update(&row);
        if done % cfg.checkpoint_every == 0 || last {
            save(&ppo, row.wall_s, None, &files.last)?;
        }
    }
    let chosen = if files.best.exists() { &files.best } else { &files.last };
    std::fs::copy(chosen, &files.teacher).map_err(|source| LearnError::Io { path: files.teacher.clone(), source })?;
    curve::plot(&files.log, &files.curve, "PPO state teacher")?;
    TeacherPolicy::load(&files.teacher)
}
