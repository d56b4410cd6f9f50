//! `evpilot sil`: the exported student in the software-in-the-loop harness (in-process mode). On the
//! paper's 20 test forests, the event camera renders every step, the fixed-point blob runs through
//! `evpilot_core::policy` as on the companion computer, its command goes out as MSP bytes to the
//! simulated flight controller, and the FC drives the simulator. The float student it was exported
//! from flies the same loop beside it (same forests, same camera seeds), so the two success rates
//! differ only by quantisation. Per-step inference latency of the blob is recorded.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{Context, Result, bail};
use evpilot_core::blob::Blob;
use evpilot_export::student::fnv1a64;
use evpilot_hil::HilError;
use evpilot_hil::blob_pilot::BlobPilot;
use evpilot_hil::closed_loop::{EventPolicy, fly_msp_events};
use evpilot_hil::link::LinkFaults;
use evpilot_learn::LearnError;
use evpilot_learn::eval::{self, EvalReport};
use evpilot_learn::event_pilot::EventPilot;
use evpilot_sim::EnvModel;
use serde::{Deserialize, Serialize};

use crate::pipeline::{PipelineConfig, Stage, StageDeps, progress_bar, write_atomic};

/// Arguments of `evpilot sil`.
#[derive(Debug, clap::Args)]
pub struct SilArgs {
    /// Run config (TOML), e.g. `configs/quick.toml`.
    #[arg(long)]
    pub config: PathBuf,
    /// Directory that holds run directories.
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// The blob; default the run's `export/model.evb`.
    #[arg(long)]
    pub blob: Option<PathBuf>,
    /// The float student the blob was exported from (checked against the blob's model hash);
    /// default the run's `online/` student, else `offline/`.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Output directory; default `runs/<name>/sil-cli/`.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Per-step latency of the blob's policy step in the loop, ms.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct StepLatency {
    /// Steps measured.
    pub steps: usize,
    /// Median, ms.
    pub median_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
}

impl StepLatency {
    fn of(mut s: Vec<f64>) -> Self {
        s.sort_by(f64::total_cmp);
        let at = |q: f64| s.get(((s.len().max(1) - 1) as f64 * q).round() as usize).map_or(0.0, |v| v * 1e3);
        Self { steps: s.len(), median_ms: at(0.5), p99_ms: at(0.99) }
    }
}

/// What `evpilot sil` measured (`summary.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SilSummary {
    /// The blob flown.
    pub blob: String,
    /// The float student beside it.
    pub checkpoint: String,
    /// The blob through MSP and the simulated FC (`fixed/`).
    pub fixed: EvalReport,
    /// The float student through the same loop (`float/`).
    pub float: EvalReport,
    /// The blob's policy step in the loop (both CPUs busy with flights and rendering).
    pub latency: StepLatency,
    /// Wall time of the blob's flights, s.
    pub fixed_wall_s: f64,
    /// Wall time of the float student's flights, s.
    pub float_wall_s: f64,
}

/// The float student as an event policy.
struct FloatPilot(EventPilot);

impl EventPolicy for FloatPilot {
    fn reset(&mut self) {
        self.0.reset();
    }

    fn act(&mut self, counts: &[u16], obs: &[f32]) -> Result<[f32; 4], HilError> {
        Ok(self.0.act(counts, obs))
    }
}

fn learn_error(e: HilError) -> LearnError {
    match e {
        HilError::Sim(e) => LearnError::Sim(e),
        HilError::Events(e) => LearnError::Events(e),
        HilError::Policy(why) => LearnError::Data { path: "<policy>".into(), why },
    }
}

/// Flies the blob at `blob_path` and the float student at `checkpoint` through the in-process loop on
/// the 20 test forests; plots and trajectories into `out/fixed/` and `out/float/`.
pub fn sil(cfg: &PipelineConfig, blob_path: &Path, checkpoint: &Path, out: &Path) -> Result<SilSummary> {
    let bytes = std::fs::read(blob_path).with_context(|| format!("reading {}", blob_path.display()))?;
    let blob = Blob::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: not a valid blob ({e:?})", blob_path.display()))?;
    let ckpt = std::fs::read(checkpoint).with_context(|| format!("reading {}", checkpoint.display()))?;
    if blob.model_hash != fnv1a64(&ckpt) {
        bail!(
            "{} was exported from another checkpoint than {} (model hash {:016x} vs {:016x})",
            blob_path.display(),
            checkpoint.display(),
            blob.model_hash,
            fnv1a64(&ckpt)
        );
    }
    let model = EnvModel::new(cfg.sim.clone())?;
    let vector_obs = EventPilot::load(checkpoint)?.student().vector_obs_indices();
    let cases = eval::paper_cases();
    let latencies = Mutex::new(Vec::new());

    let bar = progress_bar(cases.len(), "sil: blob via MSP {bar:30} {pos}/{len} forests [{elapsed}]");
    let t0 = std::time::Instant::now();
    let fly_fixed = |case: &eval::EvalCase, scenario| {
        let mut arena = vec![0i8; blob.arena_len];
        let mut pilot =
            BlobPilot::new(blob.clone(), &mut arena, model.quad.scaling, vector_obs.clone()).map_err(learn_error)?;
        let run = fly_msp_events(&model, scenario, LinkFaults::default(), case.seed, case.seed, &mut pilot)
            .map_err(learn_error)?;
        latencies
            .lock()
            .map_err(|_| LearnError::Data { path: out.into(), why: "poisoned".into() })?
            .extend(&run.policy_step_s);
        Ok((run.samples, run.stats))
    };
    let label = "Approx IL student, int8 blob via MSP + simulated FC";
    let fixed = eval::evaluate_with(&model, label, &cases, &fly_fixed, Some(&out.join("fixed")), &|| bar.inc(1))?;
    bar.finish_and_clear();
    let fixed_wall_s = t0.elapsed().as_secs_f64();
    fixed.write(&out.join("fixed"))?;

    let bar = progress_bar(cases.len(), "sil: float via MSP {bar:30} {pos}/{len} forests [{elapsed}]");
    let t0 = std::time::Instant::now();
    let fly_float = |case: &eval::EvalCase, scenario| {
        let mut pilot = FloatPilot(EventPilot::load(checkpoint)?);
        let run = fly_msp_events(&model, scenario, LinkFaults::default(), case.seed, case.seed, &mut pilot)
            .map_err(learn_error)?;
        Ok((run.samples, run.stats))
    };
    let label = "Approx IL student, float via MSP + simulated FC";
    let float = eval::evaluate_with(&model, label, &cases, &fly_float, Some(&out.join("float")), &|| bar.inc(1))?;
    bar.finish_and_clear();
    let float_wall_s = t0.elapsed().as_secs_f64();
    float.write(&out.join("float"))?;
    let latency = StepLatency::of(latencies.into_inner().unwrap_or_default());
    Ok(SilSummary {
        blob: blob_path.display().to_string(),
        checkpoint: checkpoint.display().to_string(),
        fixed,
        float,
        latency,
        fixed_wall_s,
        float_wall_s,
    })
}

/// The main job's SIL stage: the `export` stage's blob and the checkpoint it came from, into
/// `runs/<name>/sil/`; skipped when done for the same config.
pub fn sil_stage(cfg: &PipelineConfig, run_dir: &Path, force: bool) -> Result<SilSummary> {
    let hash = cfg.stage_hash(StageDeps::EXPORT)?;
    let stage = Stage::new(run_dir, "sil", &hash);
    if !force && let Some(summary) = stage.finished_summary()? {
        tracing::info!("stage sil: output exists for config {hash}, skipped");
        return Ok(summary);
    }
    let export: crate::export_cmd::ExportReport = Stage::new(run_dir, "export", &hash)
        .finished_summary()?
        .context("the export stage has not run (evpilot run runs it before sil)")?;
    let summary = sil(cfg, &run_dir.join("export").join("model.evb"), Path::new(&export.checkpoint), &stage.dir)?;
    stage.finish(&summary)?;
    Ok(summary)
}

/// A few lines for the terminal.
pub fn summary_text(s: &SilSummary) -> String {
    let mut t = String::new();
    for r in [&s.fixed, &s.float] {
        t.push_str(&format!("{}:\n{}", r.policy, crate::teacher_cmd::summary_lines(r)));
    }
    t.push_str(&format!(
        "blob policy step in the loop: median {:.3} ms, p99 {:.3} ms over {} steps\n",
        s.latency.median_ms, s.latency.p99_ms, s.latency.steps
    ));
    t
}

/// Runs `evpilot sil`.
pub fn run(args: &SilArgs) -> Result<()> {
    let cfg = PipelineConfig::load(&args.config)?;
    let run_dir = args.runs_dir.join(&cfg.name);
    let blob = args.blob.clone().unwrap_or_else(|| run_dir.join("export").join("model.evb"));
    let checkpoint = match &args.checkpoint {
        Some(p) => p.clone(),
        None => crate::export_cmd::default_checkpoint(&run_dir)?,
    };
    let out = args.out.clone().unwrap_or_else(|| run_dir.join("sil-cli"));
    let summary = sil(&cfg, &blob, &checkpoint, &out)?;
    write_atomic(&out.join("summary.json"), serde_json::to_string_pretty(&summary)?.as_bytes())?;
    print!("{}", summary_text(&summary));
    println!("plots and trajectories: {}/fixed/, {}/float/", out.display(), out.display());
    Ok(())
}
