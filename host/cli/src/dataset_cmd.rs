//! `evpilot dataset`: renders the offline event dataset of a run config into `runs/<name>/dataset/`
//! with the run's teacher, resuming an interrupted run, with a progress bar and the generation rate.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use evpilot_learn::dataset;
use evpilot_learn::teacher::TeacherPolicy;
use evpilot_sim::EnvModel;
use indicatif::{ProgressBar, ProgressStyle};

use crate::pipeline::{PipelineConfig, Stage, StageDeps};

/// Arguments of `evpilot dataset`.
#[derive(Debug, clap::Args)]
pub struct DatasetArgs {
    /// Run config (TOML), e.g. `configs/quick.toml`.
    #[arg(long)]
    pub config: PathBuf,
    /// Directory that holds run directories.
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// Teacher checkpoint (default: the run's `teacher/teacher.safetensors`).
    #[arg(long)]
    pub teacher: Option<PathBuf>,
}

/// Runs `evpilot dataset`.
pub fn run(args: &DatasetArgs) -> Result<()> {
    let cfg = PipelineConfig::load(&args.config)?;
    let run_dir = args.runs_dir.join(&cfg.name);
    let teacher = args.teacher.clone().unwrap_or_else(|| run_dir.join("teacher").join("teacher.safetensors"));
    dataset_stage(&cfg, &run_dir, &teacher)?;
    Ok(())
}

/// Generates the dataset unless it is complete for the config hash; returns its directory and the
/// generation wall time, s (of the run that generated it).
pub fn dataset_stage(cfg: &PipelineConfig, run_dir: &Path, teacher_path: &Path) -> Result<(PathBuf, f64)> {
    let hash = cfg.stage_hash(StageDeps::DATASET)?;
    let stage = Stage::new(run_dir, "dataset", &hash);
    if stage.is_done() {
        tracing::info!("stage dataset: output exists for config {hash}, skipped");
        let wall = stage.wall_s();
        return Ok((stage.dir, wall));
    }
    let model = EnvModel::new(cfg.sim.clone())?;
    let teacher = TeacherPolicy::load(teacher_path)
        .with_context(|| format!("loading the teacher {} (run `evpilot teacher` first)", teacher_path.display()))?;
    let d = &cfg.dataset;
    let total = (d.n_envs * d.steps_per_env) as u64;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("dataset {bar:30} {pos}/{len} steps [{elapsed} < {eta}] {per_sec}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let t0 = Instant::now();
    let r = dataset::generate(&model, &teacher, d, cfg.seed, &hash, &stage.dir, &|steps| bar.inc(steps as u64))?;
    bar.finish_and_clear();
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "dataset: {} shards written ({} steps, {:.0} steps/s), {} kept from an earlier run; {:.1} MB on disk in {}",
        r.written,
        r.steps_written,
        r.steps_written as f64 / wall.max(1e-9),
        r.kept,
        r.bytes as f64 / 1e6,
        stage.dir.display()
    );
    stage.write_wall_s(wall)?;
    stage.mark_done()?;
    Ok((stage.dir, wall))
}
