//! `evpilot offline`: offline training of the event student, the approximate student and the
//! auxiliary decoders on the run's dataset (and real-world set), the h_S precomputation, and the BC
//! event student's closed-loop evaluation with online rendering on the 20 test forests. Output in
//! `runs/<name>/offline/` (`offline-no-real/` with `--no-real`, the "BC w/o M3ED" ablation).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use evpilot_learn::dataset::Dataset;
use evpilot_learn::eval::EvalReport;
use evpilot_learn::offline::{self, HoldoutMetrics, OfflineFiles};
use evpilot_learn::real::{self, RealConfig};
use evpilot_learn::sequences::EventSequences;
use evpilot_sim::EnvModel;
use serde::{Deserialize, Serialize};

use crate::pipeline::{PipelineConfig, Stage, StageDeps, eval_student_to_dir, progress_bar};

/// Arguments of `evpilot offline`.
#[derive(Debug, clap::Args)]
pub struct OfflineArgs {
    /// Run config (TOML), e.g. `configs/quick.toml`.
    #[arg(long)]
    pub config: PathBuf,
    /// Directory that holds run directories.
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// Train without the real-world batches (the paper's "BC w/o M3ED"), into `offline-no-real/`.
    #[arg(long)]
    pub no_real: bool,
    /// Continue from the last checkpoint of an interrupted run instead of starting over.
    #[arg(long)]
    pub resume: bool,
    /// Train again even when a student exists for the same config hash.
    #[arg(long)]
    pub force: bool,
}

/// What the offline stage produced (`summary.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OfflineSummary {
    /// Which real-world data was used (`None`: none).
    pub real_source: Option<String>,
    /// Held-out metrics of the final student (Table 4 columns).
    pub holdout: HoldoutMetrics,
    /// Generation of the real-world stand-in, s (0 when reused or not synthetic).
    pub real_wall_s: f64,
    /// Offline training, s.
    pub train_wall_s: f64,
    /// h_S precomputation, s.
    pub features_wall_s: f64,
    /// Closed-loop evaluation, s.
    pub eval_wall_s: f64,
    /// The BC event student on the test forests.
    pub eval: EvalReport,
}

/// Runs `evpilot offline`.
pub fn run(args: &OfflineArgs) -> Result<()> {
    let cfg = PipelineConfig::load(&args.config)?;
    let run_dir = args.runs_dir.join(&cfg.name);
    let use_real = cfg.offline.use_real && !args.no_real;
    let (dir, s) = offline_stage(&cfg, &run_dir, use_real, args.resume, args.force)?;
    print!("{}", summary_text(&s));
    println!("student: {}", OfflineFiles::in_dir(&dir).student.display());
    Ok(())
}

/// A few lines for the terminal.
fn summary_text(s: &OfflineSummary) -> String {
    let h = &s.holdout;
    let mut t = format!(
        "held-out ({} rows): action MSE event–teacher {:.4}, approx–teacher {:.4}, feature L1 event–approx {:.4}\n",
        h.rows, h.event_action_mse, h.approx_action_mse, h.feature_l1
    );
    t.push_str(&format!("{}:\n{}", s.eval.policy, crate::teacher_cmd::summary_lines(&s.eval)));
    t.push_str(&format!(
        "time: real-world set {:.1} s, training {:.1} s, features {:.1} s, evaluation {:.1} s\n",
        s.real_wall_s, s.train_wall_s, s.features_wall_s, s.eval_wall_s
    ));
    t
}

/// The files of the run's finished offline stage (an error saying what to run when there is none).
pub fn finished_offline(cfg: &PipelineConfig, run_dir: &Path) -> Result<OfflineFiles> {
    let offline = Stage::new(run_dir, stage_name(cfg.offline.use_real), &cfg.stage_hash(StageDeps::OFFLINE)?);
    if !offline.is_done() {
        anyhow::bail!(
            "no finished offline stage in {} (run `evpilot offline --config …` first)",
            offline.dir.display()
        );
    }
    Ok(OfflineFiles::in_dir(&offline.dir))
}

/// The run's teacher (`teacher/teacher.safetensors`).
pub fn run_teacher(run_dir: &Path) -> Result<evpilot_learn::teacher::TeacherPolicy> {
    let path = run_dir.join("teacher").join("teacher.safetensors");
    evpilot_learn::teacher::TeacherPolicy::load(&path)
        .with_context(|| format!("loading the teacher {}", path.display()))
}

/// The stage directory name for `use_real`.
pub fn stage_name(use_real: bool) -> &'static str {
    if use_real { "offline" } else { "offline-no-real" }
}

/// Trains and evaluates the students unless done for the config hash; returns the stage directory
/// and its summary.
pub fn offline_stage(
    cfg: &PipelineConfig,
    run_dir: &Path,
    use_real: bool,
    resume: bool,
    force: bool,
) -> Result<(PathBuf, OfflineSummary)> {
    let name = stage_name(use_real);
    let hash = cfg.stage_hash(StageDeps::OFFLINE)?;
    let stage = Stage::new(run_dir, name, &hash);
    if !force && let Some(summary) = stage.finished_summary()? {
        tracing::info!("stage {name}: output exists for config {hash}, skipped");
        return Ok((stage.dir, summary));
    }
    let dataset_stage = Stage::new(run_dir, "dataset", &cfg.stage_hash(StageDeps::DATASET)?);
    if !dataset_stage.is_done() {
        anyhow::bail!(
            "no finished dataset for this config in {} (run `evpilot dataset --config …` first)",
            dataset_stage.dir.display()
        );
    }
    let ds = Dataset::open(&dataset_stage.dir)?;
    let teacher = run_dir.join("teacher").join("teacher.safetensors");
    let (real, real_wall_s) = if use_real { real_set(cfg, run_dir, &teacher)? } else { (None, 0.0) };
    let mut off = cfg.offline.clone();
    off.use_real = use_real;
    let bar = progress_bar(
        off.iterations,
        &format!("{name} {{bar:30}} {{pos}}/{{len}} iterations [{{elapsed}} < {{eta}}] {{msg}}"),
    );
    let mut held = String::new();
    let key = cfg.stage_hash_without(StageDeps::OFFLINE, |c| c.offline.iterations = 0)?;
    let resume = stage.start(resume, &key, off.iterations)?;
    let out = offline::train(&ds, real, &cfg.student, &off, cfg.seed, &stage.dir, resume, &mut |row| {
        let l = &row.losses;
        if let Some(h) = row.holdout {
            held = format!(" | held-out action MSE {:.4}", h.event_action_mse);
            tracing::info!(
                iteration = row.iteration + 1,
                event_action_mse = h.event_action_mse,
                approx_action_mse = h.approx_action_mse,
                feature_l1 = h.feature_l1,
                "offline held-out"
            );
        }
        bar.set_position(row.iteration as u64 + 1);
        bar.set_message(format!("bc {:.4} feature {:.4} aux {:.4}{held}", l.bc, l.feature, l.aux_sim));
    })
    .context("offline training")?;
    bar.finish();
    let model = EnvModel::new(cfg.sim.clone())?;
    let label = if use_real { "BC event student (offline)" } else { "BC event student w/o real data (offline)" };
    let student = OfflineFiles::in_dir(&stage.dir).student;
    let (report, eval_wall_s) = eval_student_to_dir(&model, label, &student, &stage.dir.join("eval"))?;
    let summary = OfflineSummary {
        real_source: use_real.then(|| cfg.real.label().to_owned()),
        holdout: out.holdout,
        real_wall_s,
        train_wall_s: out.train_wall_s,
        features_wall_s: out.features_wall_s,
        eval_wall_s,
        eval: report,
    };
    stage.finish(&summary)?;
    Ok((stage.dir, summary))
}

/// The real-world set of the config and the time spent generating it, s.
fn real_set(cfg: &PipelineConfig, run_dir: &Path, teacher: &Path) -> Result<(Option<EventSequences>, f64)> {
    match &cfg.real {
        RealConfig::Synthetic(s) => {
            let (dir, wall) = crate::dataset_cmd::synthetic_real_stage(cfg, run_dir, teacher, s)?;
            Ok((Some(real::load_synthetic(&dir)?), wall))
        }
        RealConfig::M3ed { files, max_windows } => {
            let model = EnvModel::new(cfg.sim.clone())?;
            let seqs = real::load_m3ed(files, &cfg.sim.camera, model.quad.control_dt_s, *max_windows)
                .context("loading the M3ED recordings of [real]")?;
            Ok((Some(seqs), 0.0))
        }
    }
}
