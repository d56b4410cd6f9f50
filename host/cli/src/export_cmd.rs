//! `evpilot export`: the student checkpoint → the fixed-point weight blob the flight computer runs.
//! Builds the exporter's float graph from the safetensors weights, checks it against the trainer's own
//! forward pass, calibrates every activation range on training episodes, writes the blob, and measures
//! float-vs-fixed action error on held-out episodes, each walked from its start through the deployed
//! step (`evpilot_core::policy`) so the ConvGRU state is exercised as in flight.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use evpilot_core::blob::Blob;
use evpilot_core::policy::Policy;
use evpilot_export::graph::{Graph, Ranges};
use evpilot_export::lower::node_quants;
use evpilot_export::onnx::Precision;
use evpilot_export::quantize::ActQuant;
use evpilot_export::split::ChannelSplit;
use evpilot_export::student::{BlockArch, StudentArch, Weights, calibrated_student_graph, fnv1a64, student_graph};
use evpilot_learn::dataset::Dataset;
use evpilot_learn::event_pilot::EventPilot;
use evpilot_learn::offline;
use evpilot_learn::sequences::EventSequences;
use evpilot_learn::student_model::Student;
use evpilot_sim::EnvModel;
use serde::{Deserialize, Serialize};

use crate::pipeline::{PipelineConfig, Stage, StageDeps, progress_bar, write_atomic};

/// Arguments of `evpilot export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Run config (TOML), e.g. `configs/quick.toml`: its dataset calibrates and checks the export.
    #[arg(long)]
    pub config: PathBuf,
    /// Directory that holds run directories.
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// Student checkpoint; default: the run's approximate-IL student (`online/`), else the offline one.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Blob to write; default `runs/<name>/export-cli/model.evb` (an `export.json` report goes beside
    /// it; the main job's own export is `runs/<name>/export/`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write the float network as ONNX (for onnxruntime / TensorRT; interface in docs/formats.md).
    #[arg(long)]
    pub onnx: Option<PathBuf>,
    /// Store the ONNX model's layer weights as 16-bit floats (cast to 32-bit inside the graph).
    #[arg(long, requires = "onnx")]
    pub onnx_f16: bool,
    /// Training shards whose episodes calibrate the activation ranges.
    #[arg(long, default_value_t = 2)]
    pub calibration_shards: usize,
    /// Held-out shards whose episodes measure the float-vs-fixed error.
    #[arg(long, default_value_t = 2)]
    pub check_shards: usize,
    /// Also measure, per op kind, the error when only that kind is rounded to int8 (float otherwise):
    /// which layers lose most.
    #[arg(long)]
    pub sensitivity: bool,
}

/// Action differences over a set of steps.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct ActionError {
    /// Mean |a − b| over steps and the 4 action values.
    pub mean_abs: f64,
    /// Largest |a − b|.
    pub max_abs: f64,
    /// Mean squared difference.
    pub mse: f64,
}

impl ActionError {
    fn of(a: &[[f32; 4]], b: &[[f32; 4]]) -> Self {
        let d: Vec<f64> = a.iter().zip(b).flat_map(|(x, y)| (0..4).map(|k| f64::from(x[k] - y[k]))).collect();
        let n = d.len().max(1) as f64;
        Self {
            mean_abs: d.iter().map(|v| v.abs()).sum::<f64>() / n,
            max_abs: d.iter().fold(0.0, |m, v| m.max(v.abs())),
            mse: d.iter().map(|v| v * v).sum::<f64>() / n,
        }
    }
}

/// What `evpilot export` measured (`export.json`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ExportReport {
    /// The float checkpoint.
    pub checkpoint: String,
    /// Its FNV-1a 64 hash, as recorded in the blob.
    pub model_hash: String,
    /// Blob size, bytes.
    pub blob_bytes: usize,
    /// Arena the blob needs, bytes.
    pub arena_bytes: usize,
    /// Multiply-accumulates per control step.
    pub macs_per_step: usize,
    /// Ops in the blob.
    pub ops: usize,
    /// Steps the ranges were calibrated on.
    pub calibration_steps: usize,
    /// Held-out steps of the checks.
    pub check_steps: usize,
    /// The exporter's float graph vs the trainer's forward pass (should be float rounding only).
    pub graph_vs_trainer: ActionError,
    /// The blob through the deployed step vs the float graph.
    pub fixed_vs_float: ActionError,
    /// Action MSE to the teacher's labels: the float student.
    pub float_teacher_mse: f64,
    /// Action MSE to the teacher's labels: the blob.
    pub fixed_teacher_mse: f64,
    /// MBConv blocks whose expanded tensors the blob holds in several int8 grids: groups per block
    /// (`evpilot_export::split`).
    #[serde(default)]
    pub channel_groups: BTreeMap<String, usize>,
    /// With `--sensitivity`: per op kind, the action error vs the float graph when only that kind's
    /// outputs are rounded to their int8 grid.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sensitivity: Vec<KindError>,
}

/// The action error caused by rounding one kind of op (see [`ExportReport::sensitivity`]).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct KindError {
    /// Op kind (`evpilot_export::graph::Op::kind`).
    pub kind: String,
    /// Nodes of that kind.
    pub nodes: usize,
    /// Action error vs the float graph.
    pub error: ActionError,
}

/// The exporter's view of a student: its MBConv blocks, input shapes and vector normalisation.
pub fn student_arch(student: &Student) -> StudentArch {
    let se = student.cfg.squeeze_excite;
    let blocks = student
        .cfg
        .blocks()
        .into_iter()
        .map(|b| BlockArch {
            name: b.name,
            kernel: b.kernel,
            stride: b.stride,
            expand: b.expansion != 1,
            squeeze_excite: se,
            residual: b.residual,
            gru: b.gru,
        })
        .collect();
    StudentArch {
        events_hwc: student.shapes.events_hwc,
        event_clip: student.cfg.event_clip,
        blocks,
        vector_norm: student.deployed_vector_norm(),
        // tch's BatchNorm default.
        bn_eps: 1e-5,
    }
}

/// Episodes of `shards` as (event counts, observation, teacher action) per step.
struct Episodes {
    seqs: EventSequences,
}

impl Episodes {
    fn load(ds: &Dataset, shards: &[usize]) -> Result<Self> {
        Ok(Self { seqs: EventSequences::from_dataset(ds, shards, true)? })
    }

    fn steps(&self) -> usize {
        self.seqs.rows()
    }

    /// Row `r`: counts, observation, teacher action.
    fn row(&self, r: usize) -> (&[u16], &[f32], &[f32]) {
        let n = self.seqs.stack_len();
        let sim = self.seqs.sim.as_ref().expect("loaded with labels");
        let d = sim.obs_dim;
        (&self.seqs.events[r * n..(r + 1) * n], &sim.obs[r * d..(r + 1) * d], &sim.action[r * 4..(r + 1) * 4])
    }
}

/// Runs `graph` on every step of `eps`, each episode from a fresh state, with the nodes `fake_quant`
/// names rounded to their int8 grid; hands every step's node values to `observe`.
fn walk(
    graph: &Graph,
    student: &Student,
    eps: &Episodes,
    fake_quant: &dyn Fn(usize) -> Option<ActQuant>,
    observe: &mut dyn FnMut(&[Vec<f32>]),
) -> Result<()> {
    for ep in &eps.seqs.episodes {
        let mut state = graph.initial_state();
        for r in ep.clone() {
            let (counts, obs, _) = eps.row(r);
            let events: Vec<f32> = counts.iter().map(|&c| f32::from(c)).collect();
            observe(&graph.run_with(&[&events, &student.deployed_vector(obs)], &mut state, fake_quant)?);
        }
    }
    Ok(())
}

/// Calibrates the ranges (min/max) of `graph` on every step of `eps`.
fn calibrate(graph: &Graph, student: &Student, eps: &Episodes) -> Result<Ranges> {
    let mut ranges = Ranges::new(graph);
    let bar = progress_bar(eps.steps(), "calibrating {bar:30} {pos}/{len} steps {elapsed}");
    walk(graph, student, eps, &|_| None, &mut |v| {
        ranges.observe(v);
        bar.inc(1);
    })?;
    bar.finish_and_clear();
    Ok(ranges)
}

/// Per op kind, the action error vs the float graph on `eps` when only that kind is rounded.
fn sensitivity(graph: &Graph, ranges: &Ranges, student: &Student, eps: &Episodes) -> Result<Vec<KindError>> {
    let quants = node_quants(graph, ranges);
    let kinds: BTreeSet<&str> = graph.nodes.iter().map(|n| n.op.kind()).collect();
    let actions = |fake_quant: &dyn Fn(usize) -> Option<ActQuant>| -> Result<Vec<[f32; 4]>> {
        let mut out = Vec::new();
        walk(graph, student, eps, fake_quant, &mut |v| {
            let a = &v[graph.output];
            out.push([a[0], a[1], a[2], a[3]]);
        })?;
        Ok(out)
    };
    let float = actions(&|_| None)?;
    let bar = progress_bar(kinds.len(), "sensitivity {bar:30} {pos}/{len} op kinds {elapsed}");
    let mut rows = Vec::new();
    for kind in kinds {
        let of_kind = |id: usize| graph.nodes[id].op.kind() == kind;
        let rounded = actions(&|id| of_kind(id).then_some(quants[id]))?;
        let nodes = (0..graph.nodes.len()).filter(|&id| of_kind(id)).count();
        rows.push(KindError { kind: kind.into(), nodes, error: ActionError::of(&rounded, &float) });
        bar.inc(1);
    }
    bar.finish_and_clear();
    rows.sort_by(|a, b| b.error.mean_abs.total_cmp(&a.error.mean_abs));
    Ok(rows)
}

/// Actions of the trainer's forward pass, the float graph and the blob on every step of `eps`, and the
/// teacher labels.
#[allow(clippy::type_complexity)]
fn check(
    graph: &Graph,
    blob_bytes: &[u8],
    pilot: &mut EventPilot,
    eps: &Episodes,
    model: &EnvModel,
) -> Result<(Vec<[f32; 4]>, Vec<[f32; 4]>, Vec<[f32; 4]>, Vec<[f32; 4]>)> {
    let blob = Blob::parse(blob_bytes).map_err(|e| anyhow::anyhow!("the written blob does not parse: {e:?}"))?;
    let mut arena = vec![0i8; blob.arena_len];
    let mut scratch = vec![0i8; eps.seqs.stack_len()];
    let deployed: Vec<Vec<f32>> = (0..eps.steps()).map(|r| pilot.student().deployed_vector(eps.row(r).1)).collect();
    let mut policy = Policy::new(blob, &mut arena, model.quad.scaling).map_err(|e| anyhow::anyhow!("policy: {e:?}"))?;
    let (mut trainer, mut float, mut fixed, mut teacher) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let bar = progress_bar(eps.steps(), "checking {bar:30} {pos}/{len} steps {elapsed}");
    for ep in &eps.seqs.episodes {
        pilot.reset();
        policy.reset();
        let mut state = graph.initial_state();
        for r in ep.clone() {
            let (counts, obs, label) = eps.row(r);
            trainer.push(pilot.act(counts, obs));
            let events: Vec<f32> = counts.iter().map(|&c| f32::from(c)).collect();
            let v = &deployed[r];
            let out = &graph.run(&[&events, v], &mut state)?[graph.output];
            float.push([out[0], out[1], out[2], out[3]]);
            let (cmd, prev, st) = ([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]], &v[7..]);
            let (action, _) =
                policy.step(counts, &mut scratch, cmd, prev, st).map_err(|e| anyhow::anyhow!("policy step: {e:?}"))?;
            fixed.push(action);
            teacher.push([label[0], label[1], label[2], label[3]]);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok((trainer, float, fixed, teacher))
}

/// The default checkpoint of a run: the approximate-IL student, else the offline one.
pub fn default_checkpoint(run_dir: &Path) -> Result<PathBuf> {
    ["online", "offline"]
        .iter()
        .map(|stage| run_dir.join(stage).join("student.safetensors"))
        .find(|p| p.exists())
        .with_context(|| {
            format!("no student in {} (run `evpilot offline` or `evpilot online` first)", run_dir.display())
        })
}

/// Runs `evpilot export`.
pub fn run(args: &ExportArgs) -> Result<()> {
    let cfg = PipelineConfig::load(&args.config)?;
    let run_dir = args.runs_dir.join(&cfg.name);
    let checkpoint = match &args.checkpoint {
        Some(p) => p.clone(),
        None => default_checkpoint(&run_dir)?,
    };
    let out = args.out.clone().unwrap_or_else(|| run_dir.join("export-cli").join("model.evb"));
    let shards = (args.calibration_shards, args.check_shards);
    let precision = if args.onnx_f16 { Precision::F16 } else { Precision::F32 };
    let onnx = args.onnx.as_deref().map(|p| (p, precision));
    let report = export(&cfg, &run_dir, &checkpoint, &out, shards, args.sensitivity, onnx)?;
    write_atomic(&out.with_file_name("export.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    print!("{}", report_text(&report, &out));
    if let Some(path) = &args.onnx {
        println!("wrote {} (float ONNX, {precision:?} weights, opset {})", path.display(), evpilot_export::onnx::OPSET);
    }
    Ok(())
}

/// Exports `checkpoint` to the blob `out` (and `export.json` beside it), calibrating on `shards.0`
/// training shards and checking on `shards.1` held-out shards of the run's dataset (and measuring the
/// per-kind sensitivity if asked); also the float ONNX model to `onnx` (path, weight precision) if
/// given.
pub fn export(
    cfg: &PipelineConfig,
    run_dir: &Path,
    checkpoint: &Path,
    out: &Path,
    (calibration_shards, check_shards): (usize, usize),
    with_sensitivity: bool,
    onnx: Option<(&Path, Precision)>,
) -> Result<ExportReport> {
    if calibration_shards == 0 || check_shards == 0 {
        bail!("--calibration-shards and --check-shards must be ≥ 1");
    }
    for dir in [Some(out), onnx.map(|(p, _)| p)]
        .into_iter()
        .flatten()
        .filter_map(Path::parent)
        .filter(|d| !d.as_os_str().is_empty())
    {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let bytes = std::fs::read(checkpoint).with_context(|| format!("reading {}", checkpoint.display()))?;
    let mut pilot = EventPilot::load(checkpoint)?;
    let student = pilot.student();
    let weights = Weights::from_safetensors(&bytes).with_context(|| checkpoint.display().to_string())?;
    let arch = student_arch(student);
    if let Some((path, precision)) = onnx {
        let graph = student_graph(&weights, &arch, &ChannelSplit::default())
            .with_context(|| format!("building the export graph of {}", checkpoint.display()))?
            .graph;
        let name = checkpoint.file_stem().map_or("student".into(), |s| s.to_string_lossy().into_owned());
        write_atomic(path, &evpilot_export::onnx::to_onnx(&graph, &name, precision)?)?;
    }

    let ds = Dataset::open(&run_dir.join("dataset")).context("the run's dataset calibrates the export")?;
    if ds.manifest.shapes.events_hwc != student.shapes.events_hwc {
        bail!(
            "the dataset has {:?} event stacks, the student {:?}",
            ds.manifest.shapes.events_hwc,
            student.shapes.events_hwc
        );
    }
    let (train, hold) = offline::split(ds.manifest.shards.len(), cfg.offline.holdout_fraction);
    let calib = Episodes::load(&ds, &train[..calibration_shards.min(train.len())])?;
    let (graph, ranges, split) = calibrated_student_graph(&weights, &arch, |g| calibrate(g, student, &calib))
        .with_context(|| format!("building the export graph of {}", checkpoint.display()))?;
    let hash = fnv1a64(&bytes);
    let blob_bytes = evpilot_export::lower::lower(&graph, &ranges, hash)?;
    let blob = Blob::parse(&blob_bytes).map_err(|e| anyhow::anyhow!("the written blob does not parse: {e:?}"))?;
    let (arena_bytes, macs, ops) = (blob.arena_len, blob.macs(), blob.n_ops());

    let held = Episodes::load(&ds, &hold[..check_shards.min(hold.len())])?;
    let model = EnvModel::new(cfg.sim.clone())?;
    let sensitivity = if with_sensitivity { sensitivity(&graph, &ranges, pilot.student(), &held)? } else { Vec::new() };
    let (trainer, float, fixed, teacher) = check(&graph, &blob_bytes, &mut pilot, &held, &model)?;
    let report = ExportReport {
        checkpoint: checkpoint.display().to_string(),
        model_hash: format!("{hash:016x}"),
        blob_bytes: blob_bytes.len(),
        arena_bytes,
        macs_per_step: macs,
        ops,
        calibration_steps: calib.steps(),
        check_steps: held.steps(),
        graph_vs_trainer: ActionError::of(&float, &trainer),
        fixed_vs_float: ActionError::of(&fixed, &float),
        float_teacher_mse: ActionError::of(&float, &teacher).mse,
        fixed_teacher_mse: ActionError::of(&fixed, &teacher).mse,
        channel_groups: split.group_counts().map(|(b, n)| (b.to_owned(), n)).collect(),
        sensitivity,
    };
    write_atomic(out, &blob_bytes)?;
    let companion = out.with_file_name("companion.toml");
    write_atomic(&companion, companion_template(&model, pilot.student().cfg.state, out).as_bytes())?;
    Ok(report)
}

/// A `companion.toml` for `evpilot-companion` flying the blob at `blob` on the run's platform: the
/// action scaling, control rate, event stack and state inputs the student was trained with, and
/// placeholders (UDP sources, an MSP serial port) to edit for the aircraft.
pub fn companion_template(model: &EnvModel, state: evpilot_learn::student::StateInputs, blob: &Path) -> String {
    let q = &model.quad;
    let cam = &model.cfg.camera;
    let state = serde_json::to_value(state).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default();
    let [rx, ry, rz] = q.scaling.rate_max_rad_s;
    format!(
        "# evpilot-companion configuration for {blob} (written by `evpilot export`).\n\
         # Run: evpilot-companion --config companion.toml --blob {blob}\n\
         # The [platform], [model], [control] rate and [events] stack come from the training run: keep them.\n\
         # Sources, the flight-controller port and the rates to match Betaflight's are placeholders.\n\n\
         [platform]\nmass_kg = {mass}\nthrust_max_total_n = {thrust}\nrate_max_rad_s = [{rx}, {ry}, {rz}]\n\
         gravity_mps2 = {g}\n\n\
         [model]\nstate_inputs = \"{state}\"\n\n\
         [control]\nrate_hz = {hz}\ncommand_world_mps = [{speed}, 0.0, 0.0]\n\n\
         [events]\n# \"aedat4\" (path = ...) replays a recording; \"udp\" takes live 16-byte events.\n\
         source = \"udp\"\nbind = \"0.0.0.0:7000\"\n\
         sensor_width = {w}\nsensor_height = {h}\ndownsample = {ds}\nbins = {bins}\n\n\
         [state]\n# \"mavlink\" reads ATTITUDE + LOCAL_POSITION_NED from a PX4/ArduPilot [fc].\n\
         source = \"udp\"\nbind = \"0.0.0.0:7001\"\n\n\
         [fc]\nprotocol = \"msp\"\ntransport = \"serial\"\nport = \"/dev/ttyTHS1\"\nbaud = 115200\n\
         # Betaflight ACTUAL rates: center = max with expo 0 makes the stick → rate map linear.\n\
         rates_center_deg_s = [670.0, 670.0, 670.0]\nrates_max_deg_s = [670.0, 670.0, 670.0]\n\
         rates_expo = [0.0, 0.0, 0.0]\nthrottle_min_us = 1050\nthrottle_max_us = 2000\n\n\
         [failsafe]\nstale_events_ms = {stale}\nstale_state_ms = {stale}\n\n\
         [log]\npath = \"flight-{{time}}.evlog\"\n",
        blob = blob.display(),
        mass = q.mass_kg,
        thrust = 4.0 * q.thrust_max_n(),
        g = q.gravity_mps2,
        hz = (1.0 / q.control_dt_s).round(),
        speed = model.cfg.task.eval_speed_mps,
        w = cam.width_px,
        h = cam.height_px,
        ds = cam.downsample,
        bins = cam.bins,
        stale = (3000.0 * q.control_dt_s).round(),
    )
}

/// Shards of the run's dataset the main job's export calibrates on and checks on.
const STAGE_SHARDS: (usize, usize) = (2, 2);

/// The main job's export stage: the approximate-IL student to `runs/<name>/export/model.evb` and
/// `model.onnx`, with its report as the stage summary; skipped when done for the same config.
pub fn export_stage(cfg: &PipelineConfig, run_dir: &Path, force: bool) -> Result<ExportReport> {
    let hash = cfg.stage_hash(StageDeps::EXPORT)?;
    let stage = Stage::new(run_dir, "export", &hash);
    if !force && let Some(summary) = stage.finished_summary()? {
        tracing::info!("stage export: output exists for config {hash}, skipped");
        return Ok(summary);
    }
    let checkpoint = default_checkpoint(run_dir)?;
    let (blob, onnx) = (stage.dir.join("model.evb"), stage.dir.join("model.onnx"));
    let report = export(cfg, run_dir, &checkpoint, &blob, STAGE_SHARDS, false, Some((&onnx, Precision::F32)))?;
    stage.finish(&report)?;
    Ok(report)
}

/// A few lines for the terminal.
fn report_text(r: &ExportReport, out: &Path) -> String {
    let e = |a: &ActionError| format!("mean |Δa| {:.5}, max {:.5}, MSE {:.2e}", a.mean_abs, a.max_abs, a.mse);
    let mut sens = String::new();
    if !r.sensitivity.is_empty() {
        sens.push_str("only one op kind rounded to int8, vs the float graph:\n");
        for k in &r.sensitivity {
            sens.push_str(&format!("  {:>10} ({:>3} nodes): {}\n", k.kind, k.nodes, e(&k.error)));
        }
    }
    if !r.channel_groups.is_empty() {
        let blocks: Vec<String> = r.channel_groups.iter().map(|(b, n)| format!("{b} {n}")).collect();
        sens.push_str(&format!("expanded tensors in channel groups: {}\n", blocks.join(", ")));
    }
    sens + &format!(
        "wrote {} ({} bytes; arena {} bytes; {} ops; {:.2} M MACs per step)\n\
         calibrated on {} steps; checked on {} held-out steps from each episode's start:\n\
         float graph vs trainer: {}\n\
         blob vs float:          {}\n\
         action MSE to the teacher: float {:.5}, blob {:.5}\n",
        out.display(),
        r.blob_bytes,
        r.arena_bytes,
        r.ops,
        r.macs_per_step as f64 / 1e6,
        r.calibration_steps,
        r.check_steps,
        e(&r.graph_vs_trainer),
        e(&r.fixed_vs_float),
        r.float_teacher_mse,
        r.fixed_teacher_mse,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_learn::student::StudentConfig;
    use evpilot_learn::student_model::{MapScales, StudentShapes};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const HWC: [usize; 3] = [12, 16, 4];

    /// The companion.toml the export writes parses in the companion with the run's action scaling,
    /// event stack and state inputs.
    #[test]
    fn the_companion_template_parses_with_the_runs_contracts() {
        use evpilot_companion::config::{CompanionConfig, StateInputs as CompanionState};
        use evpilot_learn::student::StateInputs;
        let cfg =
            PipelineConfig::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/quick.toml"))).unwrap();
        let model = EnvModel::new(cfg.sim.clone()).unwrap();
        for (state, companion_state) in
            [(StateInputs::NoVelocities, CompanionState::NoVelocities), (StateInputs::Full, CompanionState::Full)]
        {
            let text = companion_template(&model, state, Path::new("runs/quick/export/model.evb"));
            let c = CompanionConfig::from_toml_str(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
            assert_eq!(c.model.state_inputs, companion_state);
            assert_eq!(c.scaling(), model.quad.scaling);
            assert_eq!(c.event_spec(), model.cfg.camera.spec(model.quad.control_dt_s));
            assert_eq!(c.model.state_inputs.len(), state.obs_indices().len());
        }
    }

    /// A small student of the real architecture (squeeze-excite, two ConvGRUs, full state inputs)
    /// with BatchNorm statistics and weights perturbed away from their initial values, saved to disk.
    fn saved_student(path: &Path) {
        let cfg = StudentConfig {
            width_mult: 0.25,
            stages: 3,
            conv_gru_after: vec![2, 3],
            feature_dim: 8,
            projection_hidden: 16,
            approx_hidden: vec![16],
            aux_hidden: vec![16],
            vector_width: 16,
            fusion_width: 32,
            head_hidden: 16,
            ..StudentConfig::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let obs: Vec<f32> = (0..33 * 50).map(|i| rng.random_range(-2.0..2.0) * (1.0 + (i % 33) as f32 * 0.2)).collect();
        let norm = Student::fit_obs_norm(&obs, 33);
        let shapes = StudentShapes { events_hwc: HWC, obs_dim: 33, band_len: 24, distance_bins: 10 };
        let scales = MapScales { band_m: 10.0, distance_m: 10.0 };
        let s = Student::new(&cfg, shapes, norm, scales, 5, tch::Device::Cpu).unwrap();
        // Every value drawn from the seeded generator (not LibTorch's initialisation), so the golden
        // blob depends on nothing but this code; BatchNorm statistics away from (0, 1) so that folding
        // matters.
        tch::no_grad(|| {
            // Sorted: the var store's map has no fixed order, the draws must.
            let vars: std::collections::BTreeMap<String, tch::Tensor> = s.nets.vs.variables().into_iter().collect();
            for (name, mut t) in vars {
                let size = t.size();
                let fan_in = (t.numel() / (size[0].max(1) as usize)).max(1) as f32;
                let (offset, spread) = match name.rsplit('.').next() {
                    Some("running_var") => (1.2, 1.6),
                    Some("running_mean") => (0.0, 0.8),
                    Some("weight") if name.contains(".bn.") => (1.0, 0.8),
                    Some("weight") => (0.0, 5.0 / fan_in.sqrt()),
                    _ => (0.0, 0.4),
                };
                let values: Vec<f32> = (0..t.numel()).map(|_| offset + spread * rng.random_range(-0.5..0.5)).collect();
                t.copy_(&tch::Tensor::from_slice(&values).view(size.as_slice()));
            }
        });
        s.checkpoint().save(path).unwrap();
    }

    /// The tiny student saved in a fresh directory `<tmp>/<name>-<pid>/`: the directory, the
    /// trainer's pilot and the weights the exporter reads.
    fn tiny_student(name: &str) -> (PathBuf, EventPilot, Weights) {
        let dir = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("student.safetensors");
        saved_student(&path);
        let pilot = EventPilot::load(&path).unwrap();
        let weights = Weights::from_safetensors(&std::fs::read(&path).unwrap()).unwrap();
        (dir, pilot, weights)
    }

    fn random_step(rng: &mut ChaCha8Rng) -> (Vec<u16>, Vec<f32>) {
        let counts = (0..HWC.iter().product::<usize>())
            .map(|_| if rng.random_bool(0.3) { rng.random_range(0..12) } else { 0 })
            .collect();
        let obs = (0..33).map(|_| rng.random_range(-3.0..3.0)).collect();
        (counts, obs)
    }

    #[test]
    fn the_exported_graph_is_the_trainers_network_and_the_blob_follows_it() {
        let (dir, mut pilot, weights) = tiny_student("evpilot-export");
        let graph = student_graph(&weights, &student_arch(pilot.student()), &ChannelSplit::default()).unwrap().graph;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let episodes: Vec<Vec<(Vec<u16>, Vec<f32>)>> =
            (0..3).map(|_| (0..8).map(|_| random_step(&mut rng)).collect()).collect();
        let events = |c: &[u16]| c.iter().map(|&v| f32::from(v)).collect::<Vec<f32>>();

        // Float graph vs the trainer's forward pass, recurrent state included.
        let mut ranges = Ranges::new(&graph);
        let mut float = Vec::new();
        for ep in &episodes {
            pilot.reset();
            let mut state = graph.initial_state();
            for (counts, obs) in ep {
                let want = pilot.act(counts, obs);
                let values = graph.run(&[&events(counts), &pilot.student().deployed_vector(obs)], &mut state).unwrap();
                let got = &values[graph.output];
                for k in 0..4 {
                    assert!((got[k] - want[k]).abs() < 1e-4, "action {k}: graph {} vs trainer {}", got[k], want[k]);
                }
                float.push([got[0], got[1], got[2], got[3]]);
                ranges.observe(&values);
            }
        }
        assert!(float.iter().flatten().any(|a| a.abs() > 0.1), "a degenerate student hides errors");

        // The ONNX export under onnxruntime (the real peer), its states fed back step by step: f32
        // weights within float rounding (measured 3.7e-7), f16 weights within their rounding (11
        // significant bits; measured 9.7e-4).
        for (precision, tol) in [(Precision::F32, 1e-5), (Precision::F16, 5e-3)] {
            let onnx = dir.join(format!("student-{precision:?}.onnx"));
            std::fs::write(&onnx, evpilot_export::onnx::to_onnx(&graph, "tiny-student", precision).unwrap()).unwrap();
            let feed: Vec<Vec<serde_json::Value>> = episodes
            .iter()
            .map(|ep| {
                ep.iter()
                    .map(|(c, obs)| serde_json::json!({"input0": events(c), "input1": pilot.student().deployed_vector(obs)}))
                    .collect()
            })
            .collect();
            let lines = evpilot_tests::python_peer(
                "onnx_ort.py",
                &[onnx.display().to_string()],
                &serde_json::json!({ "episodes": feed }).to_string(),
            );
            assert_eq!(lines.len(), float.len());
            let mut worst = 0.0f32;
            for (line, want) in lines.iter().zip(&float) {
                let got: Vec<f32> = serde_json::from_str(line).unwrap();
                for k in 0..4 {
                    worst = worst.max((got[k] - want[k]).abs());
                }
            }
            assert!(worst < tol, "{precision:?}: onnxruntime vs float graph {worst}");
            if precision == Precision::F16 {
                assert!(worst > 0.0, "f16 weights change something");
            }
        }

        // The blob through the deployed step, on the same episodes (calibrated on them).
        let bytes = evpilot_export::lower::lower(&graph, &ranges, 1).unwrap();
        let scaling = EnvModel::new(Default::default()).unwrap().quad.scaling;
        let worst = fixed_vs_float(&bytes, &episodes, pilot.student(), &float);
        // About 30 int8 layers with two recurrent ConvGRUs: measured 0.038 on this net (5 LSB of the
        // tanh output); the quick student's held-out figure is in docs/results.md.
        assert!(worst < 0.1, "worst |fixed − float| {worst}");

        // The golden vectors the core checks on every target: the exporter writes the same bytes, and
        // the deployed step gives the same actions (`EVPILOT_BLESS=1` rewrites them).
        let golden = golden_text(&bytes, &episodes, pilot.student(), scaling);
        let dir_golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../firmware/core/tests/golden");
        let (blob_path, text_path) = (dir_golden.join("tiny-student.evb"), dir_golden.join("tiny-student.txt"));
        if std::env::var_os("EVPILOT_BLESS").is_some() {
            std::fs::write(&blob_path, &bytes).unwrap();
            std::fs::write(&text_path, &golden).unwrap();
        }
        assert!(std::fs::read(&blob_path).unwrap() == bytes, "the exporter no longer writes the golden blob");
        assert!(
            std::fs::read_to_string(&text_path).unwrap() == golden,
            "the deployed step no longer gives the golden actions"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Building the expanded tensors per channel group is a reparametrisation: the same network on
    /// the same recurrent episodes (groups interleaved, so every weight that follows is reordered).
    #[test]
    fn channel_groups_leave_the_network_as_it_was() {
        let (dir, pilot, weights) = tiny_student("evpilot-export-split");
        let arch = student_arch(pilot.student());
        let plain = student_graph(&weights, &arch, &ChannelSplit::default()).unwrap();
        assert!(!plain.expanded.is_empty(), "the tiny student has expansions");
        // Channel c of every expansion in group c mod 3.
        let interleaved = |e: &evpilot_export::split::Expanded| {
            let c = plain.graph.nodes[e.pre].hwc[2];
            (e.block.clone(), (0..3).map(|g| (g..c).step_by(3).collect()).collect())
        };
        let split = ChannelSplit::from_groups(plain.expanded.iter().map(interleaved).collect());
        let graph = student_graph(&weights, &arch, &split).unwrap().graph;
        let more = graph.nodes.len() - plain.graph.nodes.len();
        assert_eq!(more, plain.expanded.len() * 8, "two more expansions, SiLUs, depthwise and concats per block");

        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let episodes: Vec<Vec<(Vec<u16>, Vec<f32>)>> =
            (0..3).map(|_| (0..8).map(|_| random_step(&mut rng)).collect()).collect();
        let events = |c: &[u16]| c.iter().map(|&v| f32::from(v)).collect::<Vec<f32>>();
        let (mut worst, mut ranges, mut float) = (0.0f32, Ranges::new(&graph), Vec::new());
        for ep in &episodes {
            let (mut a, mut b) = (plain.graph.initial_state(), graph.initial_state());
            for (counts, obs) in ep {
                let inputs = [&events(counts)[..], &pilot.student().deployed_vector(obs)];
                let want = &plain.graph.run(&inputs, &mut a).unwrap()[plain.graph.output];
                let values = graph.run(&inputs, &mut b).unwrap();
                let got = &values[graph.output];
                worst = got.iter().zip(want).fold(worst, |m, (x, y)| m.max((x - y).abs()));
                float.push([got[0], got[1], got[2], got[3]]);
                ranges.observe(&values);
            }
        }
        // Float rounding only (sums in another order); a misplaced channel moves actions by ~0.1.
        assert!(worst < 1e-5, "split vs plain {worst}");

        // Its blob (the groups' concatenations included) through the deployed step, within the bound
        // of the unsplit one.
        let bytes = evpilot_export::lower::lower(&graph, &ranges, 1).unwrap();
        let worst = fixed_vs_float(&bytes, &episodes, pilot.student(), &float);
        assert!(worst < 0.1, "worst |fixed − float| {worst}");

        // Groups that miss a channel are refused.
        let mut bad = interleaved(&plain.expanded[0]);
        bad.1[0].pop();
        let err = student_graph(&weights, &arch, &ChannelSplit::from_groups([bad].into())).unwrap_err();
        assert!(matches!(err, evpilot_export::student::StudentError::Split(_)), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The largest |blob − float| action over `episodes` (8 steps each, `float` their float actions)
    /// with the blob `bytes` through the deployed step, each episode from a fresh state.
    fn fixed_vs_float(
        bytes: &[u8],
        episodes: &[Vec<(Vec<u16>, Vec<f32>)>],
        student: &Student,
        float: &[[f32; 4]],
    ) -> f32 {
        let blob = Blob::parse(bytes).unwrap();
        let mut arena = vec![0i8; blob.arena_len];
        let scaling = EnvModel::new(Default::default()).unwrap().quad.scaling;
        let mut policy = Policy::new(blob, &mut arena, scaling).unwrap();
        let mut scratch = vec![0i8; HWC.iter().product()];
        let mut worst = 0.0f32;
        for (ep, want) in episodes.iter().zip(float.chunks(8)) {
            policy.reset();
            for ((counts, obs), want) in ep.iter().zip(want) {
                let v = student.deployed_vector(obs);
                let (a, _) =
                    policy.step(counts, &mut scratch, [v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]], &v[7..]).unwrap();
                worst = a.iter().zip(want).fold(worst, |m, (x, y)| m.max((x - y).abs()));
            }
        }
        worst
    }

    /// The golden-vector file of `firmware/core/tests/golden.rs`: per step whether it starts a
    /// sequence, the event counts, the deployed vector and the action (as `f32` bit patterns).
    fn golden_text(
        bytes: &[u8],
        episodes: &[Vec<(Vec<u16>, Vec<f32>)>],
        student: &Student,
        scaling: evpilot_core::ActionScaling,
    ) -> String {
        let blob = Blob::parse(bytes).unwrap();
        let mut arena = vec![0i8; blob.arena_len];
        let mut policy = Policy::new(blob, &mut arena, scaling).unwrap();
        let mut scratch = vec![0i8; HWC.iter().product()];
        let hex = |v: &[f32]| v.iter().map(|x| format!("{:08x}", x.to_bits())).collect::<Vec<_>>().join(" ");
        let mut out = String::from("evpilot-golden-v1\n");
        for ep in episodes {
            policy.reset();
            for (k, (counts, obs)) in ep.iter().enumerate() {
                let v = student.deployed_vector(obs);
                let (a, _) =
                    policy.step(counts, &mut scratch, [v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]], &v[7..]).unwrap();
                let counts: Vec<String> = counts.iter().map(u16::to_string).collect();
                out.push_str(&format!("step {}\ncounts {}\n", u8::from(k == 0), counts.join(" ")));
                out.push_str(&format!("vector {}\naction {}\n", hex(&v), hex(&a)));
            }
        }
        out
    }
}
