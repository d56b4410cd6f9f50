//! `evpilot experiment paper --preset quick`: the paper's tables in one run. It runs the main job
//! (Table 1 and every stage it needs), the ablations on top of it — BC without real-world data and
//! approximate IL without the offline alignment (Table 4, with the held-out action MSE and feature L1
//! of every student), the trainable parts of the decoder (Table 2), the state-input levels (Table 3
//! and the table without state: offline and online training again for each level, sharing the base
//! run's teacher, dataset and real-world set through hard links) — and the training-time figure
//! (preprocess vs policy stage per method). Output: `runs/<name>/experiment/report.md` and
//! `training-time.svg`/`.png`; every number comes from this run's stages, which are skipped when done.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use evpilot_learn::dataset::Dataset;
use evpilot_learn::eval::EvalReport;
use evpilot_learn::offline::{self, HoldoutMetrics};
use evpilot_learn::online::Trainable;
use evpilot_learn::sequences::EventSequences;
use evpilot_learn::student::StateInputs;
use evpilot_learn::student_model::Student;
use evpilot_sim::testset::TEST_DENSITIES_PER_M2;

use crate::dagger_cmd::DaggerStart;
use crate::offline_cmd::offline_stage;
use crate::online_cmd::{Variant, online_stage};
use crate::pipeline::{PipelineConfig, write_atomic};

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
    crate::run::main_job(&config, &args.runs_dir, force)?;
    let teacher = EvalReport::read(&run_dir.join("teacher").join("eval").join("eval.json"))?;
    let (_, bc) = offline_stage(&cfg, &run_dir, cfg.offline.use_real, true, force)?;
    let base = Variant::of(&cfg);
    let (online_dir, approx) = online_stage(&cfg, &run_dir, base, true, force)?;
    let mut baselines = Vec::new();
    for from in [DaggerStart::Offline, DaggerStart::Scratch] {
        baselines.push((from, crate::dagger_cmd::dagger_stage(&cfg, &run_dir, from, None, force)?.1));
    }

    // Table 4: without real-world data, without the offline alignment; held-out metrics for each.
    let (_, bc_no_real) = offline_stage(&cfg, &run_dir, !cfg.offline.use_real, true, force)?;
    let no_align = Variant { align: !base.align, ..base };
    let (no_align_dir, approx_no_align) = online_stage(&cfg, &run_dir, no_align, true, force)?;
    let ds = Dataset::open(&run_dir.join("dataset"))?;
    let (_, hold_idx) = offline::split(ds.manifest.shards.len(), cfg.offline.holdout_fraction);
    let hold = EventSequences::from_dataset(&ds, &hold_idx, true)?;
    let lanes = cfg.offline.eval_lanes;
    let approx_hold = holdout_of(&online_dir.join("student.safetensors"), &hold, lanes)?;
    let no_align_hold = holdout_of(&no_align_dir.join("student.safetensors"), &hold, lanes)?;

    // Table 2: the trained part of the decoder.
    let mut trainable = Vec::new();
    for part in [Trainable::Biases, Trainable::LastLayer, Trainable::Decoder, Trainable::VectorFusion] {
        let (_, s) = online_stage(&cfg, &run_dir, Variant { trainable: part, ..base }, true, force)?;
        trainable.push((part, s.training.eval));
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
        let (_, off) = offline_stage(&v, &dir, v.offline.use_real, true, force)?;
        let (_, on) = online_stage(&v, &dir, base, true, force)?;
        levels.push((state, label, off, on));
    }

    let out = run_dir.join("experiment");
    std::fs::create_dir_all(&out)?;
    let mut r = String::new();
    let _ = writeln!(
        r,
        "# evpilot experiment `paper`, run `{}`\n\nConfig hash `{}`, seed {}; the paper's 20 test forests (10 per δ, \
         fixed seeds); every number from this run's stages (`{}`). Success rates come with their 95 % Wilson \
         interval in brackets where a table has room: with 10 forests per δ it spans about ±0.25.\n",
        cfg.name,
        cfg.hash()?,
        cfg.seed,
        run_dir.display()
    );
    let [d1, d2] = TEST_DENSITIES_PER_M2;
    let _ = writeln!(
        r,
        "## Table 1: simulation results\n\n| Method | Training input | Success δ={d1} | Mean vel. [m/s] | Success δ={d2} | Mean vel. [m/s] |\n|---|---|---|---|---|---|"
    );
    let dagger = |f: DaggerStart| baselines.iter().find(|(b, _)| *b == f).map(|(_, s)| &s.eval);
    let rows: [(&str, &str, Option<&EvalReport>); 5] = [
        ("BC", "Off. event", Some(&bc.eval)),
        ("DAgger", "On. event", dagger(DaggerStart::Scratch)),
        ("BC+DAgger", "Off. event + on. event", dagger(DaggerStart::Offline)),
        ("Approx IL", "Off. event + on. state", Some(&approx.training.eval)),
        ("State teacher", "On. state + dist. map", Some(&teacher)),
    ];
    for (name, input, rep) in rows {
        if let Some(rep) = rep {
            let _ = writeln!(r, "| {name} | {input} {}{}|", cells(rep, d1), cells(rep, d2));
        }
    }
    if let Some((_, _, off, on)) = levels.iter().find(|l| l.0 == StateInputs::None) {
        let _ = writeln!(
            r,
            "\n## Without quadrotor state\n\n| Method | Success δ={d1} | Mean vel. [m/s] |\n|---|---|---|\n| BC {}|\n| Approx IL {}|",
            cells(&off.eval, d1),
            cells(&on.training.eval, d1)
        );
    }
    let _ = writeln!(
        r,
        "\n## Table 2: trainable decoder parameters (approx IL)\n\n| Trained | Mean distance [m] | Mean vel. [m/s] | Success δ={d1} | Success δ={d2} |\n|---|---|---|---|---|"
    );
    for (part, rep) in &trainable {
        let vel = rep.runs.iter().map(|x| x.mean_speed_mps).sum::<f64>() / rep.runs.len().max(1) as f64;
        let success = |d| rep.at(d).map_or(f64::NAN, |s| s.success_rate);
        let _ = writeln!(
            r,
            "| {part:?} | {:.1} | {vel:.2} | {:.2} | {:.2} |",
            mean_distance_m(rep),
            success(d1),
            success(d2)
        );
    }
    let _ = writeln!(
        r,
        "\n## Table 3: state information (approx IL)\n\n| State inputs | Success δ={d1} | Mean vel. [m/s] | Success δ={d2} | Mean vel. [m/s] |\n|---|---|---|---|---|"
    );
    for (_, label, _, on) in &levels {
        let _ = writeln!(r, "| {label} {}{}|", cells(&on.training.eval, d1), cells(&on.training.eval, d2));
    }
    let _ = writeln!(
        r,
        "| with state ({:?}) {}{}|",
        cfg.student.state,
        cells(&approx.training.eval, d1),
        cells(&approx.training.eval, d2)
    );
    let _ = writeln!(
        r,
        "\n## Table 4: alignment ablation (held-out shards: {} rows)\n\n| Method | Success δ={d1} | Action MSE event–teacher | Action MSE approx.–teacher | Feature L1 event–approx. |\n|---|---|---|---|---|",
        bc.holdout.rows
    );
    let real_label = |use_real: bool| if use_real { "BC" } else { "BC w/o real-world data" };
    let align_label = |align: bool| if align { "Approx IL" } else { "Approx IL w/o offline alignment" };
    let t4: [(String, &EvalReport, &HoldoutMetrics); 4] = [
        (real_label(!cfg.offline.use_real).into(), &bc_no_real.eval, &bc_no_real.holdout),
        (real_label(cfg.offline.use_real).into(), &bc.eval, &bc.holdout),
        (align_label(no_align.align).into(), &approx_no_align.training.eval, &no_align_hold),
        (align_label(base.align).into(), &approx.training.eval, &approx_hold),
    ];
    for (name, rep, h) in &t4 {
        let success = rep.at(d1).map_or(f64::NAN, |s| s.success_rate);
        let _ = writeln!(
            r,
            "| {name} | {success:.2} | {:.4} | {:.4} | {:.4} |",
            h.event_action_mse, h.approx_action_mse, h.feature_l1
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
    evpilot_learn::curve::stacked_bars(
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

fn dagger_wall(baselines: &[(DaggerStart, crate::online_cmd::OnlineTraining)], from: DaggerStart) -> f64 {
    baselines.iter().find(|(b, _)| *b == from).map_or(0.0, |(_, s)| s.train_wall_s)
}
