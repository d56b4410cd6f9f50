//! `evpilot run CONFIG`: the main job. Runs every stage available so far into `runs/<name>/`, skipping
//! stages whose output exists for the same config hash, and writes `report.md`.
//!
//! Stages so far, on the paper's 20 test forests (success rate and mean velocity per δ, trajectories,
//! top-down plots): `sim-eval`, the scripted hover-and-go reference controller flying the simulator
//! directly, and `sil-msp`, the same controller flying through MSP bytes and the simulated
//! Betaflight-style flight controller of `evpilot-hil`. The learning stages (teacher, dataset, offline,
//! online, eval, export, sil with the blob) are added by their issues.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use evpilot_hil::closed_loop::fly_msp;
use evpilot_hil::link::LinkFaults;
use evpilot_sim::controller::HoverAndGo;
use evpilot_sim::plot::{Flight, top_down_svg};
use evpilot_sim::testset::{self, TEST_DENSITIES_PER_M2, TestForest};
use evpilot_sim::trajectory::Sample;
use evpilot_sim::{Env, EnvModel, EpisodeStats, Scenario, trajectory};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::pipeline::{PipelineConfig, Stage, write_atomic};

/// Result of one test-forest flight.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct ForestResult {
    index: usize,
    density_per_m2: f64,
    seed: u64,
    success: bool,
    end: String,
    progress_m: f64,
    mean_speed_mps: f64,
    steps: u32,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct EvalSummary {
    controller: String,
    forests: Vec<ForestResult>,
    wall_s: f64,
}

/// Runs the main job for `config_path`.
pub fn main_job(config_path: &Path, runs_dir: &Path, force: bool) -> Result<()> {
    let cfg = PipelineConfig::load(config_path)?;
    let hash = cfg.hash()?;
    let run_dir = runs_dir.join(&cfg.name);
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    write_atomic(&run_dir.join("config.resolved.toml"), cfg.resolved_toml()?.as_bytes())?;
    tracing::info!(run = %run_dir.display(), hash, "main job");

    let summaries = [Controller::Direct, Controller::MspLoop]
        .into_iter()
        .map(|c| eval_stage(&cfg, &hash, &run_dir, force, c))
        .collect::<Result<Vec<_>>>()?;
    let report = report(&cfg, &hash, &summaries);
    let report_path = run_dir.join("report.md");
    write_atomic(&report_path, report.as_bytes())?;
    println!("{report}");
    println!("wrote {}", report_path.display());
    Ok(())
}

/// How the reference controller reaches the simulator.
#[derive(Clone, Copy, Debug)]
enum Controller {
    /// Normalised actions straight into the simulator.
    Direct,
    /// CTBR → Betaflight RC → MSP bytes → simulated flight controller → simulator.
    MspLoop,
}

impl Controller {
    fn stage(self) -> &'static str {
        match self {
            Self::Direct => "sim-eval",
            Self::MspLoop => "sil-msp",
        }
    }

    fn label(self) -> &'static str {
        match self {
            Self::Direct => "scripted hover-and-go",
            Self::MspLoop => "scripted hover-and-go via MSP + simulated FC",
        }
    }

    fn fly(self, model: &EnvModel, t: &TestForest, scenario: Scenario) -> Result<(Vec<Sample>, EpisodeStats)> {
        Ok(match self {
            Self::Direct => {
                let mut env = Env::new(model.clone(), scenario);
                let ctl = HoverAndGo::default();
                let samples = env.fly(&mut ctl.clone())?;
                (samples, env.state().stats)
            }
            Self::MspLoop => {
                let run = fly_msp(model, scenario, LinkFaults::default(), t.seed)?;
                (run.samples, run.stats)
            }
        })
    }
}

/// Runs (or reuses, for the same config hash) the evaluation stage of `controller`.
fn eval_stage(
    cfg: &PipelineConfig,
    hash: &str,
    run_dir: &Path,
    force: bool,
    controller: Controller,
) -> Result<EvalSummary> {
    let name = controller.stage();
    let stage = Stage::new(run_dir, name, hash);
    let summary_path = stage.dir.join("summary.toml");
    if stage.is_done() && !force {
        tracing::info!("stage {name}: output exists for config {hash}, skipped");
        return toml::from_str(&std::fs::read_to_string(&summary_path)?)
            .with_context(|| format!("reading {name} summary"));
    }
    let t0 = Instant::now();
    let s = evaluate(cfg, &stage.dir, controller)?;
    tracing::info!("stage {name}: {} forests in {:.1} s", s.forests.len(), t0.elapsed().as_secs_f64());
    write_atomic(&summary_path, toml::to_string(&s)?.as_bytes())?;
    stage.mark_done()?;
    Ok(s)
}

fn evaluate(cfg: &PipelineConfig, dir: &Path, controller: Controller) -> Result<EvalSummary> {
    std::fs::create_dir_all(dir)?;
    let model = EnvModel::new(cfg.sim.clone())?;
    let forests = testset::test_forests();
    let bar = ProgressBar::new(forests.len() as u64).with_style(
        ProgressStyle::with_template(&format!(
            "{} {{bar:30}} {{pos}}/{{len}} forests [{{elapsed}}]",
            controller.stage()
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let t0 = Instant::now();
    let results = forests
        .par_iter()
        .map(|t| {
            let r = fly_test_forest(&model, controller, t, dir);
            bar.inc(1);
            r
        })
        .collect::<Result<Vec<_>>>()?;
    bar.finish_and_clear();
    Ok(EvalSummary { controller: controller.label().into(), forests: results, wall_s: t0.elapsed().as_secs_f64() })
}

fn fly_test_forest(model: &EnvModel, controller: Controller, t: &TestForest, dir: &Path) -> Result<ForestResult> {
    let scenario = testset::scenario(model, t);
    let forest = scenario.forest.clone(); // for the plot; generating it again would cost more
    let (samples, stats) = controller.fly(model, t, scenario)?;
    let name = format!("forest{:02}", t.index);
    trajectory::write_csv(&dir.join(format!("{name}.csv")), &samples)?;
    let crashed = stats.done.is_some_and(|d| d.is_crash());
    let title = format!("test forest {} (δ = {}): {}", t.index, t.density_per_m2, stats.end_label());
    top_down_svg(&dir.join(format!("{name}.svg")), &title, &forest, &[Flight { samples: &samples, crashed }])?;
    Ok(ForestResult {
        index: t.index,
        density_per_m2: t.density_per_m2,
        seed: t.seed,
        success: stats.success(model.cfg.task.success_distance_m),
        end: stats.end_label().to_owned(),
        progress_m: stats.progress_m,
        mean_speed_mps: stats.mean_speed_mps(),
        steps: stats.steps,
    })
}

fn report(cfg: &PipelineConfig, hash: &str, summaries: &[EvalSummary]) -> String {
    let mut r = String::new();
    let _ = writeln!(r, "# evpilot run `{}`\n\nConfig hash `{hash}`, seed {}.\n", cfg.name, cfg.seed);
    let _ = writeln!(r, "## Test forests (paper protocol)\n");
    let _ = writeln!(
        r,
        "20 forests (10 per δ, fixed seeds from {}), start at the centre of the left edge, command +x at {} m/s; \
         success = more than {} m along the command without a crash or leaving the box.\n",
        testset::TEST_SEED_BASE,
        cfg.sim.task.eval_speed_mps,
        cfg.sim.task.success_distance_m
    );
    let _ =
        writeln!(r, "| Method | Success δ=0.04 | Mean vel. δ=0.04 [m/s] | Success δ=0.05 | Mean vel. δ=0.05 [m/s] |");
    let _ = writeln!(r, "|---|---|---|---|---|");
    for s in summaries {
        let mut row = format!("| {} (reference controller, not learned) ", s.controller);
        for d in TEST_DENSITIES_PER_M2 {
            let f: Vec<&ForestResult> = s.forests.iter().filter(|f| f.density_per_m2 == d).collect();
            let succ = f.iter().filter(|f| f.success).count() as f64 / f.len().max(1) as f64;
            let vel = f.iter().map(|f| f.mean_speed_mps).sum::<f64>() / f.len().max(1) as f64;
            let _ = write!(row, "| {succ:.2} | {vel:.2} ");
        }
        let _ = writeln!(r, "{row}|");
    }
    for (s, stage) in summaries.iter().zip(["sim-eval", "sil-msp"]) {
        let _ = writeln!(
            r,
            "\n### {}\n\nPlots: `{stage}/forestNN.svg`, trajectories: `{stage}/forestNN.csv`.\n",
            s.controller
        );
        let _ = writeln!(r, "| Forest | δ | End | Progress [m] | Mean speed [m/s] |\n|---|---|---|---|---|");
        for f in &s.forests {
            let _ = writeln!(
                r,
                "| {} | {} | {} | {:.1} | {:.2} |",
                f.index, f.density_per_m2, f.end, f.progress_m, f.mean_speed_mps
            );
        }
    }
    let _ = writeln!(r, "\n## Stage times\n\n| Stage | Wall time [s] |\n|---|---|");
    for (s, stage) in summaries.iter().zip(["sim-eval", "sil-msp"]) {
        let _ = writeln!(r, "| {stage} | {:.2} |", s.wall_s);
    }
    r
}
