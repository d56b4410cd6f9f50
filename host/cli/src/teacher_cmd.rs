//! `evpilot teacher`: trains the PPO state teacher of a run config into `runs/<name>/teacher/`, with a
//! progress bar, and `evpilot eval`: flies a policy checkpoint on the test forests.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use evpilot_learn::approx_pilot::evaluate_approximate;
use evpilot_learn::checkpoint::Checkpoint;
use evpilot_learn::eval::{self, EvalCase};
use evpilot_learn::event_pilot::evaluate_student;
use evpilot_learn::teacher::TeacherPolicy;
use evpilot_learn::teacher_train::{self, TeacherFiles};
use evpilot_sim::{EnvModel, Policy};
use indicatif::ProgressBar;

use crate::pipeline::{PipelineConfig, Stage, StageDeps};

/// Arguments of `evpilot teacher`.
#[derive(Debug, clap::Args)]
pub struct TeacherArgs {
    /// Run config (TOML), e.g. `configs/quick.toml`.
    #[arg(long)]
    pub config: PathBuf,
    /// Directory that holds run directories.
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// Continue from the last checkpoint of an interrupted run instead of starting over.
    #[arg(long)]
    pub resume: bool,
    /// Train again even when a teacher exists for the same config hash.
    #[arg(long)]
    pub force: bool,
}

/// Runs `evpilot teacher`.
pub fn run(args: &TeacherArgs) -> Result<()> {
    let cfg = PipelineConfig::load(&args.config)?;
    let run_dir = args.runs_dir.join(&cfg.name);
    let path = teacher_stage(&cfg, &run_dir, args.resume, args.force)?;
    println!("teacher: {}", path.display());
    Ok(())
}

/// Trains the teacher unless it exists for the config hash; returns the final checkpoint's path.
pub fn teacher_stage(cfg: &PipelineConfig, run_dir: &Path, resume: bool, force: bool) -> Result<PathBuf> {
    let hash = cfg.stage_hash(StageDeps::TEACHER)?;
    let stage = Stage::new(run_dir, "teacher", &hash);
    let files = TeacherFiles::in_dir(&stage.dir);
    if stage.is_done() && !force {
        tracing::info!("stage teacher: output exists for config {hash}, skipped");
        return Ok(files.teacher);
    }
    let model = EnvModel::new(cfg.sim.clone())?;
    let t = &cfg.teacher;
    let bar =
        crate::pipeline::progress_bar(t.ppo.updates, "teacher {bar:30} {pos}/{len} updates [{elapsed} < {eta}] {msg}");
    let mut last_eval = String::new();
    let key = cfg.stage_hash_without(StageDeps::TEACHER, |c| c.teacher.ppo.updates = 0)?;
    let resume = stage.start(resume, &key, t.ppo.updates)?;
    let policy = teacher_train::train(&model, t, &stage.dir, resume, &mut |row| {
        let s = &row.stats;
        if let Some(e) = row.eval {
            last_eval = format!(" | validation success {:.2}/{:.2} at {:.1} m/s", e[0], e[1], e[2]);
            tracing::info!(
                update = s.update + 1,
                env_steps = s.env_steps,
                success_d004 = e[0],
                success_d005 = e[1],
                velocity_mps = e[2],
                "teacher validation"
            );
        }
        bar.set_position(s.update as u64 + 1);
        bar.set_message(format!(
            "return {:.1} success {:.2} speed {:.1} m/s{last_eval}",
            s.mean_return, s.success_rate, s.mean_speed_mps
        ));
    })
    .context("training the teacher")?;
    bar.finish();
    let report = eval_to_dir(&model, "PPO state teacher", &eval::paper_cases(), &policy, &stage.dir.join("eval"))?;
    print!("{}", summary_lines(&report));
    if let Some(out) = report.flight_out_of_view().filter(|&f| f > OUT_OF_VIEW_WARN) {
        tracing::warn!(
            "the teacher flies outside the event camera's view in {} of its fast steps on the test forests: \
             event students will not see where they fly (raise sim.reward.perception to keep the heading on the command)",
            eval::percent(Some(out))
        );
    }
    stage.mark_done()?;
    Ok(files.teacher)
}

/// Share of the teacher's fast steps out of the camera's view above which the teacher stage warns.
const OUT_OF_VIEW_WARN: f64 = 0.1;

/// Arguments of `evpilot eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Policy checkpoint: a teacher's `teacher.safetensors` or an event student's `student.safetensors`
    /// (flown with events rendered online by the config's camera).
    #[arg(long)]
    pub policy: PathBuf,
    /// Run config whose simulator settings to fly with (defaults: the built-in simulator defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Forest seeds to fly instead of the paper's 20 test forests (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub seeds: Vec<u64>,
    /// Tree densities for `--seeds`, trees/m² (comma-separated; default 0.04,0.05).
    #[arg(long, value_delimiter = ',')]
    pub density: Vec<f64>,
    /// Output directory for eval.json, eval.md and the per-run plots (default: next to the policy).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Fly an event student through its approximate student A(F̂_S(o), o) in the state-only
    /// simulator instead, no events rendered: the policy the online stage trains.
    #[arg(long)]
    pub approximate: bool,
}

/// The forests of `--seeds` and `--density` (each seed at each density, 0.04 and 0.05 by default), or
/// the paper's 20 test forests without `--seeds`.
pub fn eval_cases(seeds: &[u64], density: &[f64]) -> Result<Vec<EvalCase>> {
    if !density.is_empty() && seeds.is_empty() {
        anyhow::bail!("--density needs --seeds (the paper's test forests have fixed densities)");
    }
    if let Some(d) = density.iter().find(|d| !(d.is_finite() && **d >= 0.0 && **d <= 1.0)) {
        anyhow::bail!("--density {d}: must be in [0, 1] trees/m²");
    }
    Ok(if seeds.is_empty() {
        eval::paper_cases()
    } else {
        let d = if density.is_empty() { vec![0.04, 0.05] } else { density.to_vec() };
        eval::custom_cases(seeds, &d)
    })
}

/// Runs `evpilot eval`.
pub fn eval_cmd(args: &EvalArgs) -> Result<()> {
    let sim = match &args.config {
        Some(p) => PipelineConfig::load(p)?.sim,
        None => evpilot_sim::SimConfig::default(),
    };
    let model = EnvModel::new(sim)?;
    let cases = eval_cases(&args.seeds, &args.density)?;
    let out = match &args.out {
        Some(o) => o.clone(),
        None => args.policy.parent().unwrap_or(Path::new(".")).join("eval"),
    };
    let through = if args.approximate { " through its approximate student" } else { "" };
    let label = format!("policy {}{through}", args.policy.display());
    let ckpt = Checkpoint::load(&args.policy).with_context(|| format!("loading policy {}", args.policy.display()))?;
    let student = ckpt.metadata.get("format").map(String::as_str) == Some(evpilot_learn::student_model::FORMAT);
    if args.approximate && !student {
        anyhow::bail!("--approximate flies an event student; {} is not one", args.policy.display());
    }
    let report = if student {
        let bar = eval_bar(cases.len());
        let r = if args.approximate {
            evaluate_approximate(&model, &label, &cases, &args.policy, Some(&out), &|| bar.inc(1))?
        } else {
            // Events are rendered online with the config's camera.
            evaluate_student(&model, &label, &cases, &args.policy, Some(&out), &|| bar.inc(1))?
        };
        bar.finish_and_clear();
        r.write(&out)?;
        r
    } else {
        let policy =
            TeacherPolicy::load(&args.policy).with_context(|| format!("loading policy {}", args.policy.display()))?;
        policy.check_obs_dim(model.obs_dim()).context("policy and simulator config disagree")?;
        eval_to_dir(&model, &label, &cases, &policy, &out)?
    };
    print!("{}", summary_lines(&report));
    println!("wrote {}/eval.json, eval.md and run plots", out.display());
    Ok(())
}

/// Evaluates with a progress bar and writes the report and plots into `out`.
fn eval_to_dir(
    model: &EnvModel,
    label: &str,
    cases: &[EvalCase],
    policy: &TeacherPolicy,
    out: &Path,
) -> Result<eval::EvalReport> {
    let bar = eval_bar(cases.len());
    let make = || Box::new(policy.clone()) as Box<dyn Policy>;
    let report = eval::evaluate_policy(model, label, cases, &make, Some(out), &|| bar.inc(1))?;
    bar.finish_and_clear();
    report.write(out)?;
    Ok(report)
}

fn eval_bar(runs: usize) -> ProgressBar {
    crate::pipeline::progress_bar(runs, "eval {bar:30} {pos}/{len} runs [{elapsed}]")
}

/// One line per density: success, runs, mean velocity, crash causes, flight out of view, closest pass.
pub fn summary_lines(r: &eval::EvalReport) -> String {
    r.per_density
        .iter()
        .map(|s| {
            let gap = s.feature_gap_l1.map_or(String::new(), |g| format!(", feature gap |h_S − F̂_S(o)| {g:.4}"));
            let pass =
                s.median_closest_pass_m.map_or(String::new(), |d| format!(", closest pass (median of successes) {d:.2} m"));
            format!(
                "δ = {}: success {} ({} runs, 95 % interval), mean velocity {:.2} m/s, crashes {:?}, flight out of the camera's view {}{pass}{gap}\n",
                s.density_per_m2,
                s.success_text(),
                s.runs,
                s.mean_velocity_mps,
                s.crash_causes,
                eval::percent(s.flight_out_of_view)
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eval_cases_fly_each_seed_at_each_density_or_the_test_forests() {
        assert_eq!(eval_cases(&[], &[]).unwrap().len(), 20);
        let cases = eval_cases(&[7, 9], &[]).unwrap();
        let mut pairs: Vec<(u64, f64)> = cases.iter().map(|c| (c.seed, c.density_per_m2)).collect();
        pairs.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        assert_eq!(pairs, [(7, 0.04), (7, 0.05), (9, 0.04), (9, 0.05)]);
        assert_eq!(eval_cases(&[7], &[0.1]).unwrap().len(), 1);
        assert!(eval_cases(&[], &[0.04]).unwrap_err().to_string().contains("--density needs --seeds"));
        assert!(eval_cases(&[7], &[1.5]).unwrap_err().to_string().contains("--density 1.5"));
    }
}
