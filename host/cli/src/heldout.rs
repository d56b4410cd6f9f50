//! The run report's held-out evaluation (`runs/<name>/heldout/<method>/`): the main job's policies
//! flown again on `[eval] heldout_forests_per_density` forests per test density, with seeds disjoint
//! from the paper's test forests and from the teacher's checkpoint-selection forests
//! ([`eval::heldout_cases`]). Ten forests per density give 95 % intervals about ±0.25 wide, too wide
//! to rank the students; forty give about ±0.15.
//!
//! Each method is a stage of its own, keyed by its policy's inputs and the `eval` section: a changed
//! stage re-evaluates only the policies it changed, and a crash loses only the method in flight.
//! Events are rendered online for the event students, as on the test forests (the approx-IL student
//! also flies through its approximate student, without events: `online-approx`); no per-run plots are
//! written (the per-run results are in each `eval.json` and `eval.md`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use evpilot_learn::approx_pilot::evaluate_approximate;
use evpilot_learn::eval::{self, EvalCase, EvalReport};
use evpilot_learn::event_pilot::evaluate_student;
use evpilot_learn::teacher::TeacherPolicy;
use evpilot_sim::controller::HoverAndGo;
use evpilot_sim::{EnvModel, Policy};

use crate::pipeline::{PipelineConfig, Stage, StageDeps, progress_bar};

/// What flies a held-out method.
#[derive(Clone, Debug)]
pub enum HeldoutPolicy {
    /// The scripted hover-and-go reference controller.
    Scripted,
    /// A state-teacher checkpoint.
    Teacher(PathBuf),
    /// An event-student checkpoint (events rendered online).
    Student(PathBuf),
    /// An event-student checkpoint flown through its approximate student A(F̂_S(o), o) in the
    /// state-only simulator (no events: the policy the online stage trains).
    Approximate(PathBuf),
}

impl HeldoutPolicy {
    /// Whether flying it renders events.
    pub fn renders_events(&self) -> bool {
        matches!(self, Self::Student(_))
    }
}

/// One policy of the main job to fly on the held-out forests.
#[derive(Clone, Debug)]
pub struct HeldoutMethod {
    /// Directory under `heldout/`: the name of the stage that made the policy.
    pub stage: String,
    /// Row label of the report.
    pub label: String,
    /// The config sections the policy depends on (its stage's).
    pub deps: StageDeps,
    /// What flies.
    pub policy: HeldoutPolicy,
}

/// One method's evaluation on the held-out forests.
#[derive(Clone, Debug)]
pub struct HeldoutResult {
    /// The method's stage name ([`HeldoutMethod::stage`]).
    pub stage: String,
    /// Its report.
    pub report: EvalReport,
    /// Whether its flights rendered events ([`HeldoutPolicy::renders_events`]).
    pub rendered: bool,
    /// Wall time of the evaluation, s.
    pub wall_s: f64,
}

/// Flies every method on the held-out forests (or reuses each method's earlier evaluation for the
/// same inputs); the results in the order of `methods`, none when the config asks for no forests.
pub fn heldout_stage(
    cfg: &PipelineConfig,
    run_dir: &Path,
    methods: &[HeldoutMethod],
    force: bool,
) -> Result<Vec<HeldoutResult>> {
    let per_density = cfg.eval.heldout_forests_per_density;
    if per_density == 0 {
        return Ok(Vec::new());
    }
    let model = EnvModel::new(cfg.sim.clone())?;
    let cases = eval::heldout_cases(per_density);
    let eval_hash = cfg.stage_hash(StageDeps::EVAL)?;
    methods
        .iter()
        .map(|m| {
            let hash = format!("{}+{eval_hash}", cfg.stage_hash(m.deps)?);
            let stage = Stage::new(run_dir, &format!("heldout/{}", m.stage), &hash);
            let json = stage.dir.join("eval.json");
            if stage.is_done() && !force {
                tracing::info!("stage heldout/{}: output exists for config {hash}, skipped", m.stage);
                let report = EvalReport::read(&json).context("reading an earlier held-out evaluation")?;
                let rendered = m.policy.renders_events();
                return Ok(HeldoutResult { stage: m.stage.clone(), report, rendered, wall_s: stage.wall_s() });
            }
            let bar = progress_bar(
                cases.len(),
                &format!("held-out {} {{bar:30}} {{pos}}/{{len}} forests [{{elapsed}}]", m.stage),
            );
            let t0 = Instant::now();
            let report = fly(&model, m, &cases, &|| bar.inc(1))?;
            bar.finish_and_clear();
            let wall_s = t0.elapsed().as_secs_f64();
            tracing::info!("stage heldout/{}: {} forests in {wall_s:.1} s", m.stage, cases.len());
            report.write(&stage.dir)?;
            stage.write_wall_s(wall_s)?;
            stage.mark_done()?;
            Ok(HeldoutResult { stage: m.stage.clone(), report, rendered: m.policy.renders_events(), wall_s })
        })
        .collect()
}

/// The report of the method of stage `stage` among `results`, if it was flown.
pub fn find<'a>(results: &'a [HeldoutResult], stage: &str) -> Option<&'a EvalReport> {
    results.iter().find(|h| h.stage == stage).map(|h| &h.report)
}

fn fly(model: &EnvModel, m: &HeldoutMethod, cases: &[EvalCase], on_done: &(dyn Fn() + Sync)) -> Result<EvalReport> {
    Ok(match &m.policy {
        HeldoutPolicy::Scripted => {
            let make = || Box::new(HoverAndGo::default()) as Box<dyn Policy>;
            eval::evaluate_policy(model, &m.label, cases, &make, None, on_done)?
        }
        HeldoutPolicy::Teacher(path) => {
            let policy = TeacherPolicy::load(path).with_context(|| format!("loading teacher {}", path.display()))?;
            policy.check_obs_dim(model.obs_dim()).context("teacher and simulator config disagree")?;
            let make = || Box::new(policy.clone()) as Box<dyn Policy>;
            eval::evaluate_policy(model, &m.label, cases, &make, None, on_done)?
        }
        HeldoutPolicy::Student(path) => evaluate_student(model, &m.label, cases, path, None, on_done)
            .with_context(|| format!("flying student {}", path.display()))?,
        HeldoutPolicy::Approximate(path) => evaluate_approximate(model, &m.label, cases, path, None, on_done)
            .with_context(|| format!("flying student {} through F̂_S", path.display()))?,
    })
}
