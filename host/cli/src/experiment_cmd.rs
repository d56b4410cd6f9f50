//! `evpilot experiment paper --preset quick`: the paper's tables in one run. It runs the main job
//! (Table 1 and every stage it needs), the ablations on top of it — BC without real-world data and
//! approximate IL without the offline alignment (Table 4, with the held-out action MSE and feature L1
//! of every student), the trainable parts of the decoder (Table 2), the state-input levels (Table 3
//! and the table without state: offline and online training again for each level, sharing the base
//! run's teacher, dataset and real-world set through hard links) — and the training-time figure
//! (preprocess vs policy stage per method). Every table also gives the success of its policies on the
//! config's held-out forests (`crate::heldout`), where the 95 % intervals are narrow enough to tell
//! the rows apart. Output: `runs/<name>/experiment/report.md` and `training-time.svg`/`.png`; every
//! number comes from this run's stages, which are skipped when done.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use evpilot_learn::dataset::Dataset;
use evpilot_learn::eval::{self, EvalReport};
use evpilot_learn::offline::{self, HoldoutMetrics, OfflineFiles};
use evpilot_learn::online::{OnlineFiles, Trainable};
use evpilot_learn::sequences::EventSequences;
use evpilot_learn::student::StateInputs;
use evpilot_learn::student_model::Student;
use evpilot_sim::testset::TEST_DENSITIES_PER_M2;

use crate::dagger_cmd::DaggerStart;
use crate::heldout::{self, HeldoutMethod, HeldoutPolicy, heldout_stage};
use crate::offline_cmd::offline_stage;
use crate::online_cmd::{Variant, online_stage};
use crate::pipeline::{PipelineConfig, StageDeps, write_atomic};

/// Which experiment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Experiment {
    /// Every table and the training-time figure of the paper.
    Paper,
}

/// Arguments of `evpilot experiment`.
#[derive(Debug, clap::Args)]
pub struct ExperimentArgs {
    /// The experiment.
    #[arg(value_enum)]
    pub which: Experiment,
    /// Preset: `configs/<preset>.toml`.
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// A config file instead of a preset.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Directory that holds run directories.
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// Re-run stages even when their output exists for the same config hash.
    #[arg(long)]
    pub force: bool,
}

/// The state levels of Table 3 besides the base run's, with their directory tags and labels.
const STATE_LEVELS: [(StateInputs, &str, &str); 4] = [
    (StateInputs::None, "state-none", "w/o state"),
    (StateInputs::NoVelocities, "state-no-vel", "w/o velocities"),
    (StateInputs::NoLinearVelocity, "state-no-lin-vel", "w/o translational velocity"),
    (StateInputs::NoAngularVelocity, "state-no-ang-vel", "w/o angular velocity"),
];

/// Hard-links every file under `from` into `to` (same tree), replacing nothing that exists.
fn link_tree(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
    for entry in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
        let entry = entry?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if entry.file_type()?.is_dir() {
            link_tree(&src, &dst)?;
        } else if !dst.exists() {
            std::fs::hard_link(&src, &dst)
                .with_context(|| format!("linking {} to {}", src.display(), dst.display()))?;
        }
    }
    Ok(())
}

/// Success (with its 95 % interval) and mean velocity at δ = `d`, as table cells.
fn cells(r: &EvalReport, d: f64) -> String {
    r.at(d).map_or("| – | – ".into(), |s| format!("| {} | {:.2} ", s.success_text(), s.mean_velocity_mps))
}

/// Success on the held-out forests at δ = `d` with its 95 % interval, as a table cell (`–` when the
/// config flies none).
fn heldout_cell(r: Option<&EvalReport>, d: f64) -> String {
    r.and_then(|r| r.at(d)).map_or("| – ".into(), |s| format!("| {} ", s.success_text()))
}

/// The held-out columns of Tables 1–3: success at both test densities, then the median closest pass
/// of the successes at both (m).
fn heldout_cells(r: Option<&EvalReport>) -> String {
    let pass = |d| format!("| {} ", eval::metres(r.and_then(|r| r.at(d)).and_then(|s| s.median_closest_pass_m)));
    let [d1, d2] = TEST_DENSITIES_PER_M2;
    format!("{}{}{}{}", heldout_cell(r, d1), heldout_cell(r, d2), pass(d1), pass(d2))
}

/// The header cells and separators of [`heldout_cells`].
fn heldout_header() -> (String, &'static str) {
    let [d1, d2] = TEST_DENSITIES_PER_M2;
    (
        format!(
            "| Held-out success δ={d1} | Held-out success δ={d2} | Held-out closest pass δ={d1} [m] \
             | Held-out closest pass δ={d2} [m] |"
        ),
        "---|---|---|---|",
    )
}

/// The held-out evaluation of the student that the stage in `dir` trained (`file` inside it): its
/// stage name is the directory's.
fn student_method(dir: &Path, file: PathBuf, label: &str, deps: StageDeps) -> HeldoutMethod {
    HeldoutMethod { stage: stage_of(dir), label: label.to_owned(), deps, policy: HeldoutPolicy::Student(file) }
}

/// The stage name (directory name) of `dir`.
fn stage_of(dir: &Path) -> String {
    dir.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned())
}

/// Mean distance flown (progress along the command) over every test forest, m.
fn mean_distance_m(r: &EvalReport) -> f64 {
    r.runs.iter().map(|x| x.progress_m).sum::<f64>() / r.runs.len().max(1) as f64
}

/// Held-out Table 4 metrics of the student saved at `path`.
fn holdout_of(path: &Path, hold: &EventSequences, lanes: usize) -> Result<HoldoutMetrics> {
    let student = Student::load(path, tch::Device::Cpu)?;
    Ok(offline::holdout_metrics(&student, hold, lanes)?)
}

/// Runs `evpilot experiment`.
pub fn run(args: &ExperimentArgs) -> Result<()> {
    let Experiment::Paper = args.which;
    let config = args.config.clone().unwrap_or_else(|| PathBuf::from(format!("configs/{}.toml", args.preset)));
    let cfg = PipelineConfig::load(&config)?;
    let force = args.force;
    let run_dir = args.runs_dir.join(&cfg.name);

    // Table 1 and everything it rests on.
    let mut held = crate::run::main_job(&config, &args.runs_dir, force)?;
    let teacher = EvalReport::read(&run_dir.join("teacher").join("eval").join("eval.json"))?;
    let (bc_dir, bc) = offline_stage(&cfg, &run_dir, cfg.offline.use_real, true, force)?;
    let base = Variant::of(&cfg);
    let (online_dir, approx) = online_stage(&cfg, &run_dir, base, true, force)?;
    let mut baselines = Vec::new();
    for from in [DaggerStart::Offline, DaggerStart::Scratch] {
        let (dir, s) = crate::dagger_cmd::dagger_stage(&cfg, &run_dir, from, None, true, force)?;
        baselines.push((from, s, stage_of(&dir)));
    }
    // The ablation students on the held-out forests, besides the main job's (`held`).
    let mut held_methods = Vec::new();

    // Table 4: without real-world data, without the offline alignment; held-out metrics for each.
    let (bc_no_real_dir, bc_no_real) = offline_stage(&cfg, &run_dir, !cfg.offline.use_real, true, force)?;
    let no_align = Variant { align: !base.align, ..base };
    let (no_align_dir, approx_no_align) = online_stage(&cfg, &run_dir, no_align, true, force)?;
    let bc_no_real_file = OfflineFiles::in_dir(&bc_no_real_dir).student;
    held_methods.push(student_method(&bc_no_real_dir, bc_no_real_file, &bc_no_real.eval.policy, StageDeps::OFFLINE));
    let no_align_file = OnlineFiles::in_dir(&no_align_dir).student;
    let no_align_label = &approx_no_align.training.eval.policy;
    held_methods.push(student_method(&no_align_dir, no_align_file, no_align_label, StageDeps::ONLINE));
    let ds = Dataset::open(&run_dir.join("dataset"))?;
    let (_, hold_idx) = offline::split(ds.manifest.shards.len(), cfg.offline.holdout_fraction);
    let hold = EventSequences::from_dataset(&ds, &hold_idx, true)?;
    let lanes = cfg.offline.eval_lanes;
    let approx_hold = holdout_of(&online_dir.join("student.safetensors"), &hold, lanes)?;
    let no_align_hold = holdout_of(&no_align_dir.join("student.safetensors"), &hold, lanes)?;

    // Table 2: the trained part of the decoder.
    let mut trainable = Vec::new();
    for part in [Trainable::Biases, Trainable::LastLayer, Trainable::Decoder, Trainable::VectorFusion] {
        let (dir, s) = online_stage(&cfg, &run_dir, Variant { trainable: part, ..base }, true, force)?;
        if heldout::find(&held, &stage_of(&dir)).is_none() && held_methods.iter().all(|m| m.stage != stage_of(&dir)) {
            let label = &s.training.eval.policy;
            held_methods.push(student_method(&dir, OnlineFiles::in_dir(&dir).student, label, StageDeps::ONLINE));
        }
        trainable.push((part, s.training.eval, stage_of(&dir)));
    }

    // Table 3 and the table without state: each level trained offline and online again.
    let mut levels = Vec::new();
    for (state, tag, label) in STATE_LEVELS {
        let mut v = cfg.clone();
        v.name = format!("{}-{tag}", cfg.name);
        v.student.state = state;
        let dir = args.runs_dir.join(&v.name);
        for shared in ["teacher", "dataset", "real"] {
            let from = run_dir.join(shared);
            if from.exists() {
                link_tree(&from, &dir.join(shared))?;
            }
        }
        write_atomic(&dir.join("config.resolved.toml"), v.resolved_toml()?.as_bytes())?;
        let (off_dir, off) = offline_stage(&v, &dir, v.offline.use_real, true, force)?;
        let (on_dir, on) = online_stage(&v, &dir, base, true, force)?;
        let level_methods = [
            student_method(&off_dir, OfflineFiles::in_dir(&off_dir).student, &off.eval.policy, StageDeps::OFFLINE),
            student_method(&on_dir, OnlineFiles::in_dir(&on_dir).student, &on.training.eval.policy, StageDeps::ONLINE),
        ];
        let held = heldout_stage(&v, &dir, &level_methods, force)?;
        let [off_held, on_held] = [&off_dir, &on_dir].map(|d| heldout::find(&held, &stage_of(d)).cloned());
        levels.push(Level { state, label, off, on, off_held, on_held });
    }
    held.extend(heldout_stage(&cfg, &run_dir, &held_methods, force)?);
    let held_of = |dir: &Path| heldout::find(&held, &stage_of(dir));

    let out = run_dir.join("experiment");
    std::fs::create_dir_all(&out)?;
    let mut r = String::new();
    let _ = writeln!(
        r,
        "# evpilot experiment `paper`, run `{}`\n\nConfig hash `{}`, seed {}; the paper's 20 test forests (10 per δ, \
         fixed seeds); every number from this run's stages (`{}`). Success rates come with their 95 % Wilson \
         interval in brackets where a table has room: with 10 forests per δ it spans about ±0.25. The \
         held-out columns fly the same policies on {} forests per δ (seeds from {}; `heldout/<stage>/` in \
         each run directory), where the interval is narrower.\n",
        cfg.name,
        cfg.hash()?,
        cfg.seed,
        run_dir.display(),
        cfg.eval.heldout_forests_per_density,
        evpilot_learn::eval::HELDOUT_SEED_BASE
    );
    let [d1, d2] = TEST_DENSITIES_PER_M2;
    let (held_head, held_sep) = heldout_header();
    let _ = writeln!(
        r,
        "## Table 1: simulation results\n\n| Method | Training input | Success δ={d1} | Mean vel. [m/s] | Success δ={d2} | Mean vel. [m/s] \
         {held_head}\n|---|---|---|---|---|---|{held_sep}"
    );
    let dagger =
        |f: DaggerStart| baselines.iter().find(|(b, ..)| *b == f).map(|(_, s, stage)| (&s.eval, stage.as_str()));
    let rows: [Table1Row<'_>; 5] = [
        ("BC", "Off. event", Some((&bc.eval, &stage_of(&bc_dir)))),
        ("DAgger", "On. event", dagger(DaggerStart::Scratch)),
        ("BC+DAgger", "Off. event + on. event", dagger(DaggerStart::Offline)),
        ("Approx IL", "Off. event + on. state", Some((&approx.training.eval, &stage_of(&online_dir)))),
        ("State teacher", "On. state + dist. map", Some((&teacher, "teacher"))),
    ];
    for (name, input, row) in rows {
        if let Some((rep, stage)) = row {
            let h = heldout::find(&held, stage);
            let _ = writeln!(r, "| {name} | {input} {}{}{}|", cells(rep, d1), cells(rep, d2), heldout_cells(h));
        }
    }
    if let Some(l) = levels.iter().find(|l| l.state == StateInputs::None) {
        let _ = writeln!(
            r,
            "\n## Without quadrotor state\n\n| Method | Success δ={d1} | Mean vel. [m/s] | Held-out success δ={d1} |\n\
             |---|---|---|---|\n| BC {}{}|\n| Approx IL {}{}|",
            cells(&l.off.eval, d1),
            heldout_cell(l.off_held.as_ref(), d1),
            cells(&l.on.training.eval, d1),
            heldout_cell(l.on_held.as_ref(), d1)
        );
    }
    let _ = writeln!(
        r,
        "\n## Table 2: trainable decoder parameters (approx IL)\n\n| Trained | Mean distance [m] | Mean vel. [m/s] | Success δ={d1} | Success δ={d2} \
         {held_head}\n|---|---|---|---|---|{held_sep}"
    );
    for (part, rep, stage) in &trainable {
        let vel = rep.runs.iter().map(|x| x.mean_speed_mps).sum::<f64>() / rep.runs.len().max(1) as f64;
        let success = |d| rep.at(d).map_or(f64::NAN, |s| s.success_rate);
        let h = heldout::find(&held, stage);
        let _ = writeln!(
            r,
            "| {part:?} | {:.1} | {vel:.2} | {:.2} | {:.2} {}|",
            mean_distance_m(rep),
            success(d1),
            success(d2),
            heldout_cells(h)
        );
    }
    let _ = writeln!(
        r,
        "\n## Table 3: state information (approx IL)\n\n| State inputs | Success δ={d1} | Mean vel. [m/s] | Success δ={d2} | Mean vel. [m/s] \
         {held_head}\n|---|---|---|---|---|{held_sep}"
    );
    for l in &levels {
        let (rep, h) = (&l.on.training.eval, l.on_held.as_ref());
        let _ = writeln!(r, "| {} {}{}{}|", l.label, cells(rep, d1), cells(rep, d2), heldout_cells(h));
    }
    let h = held_of(&online_dir);
    let _ = writeln!(
        r,
        "| with state ({:?}) {}{}{}|",
        cfg.student.state,
        cells(&approx.training.eval, d1),
        cells(&approx.training.eval, d2),
        heldout_cells(h)
    );
    let _ = writeln!(
        r,
        "\n## Table 4: alignment ablation (held-out shards: {} rows)\n\n| Method | Success δ={d1} | Held-out success δ={d1} \
         | Action MSE event–teacher | Action MSE approx.–teacher | Feature L1 event–approx. |\n|---|---|---|---|---|---|",
        bc.holdout.rows
    );
    let real_label = |use_real: bool| if use_real { "BC" } else { "BC w/o real-world data" };
    let align_label = |align: bool| if align { "Approx IL" } else { "Approx IL w/o offline alignment" };
    let t4: [(String, &EvalReport, &Path, &HoldoutMetrics); 4] = [
        (real_label(!cfg.offline.use_real).into(), &bc_no_real.eval, &bc_no_real_dir, &bc_no_real.holdout),
        (real_label(cfg.offline.use_real).into(), &bc.eval, &bc_dir, &bc.holdout),
        (align_label(no_align.align).into(), &approx_no_align.training.eval, &no_align_dir, &no_align_hold),
        (align_label(base.align).into(), &approx.training.eval, &online_dir, &approx_hold),
    ];
    for (name, rep, dir, h) in &t4 {
        let success = rep.at(d1).map_or(f64::NAN, |s| s.success_rate);
        let _ = writeln!(
            r,
            "| {name} | {success:.2} {}| {:.4} | {:.4} | {:.4} |",
            heldout_cell(held_of(dir), d1),
            h.event_action_mse,
            h.approx_action_mse,
            h.feature_l1
        );
    }

    // Training time: preprocess (dataset, real-world set, offline training, h_S) vs policy stage.
    let teacher_path = run_dir.join("teacher").join("teacher.safetensors");
    let (_, dataset_s) = crate::dataset_cmd::dataset_stage(&cfg, &run_dir, &teacher_path)?;
    let preprocess = dataset_s + bc.real_wall_s + bc.train_wall_s;
    let bars: Vec<(String, [f64; 2])> = vec![
        ("BC".into(), [preprocess, 0.0]),
        ("DAgger".into(), [0.0, dagger_wall(&baselines, DaggerStart::Scratch)]),
        ("BC+DAgger".into(), [preprocess, dagger_wall(&baselines, DaggerStart::Offline)]),
        ("Approx IL".into(), [preprocess + bc.features_wall_s, approx.training.train_wall_s]),
    ];
    let _ = writeln!(
        r,
        "\n## Training time on this machine\n\n![training time](training-time.svg)\n\n| Method | Preprocess [s] | Policy stage [s] |\n|---|---|---|"
    );
    for (name, [pre, pol]) in &bars {
        let _ = writeln!(r, "| {name} | {pre:.1} | {pol:.1} |");
    }
    evpilot_learn::bar_chart::stacked_bars(
        &out.join("training-time.svg"),
        &format!("Training time, run {}", cfg.name),
        "wall time [s]",
        ["preprocess (dataset, real-world set, offline training)", "policy stage (online training)"],
        &bars,
    )?;
    let path = out.join("report.md");
    write_atomic(&path, r.as_bytes())?;
    println!("{r}");
    println!("wrote {}", path.display());
    Ok(())
}

fn dagger_wall(baselines: &[(DaggerStart, crate::online_cmd::OnlineTraining, String)], from: DaggerStart) -> f64 {
    baselines.iter().find(|(b, ..)| *b == from).map_or(0.0, |(_, s, _)| s.train_wall_s)
}

/// A Table 1 row: method, training input, and its test-forest report with the stage name of its
/// held-out evaluation (none when the stage was not run).
type Table1Row<'a> = (&'a str, &'a str, Option<(&'a EvalReport, &'a str)>);

/// One state level of Table 3: its offline and online summaries and held-out evaluations.
struct Level {
    state: StateInputs,
    label: &'static str,
    off: crate::offline_cmd::OfflineSummary,
    on: crate::online_cmd::OnlineSummary,
    off_held: Option<EvalReport>,
    on_held: Option<EvalReport>,
}
