//! `evpilot dataset`: renders the offline event dataset of a run config into `runs/<name>/dataset/`
//! with the run's teacher, resuming an interrupted run, with a progress bar and the generation rate.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use evpilot_learn::dataset;
use evpilot_learn::real::SyntheticReal;
use evpilot_learn::teacher::TeacherPolicy;
use evpilot_sim::EnvModel;
use evpilot_sim::events::camera_rig::DomainShift;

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
    let sim =
        Rendering { stage: "dataset", deps: StageDeps::DATASET, sim: cfg.sim.clone(), shift: DomainShift::default() };
    render_stage(cfg, run_dir, teacher_path, sim, &cfg.dataset)
}

/// Generates the synthetic shifted-domain stand-in for real-world data into `real/` unless it is
/// complete for the config hash; returns its directory and generation wall time, s.
pub fn synthetic_real_stage(
    cfg: &PipelineConfig,
    run_dir: &Path,
    teacher_path: &Path,
    synthetic: &SyntheticReal,
) -> Result<(PathBuf, f64)> {
    let mut sim = cfg.sim.clone();
    sim.camera = synthetic.camera(&cfg.sim.camera);
    let r = Rendering { stage: "real", deps: StageDeps::REAL, sim, shift: synthetic.shift };
    render_stage(cfg, run_dir, teacher_path, r, &synthetic.dataset)
}

/// What a rendering stage renders.
struct Rendering {
    stage: &'static str,
    deps: StageDeps,
    sim: evpilot_sim::SimConfig,
    shift: DomainShift,
}

fn render_stage(
    cfg: &PipelineConfig,
    run_dir: &Path,
    teacher_path: &Path,
    what: Rendering,
    d: &dataset::DatasetConfig,
) -> Result<(PathBuf, f64)> {
    let name = what.stage;
    let hash = cfg.stage_hash(what.deps)?;
    let stage = Stage::new(run_dir, name, &hash);
    if stage.is_done() {
        tracing::info!("stage {name}: output exists for config {hash}, skipped");
        let wall = stage.wall_s();
        return Ok((stage.dir, wall));
    }
    let model = EnvModel::new(what.sim)?;
    let teacher = TeacherPolicy::load(teacher_path)
        .with_context(|| format!("loading the teacher {} (run `evpilot teacher` first)", teacher_path.display()))?;
    let bar = crate::pipeline::progress_bar(
        d.n_envs * d.steps_per_env,
        &format!("{name} {{bar:30}} {{pos}}/{{len}} steps [{{elapsed}} < {{eta}}] {{per_sec}}"),
    );
    let t0 = Instant::now();
    let on_shard = |steps: usize| bar.inc(steps as u64);
    let r = dataset::generate(&model, &teacher, d, what.shift, cfg.seed, &hash, &stage.dir, &on_shard)?;
    bar.finish_and_clear();
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "{name}: {} shards written ({} steps, {:.0} steps/s), {} kept from an earlier run; {:.1} MB on disk in {}",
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
