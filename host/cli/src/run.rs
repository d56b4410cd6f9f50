//! `evpilot run CONFIG`: the main job. Runs every stage available so far into `runs/<name>/`, skipping
//! stages whose output exists for the same config hash, and writes `report.md`.
//!
//! Stages so far, each evaluated on the paper's 20 test forests with the shared harness
//! (`evpilot_learn::eval`): `teacher`, the PPO state teacher (trained, then evaluated); `sim-eval`, the
//! scripted hover-and-go reference controller flying the simulator directly; and `sil-msp`, the same
//! controller flying through MSP bytes and the simulated Betaflight-style flight controller of
//! `evpilot-hil`; then `dataset`, the offline event dataset rendered with the teacher, and `offline`,
//! offline training of the students (with the `real` stand-in or M3ED) and the BC event student
//! flying the test forests with online rendering; and `online`, the approximate-IL fine-tuning in the
//! state-only simulator (no rendering), its student flown with online rendering; `bc-dagger` and
//! `dagger`, the baselines with online rendering; and `export`, the approx-IL student quantised into
//! the fixed-point blob (and float ONNX), checked against the float network on held-out episodes; and
//! `sil`, that blob flown on the test forests in the in-process software-in-the-loop harness (events
//! rendered online, MSP bytes to the simulated flight controller), beside its float student. Then
//! `heldout/<stage>` flies the teacher, the scripted controller and the four students again on the
//! config's held-out forests (`crate::heldout`), where 95 % intervals are narrow enough to rank them,
//! and the approx-IL student once more through F̂_S without events (`heldout/online-approx`);
//! the report gives Approx IL's differences to BC, BC+DAgger and the teacher with their intervals.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use evpilot_hil::closed_loop::fly_msp;
use evpilot_hil::link::LinkFaults;
use evpilot_learn::LearnError;
use evpilot_learn::eval::{self, EvalCase, EvalReport, PairedOutcomes, PassComparison};
use evpilot_learn::offline::OfflineFiles;
use evpilot_learn::online::OnlineFiles;
use evpilot_sim::controller::HoverAndGo;
use evpilot_sim::testset::{self, TEST_DENSITIES_PER_M2};
use evpilot_sim::{EnvModel, Policy, Scenario};

use crate::dagger_cmd::DaggerStart;
use crate::export_cmd::ExportReport;
use crate::heldout::{HeldoutMethod, HeldoutPolicy, HeldoutResult, heldout_stage};
use crate::offline_cmd::OfflineSummary;
use crate::online_cmd::{OnlineSummary, OnlineTraining};
use crate::pipeline::{PipelineConfig, Stage, StageDeps, write_atomic};
use crate::sil_cmd::SilSummary;
use crate::teacher_cmd::teacher_stage;

/// One evaluated method of the report.
struct Method {
    stage: &'static str,
    /// Where its per-run plots are, relative to the run directory.
    plots: &'static str,
    report: EvalReport,
    wall_s: f64,
}

/// Runs the main job for `config_path`; returns its policies' held-out evaluations (for the
/// experiment's tables).
pub fn main_job(config_path: &Path, runs_dir: &Path, force: bool) -> Result<Vec<HeldoutResult>> {
    let cfg = PipelineConfig::load(config_path)?;
    let hash = cfg.hash()?;
    let run_dir = runs_dir.join(&cfg.name);
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    write_atomic(&run_dir.join("config.resolved.toml"), cfg.resolved_toml()?.as_bytes())?;
    tracing::info!(run = %run_dir.display(), hash, "main job");

    let teacher_path = teacher_stage(&cfg, &run_dir, true, force)?;
    let teacher_eval = run_dir.join("teacher").join("eval").join("eval.json");
    let mut methods =
        vec![Method { stage: "teacher", plots: "teacher/eval", report: read_report(&teacher_eval)?, wall_s: 0.0 }];
    for c in [Reference::Direct, Reference::MspLoop] {
        methods.push(reference_stage(&cfg, &run_dir, force, c)?);
    }
    let (dataset_dir, dataset_s) = crate::dataset_cmd::dataset_stage(&cfg, &run_dir, &teacher_path)?;
    let dataset = evpilot_learn::dataset::Dataset::open(&dataset_dir)?;
    let use_real = cfg.offline.use_real;
    let (offline_dir, offline) = crate::offline_cmd::offline_stage(&cfg, &run_dir, use_real, true, force)?;
    let plots = if use_real { "offline/eval" } else { "offline-no-real/eval" };
    methods.push(Method { stage: "offline", plots, report: offline.eval.clone(), wall_s: offline.eval_wall_s });
    let align = cfg.online.offline_align;
    let variant = crate::online_cmd::Variant::of(&cfg);
    let (online_dir, online) = crate::online_cmd::online_stage(&cfg, &run_dir, variant, true, force)?;
    let plots = if align { "online/eval" } else { "online-no-align/eval" };
    methods.push(Method {
        stage: "online",
        plots,
        report: online.training.eval.clone(),
        wall_s: online.training.eval_wall_s,
    });
    let mut baselines = Vec::new();
    let mut baseline_dirs = Vec::new();
    for from in [DaggerStart::Offline, DaggerStart::Scratch] {
        let (dir, s) = crate::dagger_cmd::dagger_stage(&cfg, &run_dir, from, None, true, force)?;
        baseline_dirs.push((from, dir));
        methods.push(Method {
            stage: from.stage(),
            plots: from.stage(),
            report: s.eval.clone(),
            wall_s: s.eval_wall_s,
        });
        baselines.push((from, s));
    }
    let dirs =
        PolicyDirs { teacher: &teacher_path, offline: &offline_dir, online: &online_dir, baselines: &baseline_dirs };
    let heldout = heldout_stage(&cfg, &run_dir, &heldout_methods(&methods, &dirs), force)?;
    plot_heldout_success(&cfg, &run_dir, &heldout)?;
    let export = crate::export_cmd::export_stage(&cfg, &run_dir, force)?;
    let sil = crate::sil_cmd::sil_stage(&cfg, &run_dir, force)?;
    methods.push(Method { stage: "sil-blob", plots: "sil/fixed", report: sil.fixed.clone(), wall_s: sil.fixed_wall_s });
    methods.push(Method {
        stage: "sil-float",
        plots: "sil/float",
        report: sil.float.clone(),
        wall_s: sil.float_wall_s,
    });
    let teacher_wall = std::fs::read_to_string(run_dir.join("teacher").join("log.csv"))
        .ok()
        .and_then(|log| log.lines().last().and_then(|l| l.split(',').nth(18)).and_then(|w| w.parse::<f64>().ok()));
    let stages = Stages {
        offline: &offline,
        online: &online,
        baselines: &baselines,
        export: &export,
        sil: &sil,
        heldout: &heldout,
    };
    let report = report(&cfg, &hash, &methods, teacher_wall, (&dataset, dataset_s), &stages);
    let report_path = run_dir.join("report.md");
    write_atomic(&report_path, report.as_bytes())?;
    println!("{report}");
    println!("wrote {}", report_path.display());
    Ok(heldout)
}

fn read_report(path: &Path) -> Result<EvalReport> {
    EvalReport::read(path).context("reading an earlier stage's evaluation")
}

/// How the scripted reference controller reaches the simulator.
#[derive(Clone, Copy, Debug)]
enum Reference {
    /// Normalised actions straight into the simulator.
    Direct,
    /// CTBR → Betaflight RC → MSP bytes → simulated flight controller → simulator.
    MspLoop,
}

impl Reference {
    fn stage(self) -> &'static str {
        match self {
            Self::Direct => "sim-eval",
            Self::MspLoop => "sil-msp",
        }
    }

    fn label(self) -> &'static str {
        match self {
            Self::Direct => "scripted hover-and-go (reference controller, not learned)",
            Self::MspLoop => "scripted hover-and-go via MSP + simulated FC (reference controller, not learned)",
        }
    }
}

/// Runs (or reuses, for the same config hash) the evaluation stage of the reference controller.
fn reference_stage(cfg: &PipelineConfig, run_dir: &Path, force: bool, r: Reference) -> Result<Method> {
    let name = r.stage();
    let deps = match r {
        Reference::Direct => StageDeps::REFERENCE,
        Reference::MspLoop => StageDeps::REFERENCE_MSP,
    };
    let hash = &cfg.stage_hash(deps)?;
    let stage = Stage::new(run_dir, name, hash);
    let json = stage.dir.join("eval.json");
    if stage.is_done() && !force {
        tracing::info!("stage {name}: output exists for config {hash}, skipped");
        return Ok(Method { stage: name, plots: name, report: read_report(&json)?, wall_s: stage.wall_s() });
    }
    let model = EnvModel::new(cfg.sim.clone())?;
    let cases = eval::paper_cases();
    let bar =
        crate::pipeline::progress_bar(cases.len(), &format!("{name} {{bar:30}} {{pos}}/{{len}} forests [{{elapsed}}]"));
    let t0 = Instant::now();
    let report = match r {
        Reference::Direct => {
            let make = || Box::new(HoverAndGo::default()) as Box<dyn Policy>;
            eval::evaluate_policy(&model, r.label(), &cases, &make, Some(&stage.dir), &|| bar.inc(1))?
        }
        Reference::MspLoop => {
            let fly = |case: &EvalCase, scenario: Scenario| {
                let run =
                    fly_msp(&model, &cfg.fc, scenario, LinkFaults::default(), case.seed, &mut HoverAndGo::default())?;
                Ok::<_, LearnError>((run.samples, run.stats).into())
            };
            eval::evaluate_with(&model, r.label(), &cases, &fly, Some(&stage.dir), &|| bar.inc(1))?
        }
    };
    bar.finish_and_clear();
    let wall_s = t0.elapsed().as_secs_f64();
    tracing::info!("stage {name}: {} forests in {wall_s:.1} s", cases.len());
    report.write(&stage.dir)?;
    stage.write_wall_s(wall_s)?;
    stage.mark_done()?;
    Ok(Method { stage: name, plots: name, report, wall_s })
}

fn report(
    cfg: &PipelineConfig,
    hash: &str,
    methods: &[Method],
    teacher_train_s: Option<f64>,
    dataset: (&evpilot_learn::dataset::Dataset, f64),
    stages: &Stages<'_>,
) -> String {
    let (offline, online) = (stages.offline, &stages.online.training);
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
    let _ = writeln!(
        r,
        "In brackets, the success rate's 95 % Wilson interval: with 10 forests per δ, methods whose \
         intervals overlap are not told apart by this table.\n"
    );
    summary_table(&mut r, methods.iter().map(|m| &m.report));
    let find = |stage: &str| methods.iter().find(|m| m.stage == stage).map(|m| &m.report);
    comparisons(&mut r, &find);
    for m in methods {
        let dir = m.plots;
        let _ =
            writeln!(r, "\n### {}\n\nPlots: `{dir}/runNN.svg`, trajectories: `{dir}/runNN.csv`.\n", m.report.policy);
        let _ = writeln!(r, "| Forest | δ | End | Progress [m] | Mean speed [m/s] |\n|---|---|---|---|---|");
        for f in &m.report.runs {
            let _ = writeln!(
                r,
                "| {} | {} | {} | {:.1} | {:.2} |",
                f.index, f.density_per_m2, f.end, f.progress_m, f.mean_speed_mps
            );
        }
    }
    heldout_section(&mut r, stages.heldout);
    let _ = writeln!(r, "\n## Training-time breakdown\n\n| Stage | Wall time [s] |\n|---|---|");
    if let Some(t) = teacher_train_s {
        let _ = writeln!(r, "| teacher (PPO training, from `teacher/log.csv`; curve: `teacher/curve.svg`) | {t:.1} |");
    }
    for m in methods.iter().filter(|m| m.stage != "teacher") {
        let rendering = if matches!(m.stage, "offline" | "online" | "dagger" | "bc-dagger" | "sil-blob" | "sil-float") {
            ", events rendered online"
        } else {
            ""
        };
        let _ = writeln!(r, "| {} (evaluation{rendering}) | {:.2} |", m.stage, m.wall_s);
    }
    for h in stages.heldout {
        let runs = h.report.runs.len();
        let rendering = if h.rendered { ", events rendered online" } else { "" };
        let _ =
            writeln!(r, "| heldout/{} (evaluation on {runs} held-out forests{rendering}) | {:.2} |", h.stage, h.wall_s);
    }
    let (ds, ds_s) = dataset;
    let _ = writeln!(r, "| dataset (teacher rollouts + event rendering) | {ds_s:.1} |");
    let o = offline;
    if let Some(src) = &o.real_source {
        let _ = writeln!(r, "| real-world set ({src}) | {:.1} |", o.real_wall_s);
    }
    let _ = writeln!(r, "| offline training (curve: `offline/curve.svg`) | {:.1} |", o.train_wall_s);
    let _ = writeln!(r, "| h_S precomputation | {:.1} |", o.features_wall_s);
    let _ = writeln!(
        r,
        "| online approximate IL ({} env steps, {} frames rendered; curve: `online/curve.svg`) | {:.1} |",
        online.env_steps, online.frames_rendered, online.train_wall_s
    );
    for (from, s) in stages.baselines {
        let _ = writeln!(
            r,
            "| {} ({} env steps, {} frames rendered; curve: `{}/curve.svg`) | {:.1} |",
            from.stage(),
            s.env_steps,
            s.frames_rendered,
            from.stage(),
            s.train_wall_s
        );
    }
    let m = &ds.manifest;
    let bytes: u64 = m.shards.iter().map(|s| s.bytes).sum();
    let [h, w, c] = m.shapes.events_hwc;
    let _ = writeln!(
        r,
        "\n## Offline event dataset\n\n{} steps in {} shards ({} envs), event stacks {h}×{w}×{c}, {:.1} MB (`dataset/`).",
        m.total_steps(),
        m.shards.len(),
        m.config.n_envs,
        bytes as f64 / 1e6
    );
    let h = &o.holdout;
    let _ = writeln!(
        r,
        "\n## Offline training (paper Table 4 columns, held-out shards)\n\nReal-world data: {}.\n\n\
         | Rows | Action MSE event–teacher | Action MSE approx.–teacher | Feature L1 event–approx. |\n|---|---|---|---|\n\
         | {} | {:.4} | {:.4} | {:.4} |",
        o.real_source.as_deref().unwrap_or("none (BC w/o real data)"),
        h.rows,
        h.event_action_mse,
        h.approx_action_mse,
        h.feature_l1
    );
    let _ = writeln!(
        r,
        "\n## Policy stage: online training time at the same online budget\n\n| Method | Env steps | Frames rendered | Wall time [s] | × approx IL | Where the time went |\n|---|---|---|---|---|---|"
    );
    let base = online.train_wall_s.max(1e-9);
    let _ = writeln!(
        r,
        "| Approx IL | {} | {} | {:.1} | 1.0 | {} |",
        online.env_steps,
        online.frames_rendered,
        online.train_wall_s,
        online.phases.line()
    );
    for (from, s) in stages.baselines {
        let _ = writeln!(
            r,
            "| {} | {} | {} | {:.1} | {:.1} | {} |",
            from.stage(),
            s.env_steps,
            s.frames_rendered,
            s.train_wall_s,
            s.train_wall_s / base,
            s.phases.line()
        );
    }
    let e = stages.export;
    let err = |a: &crate::export_cmd::ActionError| format!("{:.4} / {:.4}", a.mean_abs, a.max_abs);
    let _ = writeln!(
        r,
        "\n## Fixed-point export (the approx-IL student, `export/model.evb`, float ONNX `export/model.onnx`)\n\n\
         | Blob [bytes] | Arena [bytes] | MACs per step | Ops | Mean / max \\|Δa\\| blob vs float | Mean / max \\|Δa\\| float graph vs trainer | Action MSE to teacher, float / blob |\n\
         |---|---|---|---|---|---|---|\n\
         | {} | {} | {} | {} | {} | {} | {:.4} / {:.4} |\n\n\
         Calibrated on {} training steps; checked on {} held-out steps, each episode from its start.",
        e.blob_bytes,
        e.arena_bytes,
        e.macs_per_step,
        e.ops,
        err(&e.fixed_vs_float),
        err(&e.graph_vs_trainer),
        e.float_teacher_mse,
        e.fixed_teacher_mse,
        e.calibration_steps,
        e.check_steps
    );
    let l = &stages.sil.latency;
    let _ = writeln!(
        r,
        "\nIn the loop (`sil/`, events rendered online, MSP to the simulated FC): the blob's policy step took a \
         median {:.3} ms, p99 {:.3} ms over {} steps (two flights at a time on the machine).",
        l.median_ms, l.p99_ms, l.steps
    );
    r
}

/// The summary table of `reports`: success with its 95 % interval and mean velocity per test density,
/// the share of fast flight out of the camera's view and the median closest pass of the successes.
fn summary_table<'a>(r: &mut String, reports: impl Iterator<Item = &'a EvalReport>) {
    let _ = writeln!(
        r,
        "| Method | Success δ=0.04 (95 % interval) | Mean vel. δ=0.04 [m/s] | Success δ=0.05 (95 % interval) \
         | Mean vel. δ=0.05 [m/s] | Flight out of the camera's view | Closest pass, successes (median) [m] |"
    );
    let _ = writeln!(r, "|---|---|---|---|---|---|---|");
    for report in reports {
        let mut row = format!("| {} ", report.policy);
        for d in TEST_DENSITIES_PER_M2 {
            match report.at(d) {
                Some(s) => {
                    let _ = write!(row, "| {} | {:.2} ", s.success_text(), s.mean_velocity_mps);
                }
                None => row.push_str("| – | – "),
            }
        }
        let pass = eval::metres(report.median_closest_pass_m());
        let _ = writeln!(r, "{row}| {} | {pass} |", eval::percent(report.flight_out_of_view()));
    }
}

/// The paper's comparisons of Approx IL (Table 1: against BC, BC+DAgger and the teacher), per test
/// density: the success difference with Newcombe's 95 % interval and, since all fly the same forests,
/// the forests only one of the two flew through with the exact McNemar test; and the closest passes
/// compared on the forests both flew through. Nothing without the approx-IL row.
fn comparisons<'a>(r: &mut String, find: &dyn Fn(&str) -> Option<&'a EvalReport>) {
    let Some(approx) = find("online") else { return };
    let _ = writeln!(
        r,
        "\nApprox IL's success minus the others' (in brackets Newcombe's 95 % interval for a difference of \
         two rates, conservative for two policies on the same forests; then the forests only Approx IL / only \
         the other flew through, with the exact McNemar test on them), and its closest pass to a tree minus \
         theirs on the forests both flew through (the median difference, the forests and the exact Wilcoxon \
         signed-rank test; negative: Approx IL passed nearer the trees):\n\n\
         | Approx IL minus | Success δ=0.04 | Success δ=0.05 | Closest pass δ=0.04 | Closest pass δ=0.05 |\n\
         |---|---|---|---|---|"
    );
    for (stage, name) in [("offline", "BC"), ("bc-dagger", "BC+DAgger"), ("teacher", "PPO state teacher")] {
        let Some(other) = find(stage) else { continue };
        let mut row = format!("| {name} ");
        for d in TEST_DENSITIES_PER_M2 {
            match (approx.at(d), other.at(d)) {
                (Some(a), Some(o)) => {
                    let (lo, hi) = eval::difference_interval_95((a.successes(), a.runs), (o.successes(), o.runs));
                    let _ = write!(row, "| {:+.2} ({lo:+.2} to {hi:+.2})", a.success_rate - o.success_rate);
                    if let Some(p) = PairedOutcomes::of(&approx.runs_at(d), &other.runs_at(d)) {
                        let _ = write!(row, "; {} / {}, {}", p.only_a, p.only_b, eval::p_text(p.mcnemar_exact_p()));
                    }
                    row.push(' ');
                }
                _ => row.push_str("| – "),
            }
        }
        for d in TEST_DENSITIES_PER_M2 {
            let pass = eval::paired_pass_differences_m(&approx.runs_at(d), &other.runs_at(d))
                .and_then(|v| PassComparison::of(&v));
            let _ = write!(row, "| {} ", pass.map_or("–".to_owned(), |c| c.text()));
        }
        let _ = writeln!(r, "{row}|");
    }
}

/// The held-out success of every method per test density with its 95 % Wilson interval, drawn into
/// `heldout/success.svg` (and `.png`) of `run_dir`; nothing without held-out forests.
fn plot_heldout_success(cfg: &PipelineConfig, run_dir: &Path, heldout: &[HeldoutResult]) -> Result<()> {
    if heldout.is_empty() {
        return Ok(());
    }
    let rows: Vec<(String, [Option<[f64; 3]>; 2])> = heldout
        .iter()
        .map(|h| {
            // The report's label up to its explanation in brackets.
            let label = h.report.policy.split(" (").next().unwrap_or_default().to_owned();
            let rate = |d| {
                h.report.at(d).map(|s| {
                    let (lo, hi) = s.success_interval_95();
                    [s.success_rate, lo, hi]
                })
            };
            (label, TEST_DENSITIES_PER_M2.map(rate))
        })
        .collect();
    let [d1, d2] = TEST_DENSITIES_PER_M2;
    evpilot_learn::bar_chart::interval_bars(
        &run_dir.join("heldout").join("success.svg"),
        &format!("Held-out success, run {} ({} forests per δ)", cfg.name, cfg.eval.heldout_forests_per_density),
        "success rate (bars) with its 95 % Wilson interval (whiskers)",
        [&format!("δ = {d1}"), &format!("δ = {d2}")],
        &rows,
    )?;
    Ok(())
}

/// The held-out forests' section: their plot, summary table and comparisons (nothing without them).
fn heldout_section(r: &mut String, heldout: &[HeldoutResult]) {
    let Some(first) = heldout.first() else { return };
    let per_density = first.report.per_density.first().map_or(0, |s| s.runs);
    let _ = writeln!(
        r,
        "\n## Held-out forests ({per_density} per δ)\n\n\
         The same policies, start, command and success rule on {per_density} more forests per δ (seeds from {}, \
         disjoint from the test forests and from the forests the teacher's checkpoints were chosen on; \
         `heldout/<stage>/eval.md` lists every run). The approx-IL student flies twice: with events, and through \
         F̂_S in the state-only simulator as the online stage trained it; the difference is what its online \
         training did not carry over to the event encoder's features.\n\n\
         ![held-out success per method and δ with 95 % intervals](heldout/success.svg)\n",
        eval::HELDOUT_SEED_BASE
    );
    summary_table(r, heldout.iter().map(|h| &h.report));
    comparisons(r, &|stage| crate::heldout::find(heldout, stage));
}

/// Summaries of the event stages for the report.
struct Stages<'a> {
    offline: &'a OfflineSummary,
    online: &'a OnlineSummary,
    baselines: &'a [(DaggerStart, OnlineTraining)],
    export: &'a ExportReport,
    sil: &'a SilSummary,
    heldout: &'a [HeldoutResult],
}

/// Where the main job's trained policies are.
struct PolicyDirs<'a> {
    teacher: &'a Path,
    offline: &'a Path,
    online: &'a Path,
    baselines: &'a [(DaggerStart, PathBuf)],
}

/// The policies the held-out stage flies, labelled as on the test forests.
fn heldout_methods(methods: &[Method], dirs: &PolicyDirs<'_>) -> Vec<HeldoutMethod> {
    let label =
        |stage: &str| methods.iter().find(|m| m.stage == stage).map_or(String::new(), |m| m.report.policy.clone());
    let method = |stage: &str, deps: StageDeps, policy: HeldoutPolicy| HeldoutMethod {
        stage: stage.to_owned(),
        label: label(stage),
        deps,
        policy,
    };
    let mut out = vec![
        method("teacher", StageDeps::TEACHER, HeldoutPolicy::Teacher(dirs.teacher.to_path_buf())),
        method("sim-eval", StageDeps::REFERENCE, HeldoutPolicy::Scripted),
        method("offline", StageDeps::OFFLINE, HeldoutPolicy::Student(OfflineFiles::in_dir(dirs.offline).student)),
        method("online", StageDeps::ONLINE, HeldoutPolicy::Student(OnlineFiles::in_dir(dirs.online).student)),
        HeldoutMethod {
            stage: "online-approx".into(),
            label: "Approx IL through F̂_S (state-only simulator, no events: what the online stage trains)".into(),
            deps: StageDeps::ONLINE,
            policy: HeldoutPolicy::Approximate(OnlineFiles::in_dir(dirs.online).student),
        },
    ];
    for (from, dir) in dirs.baselines {
        out.push(method(
            from.stage(),
            StageDeps::DAGGER,
            HeldoutPolicy::Student(evpilot_learn::dagger::student_path(dir)),
        ));
    }
    out
}
