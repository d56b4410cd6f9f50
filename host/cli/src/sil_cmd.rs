//! `evpilot sil`: the exported student in the software-in-the-loop harness (in-process mode). On the
//! paper's 20 test forests, the event camera renders every step, the fixed-point blob runs through
//! `evpilot_core::policy` as on the companion computer, its command goes out as MSP bytes to the
//! simulated flight controller, and the FC drives the simulator. The float student it was exported
//! from flies the same loop beside it (same forests, same camera seeds), so the two success rates
//! differ only by quantisation. Per-step inference latency of the blob is recorded.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{Context, Result, bail};
use evpilot_core::blob::{Blob, crc32};
use evpilot_core::flight_log::{self, LogHeader, LogRecord, Protocol};
use evpilot_export::student::fnv1a64;
use evpilot_hil::HilError;
use evpilot_hil::blob_pilot::BlobPilot;
use evpilot_hil::closed_loop::{EventPolicy, fly_msp_events};
use evpilot_hil::fault_check::Expected;
use evpilot_hil::process::{FcProtocol, ProcessSetup, fly_process};
use evpilot_hil::sitl::{Conventions, GyroYaw, PositionField};
use evpilot_hil::sitl_bridge::{BridgeConfig, SitlAddrs, SitlBridge};
use evpilot_hil::sitl_fc::LoopbackSitl;
use evpilot_learn::LearnError;
use evpilot_learn::eval::{self, EvalReport};
use evpilot_learn::event_pilot::EventPilot;
use evpilot_sim::EnvModel;
use serde::{Deserialize, Serialize};

use crate::pipeline::{PipelineConfig, Stage, StageDeps, progress_bar, write_atomic};
use crate::sil_faults::{FaultArgs, FaultReport};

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
    /// Process-level mode: the real `evpilot-companion` binary flies the blob (events, state and
    /// lockstep ticks over UDP, MSP over a PTY), one forest at a time at 50 Hz on the wall clock; a
    /// flight log per forest in the companion's format. Into `<out>/process/`.
    #[arg(long)]
    pub process: bool,
    /// The companion binary (default: `evpilot-companion` beside this executable; build it with
    /// `cargo build --release -p evpilot-companion`).
    #[arg(long)]
    pub companion: Option<PathBuf>,
    /// Process-level mode without holding 50 Hz (as fast as the companion answers).
    #[arg(long)]
    pub no_real_time: bool,
    /// The flight controller. Process-level mode: `msp` (Betaflight-style; state over UDP) or
    /// `mavlink` (PX4-style; it streams the state). In-process: `msp` (the simulated FC), or the
    /// Betaflight SITL protocol — `betaflight-sitl` (a SITL binary you built with `make TARGET=SITL`
    /// and started; see docs/sil.md) or `sitl-sim` (our simulated FC behind the same UDP protocol).
    #[arg(long, default_value = "msp", value_parser = ["msp", "mavlink", "betaflight-sitl", "sitl-sim"])]
    pub fc: String,
    /// `--fc betaflight-sitl`: the SITL's address (state to port 9003, RC to 9004; it sends motors
    /// to port 9002 here).
    #[arg(long, default_value = "127.0.0.1")]
    pub sitl_host: std::net::IpAddr,
    /// `--fc betaflight-sitl`: how the build reads the gyro's yaw — `legacy` (Betaflight's default)
    /// or `gazebo` (builds with ENABLE_GAZEBO_BRIDGE).
    #[arg(long, default_value = "legacy", value_parser = ["legacy", "gazebo"])]
    pub sitl_gyro_yaw: String,
    /// `--fc betaflight-sitl`: the position field — `geodetic` (virtual-GPS builds, the default
    /// with USE_GPS) or `ned` (metres from the start).
    #[arg(long, default_value = "geodetic", value_parser = ["geodetic", "ned"])]
    pub sitl_position: String,
    /// Forest seeds to fly instead of the paper's 20 test forests (comma-separated), e.g. to compare
    /// the blob with the float student on more forests than the test set has.
    #[arg(long, value_delimiter = ',')]
    pub seeds: Vec<u64>,
    /// Tree densities for `--seeds`, trees/m² (comma-separated; default 0.04,0.05).
    #[arg(long, value_delimiter = ',')]
    pub density: Vec<f64>,
    /// Faults to inject, and the pass criteria they are judged by.
    #[command(flatten)]
    pub faults: FaultArgs,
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
    /// With faults injected: the blob's flights judged by their pass criteria.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub faults: Option<FaultReport>,
}

/// The float student as an event policy; like the blob (`BlobPilot`), it reads its own last action as
/// the previous action, as the companion does.
struct FloatPilot {
    pilot: EventPilot,
    prev_action: Option<[f32; 4]>,
    obs: Vec<f32>,
}

impl EventPolicy for FloatPilot {
    fn reset(&mut self) {
        self.pilot.reset();
        self.prev_action = None;
    }

    fn act(&mut self, counts: &[u16], obs: &[f32]) -> Result<[f32; 4], HilError> {
        use evpilot_sim::observation::PREV_ACTION;
        self.obs.clear();
        self.obs.extend_from_slice(obs);
        if let (Some(a), Some(dst)) = (self.prev_action, self.obs.get_mut(PREV_ACTION..PREV_ACTION + 4)) {
            dst.copy_from_slice(&a);
        }
        let a = self.pilot.act(counts, &self.obs);
        self.prev_action = Some(a);
        Ok(a)
    }
}

fn learn_error(e: HilError) -> LearnError {
    match e {
        HilError::Sim(e) => LearnError::Sim(e),
        HilError::Events(e) => LearnError::Events(e),
        HilError::Policy(why) => LearnError::Data { path: "<policy>".into(), why },
        HilError::Process(why) => LearnError::Data { path: "<companion>".into(), why },
        HilError::Config(why) => LearnError::Data { path: "<[fc] config>".into(), why },
    }
}

/// Flies the blob at `blob_path` and the float student at `checkpoint` through the in-process loop on
/// `cases` (the stage: the 20 test forests); plots and trajectories into `out/fixed/` and `out/float/`.
pub fn sil(
    cfg: &PipelineConfig,
    (blob_path, checkpoint): (&Path, &Path),
    cases: &[eval::EvalCase],
    faults: &FaultArgs,
    out: &Path,
) -> Result<SilSummary> {
    let link = faults.in_process()?;
    let verdicts = Mutex::new(Vec::new());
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
    let period_ms = (model.quad.control_dt_s * 1000.0).round() as u32;
    let vector_obs = EventPilot::load(checkpoint)?.student().vector_obs_indices();
    let latencies = Mutex::new(Vec::new());
    let control_hz = (1.0 / model.quad.control_dt_s).round() as u16;
    let header = LogHeader { blob_crc: crc32(&bytes), control_hz, protocol: Protocol::Msp, start_unix_s: 0 };

    let bar = progress_bar(cases.len(), "sil: blob via MSP {bar:30} {pos}/{len} forests [{elapsed}]");
    let t0 = std::time::Instant::now();
    let fly_fixed = |case: &eval::EvalCase, scenario| {
        let mut arena = vec![0i8; blob.arena_len];
        let mut pilot =
            BlobPilot::new(blob.clone(), &mut arena, model.quad.scaling, vector_obs.clone()).map_err(learn_error)?;
        let run = fly_msp_events(&model, &cfg.fc, scenario, link, case.seed ^ faults.fault_seed, case.seed, &mut pilot)
            .map_err(learn_error)?;
        latencies.lock().map_err(|_| poisoned(out))?.extend(&run.policy_step_s);
        let log = out.join("fixed").join("flights").join(format!("forest-{:02}.evlog", case.index));
        write_flight_log(&log, &header, &run.log).map_err(|e| LearnError::Data { path: log, why: format!("{e:#}") })?;
        if faults.any() {
            let verdict = Expected::of_link(&link, &cfg.fc, period_ms).judge(&run, &[], (&[], &[]), period_ms);
            verdicts.lock().map_err(|_| poisoned(out))?.push((case.index, verdict));
        }
        Ok((run.samples, run.stats).into())
    };
    let label = "Approx IL student, int8 blob via MSP + simulated FC";
    let fixed = eval::evaluate_with(&model, label, cases, &fly_fixed, Some(&out.join("fixed")), &|| bar.inc(1))?;
    bar.finish_and_clear();
    let fixed_wall_s = t0.elapsed().as_secs_f64();
    fixed.write(&out.join("fixed"))?;

    let bar = progress_bar(cases.len(), "sil: float via MSP {bar:30} {pos}/{len} forests [{elapsed}]");
    let t0 = std::time::Instant::now();
    let fly_float = |case: &eval::EvalCase, scenario| {
        let mut pilot = FloatPilot { pilot: EventPilot::load(checkpoint)?, prev_action: None, obs: Vec::new() };
        let run = fly_msp_events(&model, &cfg.fc, scenario, link, case.seed ^ faults.fault_seed, case.seed, &mut pilot)
            .map_err(learn_error)?;
        Ok((run.samples, run.stats).into())
    };
    let label = "Approx IL student, float via MSP + simulated FC";
    let float = eval::evaluate_with(&model, label, cases, &fly_float, Some(&out.join("float")), &|| bar.inc(1))?;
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
        faults: faults.any().then(|| FaultReport::of(faults, verdicts)),
    })
}

/// Writes a flight log in the companion's format: `header`, then `records`.
fn write_flight_log(path: &Path, header: &LogHeader, records: &[LogRecord]) -> Result<()> {
    let mut bytes = header.encode().to_vec();
    records.iter().for_each(|r| bytes.extend_from_slice(&r.encode()));
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    write_atomic(path, &bytes)
}

fn poisoned(out: &Path) -> LearnError {
    LearnError::Data { path: out.into(), why: "poisoned".into() }
}

/// The main job's SIL stage: the `export` stage's blob and the checkpoint it came from, into
/// `runs/<name>/sil/`; skipped when done for the same config.
pub fn sil_stage(cfg: &PipelineConfig, run_dir: &Path, force: bool) -> Result<SilSummary> {
    let hash = cfg.stage_hash(StageDeps::SIL)?;
    let stage = Stage::new(run_dir, "sil", &hash);
    if !force && let Some(summary) = stage.finished_summary()? {
        tracing::info!("stage sil: output exists for config {hash}, skipped");
        return Ok(summary);
    }
    let export_hash = cfg.stage_hash(StageDeps::EXPORT)?;
    let export: crate::export_cmd::ExportReport = Stage::new(run_dir, "export", &export_hash)
        .finished_summary()?
        .context("the export stage has not run (evpilot run runs it before sil)")?;
    let blob = run_dir.join("export").join("model.evb");
    let checkpoint = Path::new(&export.checkpoint);
    let summary = sil(cfg, (&blob, checkpoint), &eval::paper_cases(), &FaultArgs::default(), &stage.dir)?;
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

/// What `evpilot sil --process` measured (`process/summary.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ProcessSummary {
    /// The blob flown.
    pub blob: String,
    /// The companion binary.
    pub companion: String,
    /// Whether the harness held 50 Hz on the wall clock.
    pub real_time: bool,
    /// The blob flown by the companion process.
    pub fixed: EvalReport,
    /// Round trip per step (events, state and tick out → MSP frame back), over all flights.
    pub round_trip: StepLatency,
    /// Steps flown.
    pub steps: usize,
    /// Steps whose round trip overran the control period.
    pub late_steps: usize,
    /// Fraction of steps inside the control period.
    pub on_time_fraction: f64,
    /// With faults injected: the flights judged by their pass criteria.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub faults: Option<FaultReport>,
}

/// Flies the blob at `blob_path` with the companion binary `companion` in the process-level loop on
/// `cases`, one at a time; reports, plots and flight logs into `out`.
pub fn sil_process(
    cfg: &PipelineConfig,
    (blob_path, checkpoint): (&Path, &Path),
    cases: &[eval::EvalCase],
    companion: &Path,
    (real_time, protocol): (bool, FcProtocol),
    faults: &FaultArgs,
    out: &Path,
) -> Result<ProcessSummary> {
    // Bad flags fail here, before the first flight.
    faults.process(0)?;
    let verdicts = Mutex::new(Vec::new());
    let model = EnvModel::new(cfg.sim.clone())?;
    let period_ms = (model.quad.control_dt_s * 1000.0).round() as u32;
    let state = EventPilot::load(checkpoint)?.student().cfg.state;
    let state_inputs = serde_json::to_value(state)?.as_str().unwrap_or_default().to_owned();
    let flights = Mutex::new(Vec::new());
    let bar = progress_bar(cases.len(), "sil: companion process {bar:30} {pos}/{len} forests [{elapsed}]");
    let fly = |case: &eval::EvalCase, scenario| {
        let setup = ProcessSetup {
            companion: companion.to_path_buf(),
            blob: blob_path.to_path_buf(),
            state_inputs: state_inputs.clone(),
            work_dir: out.join("flights").join(format!("forest-{:02}", case.index)),
            real_time,
            faults: faults.process(case.seed).map_err(|e| LearnError::Data { path: out.into(), why: e.to_string() })?,
            protocol,
            fc: cfg.fc,
        };
        let p = fly_process(&model, scenario, case.seed, &setup).map_err(learn_error)?;
        if faults.any() {
            let log =
                std::fs::read(&p.log).map_err(|e| LearnError::Data { path: p.log.clone(), why: e.to_string() })?;
            let records = flight_log::records(&log)
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| LearnError::Data { path: p.log.clone(), why: format!("{e:?}") })?;
            let expected = Expected::of_process(&setup.faults, protocol, &cfg.fc, period_ms);
            let verdict = expected.judge(&p.run, &records, (&p.mav_modes, &p.events_on_time), period_ms);
            verdicts.lock().map_err(|_| poisoned(out))?.push((case.index, verdict));
        }
        let (samples, stats) = (p.run.samples.clone(), p.run.stats);
        flights.lock().map_err(|_| poisoned(out))?.push(p);
        Ok((samples, stats).into())
    };
    let label = match protocol {
        FcProtocol::Msp => "Approx IL student, int8 blob in the evpilot-companion process (MSP)",
        FcProtocol::Mavlink => "Approx IL student, int8 blob in the evpilot-companion process (MAVLink)",
    };
    // One flight at a time: each holds the control rate against the wall clock.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let fixed = pool.install(|| eval::evaluate_with(&model, label, cases, &fly, Some(out), &|| bar.inc(1)))?;
    bar.finish_and_clear();
    fixed.write(out)?;
    let flights = flights.into_inner().unwrap_or_default();
    let round_trips: Vec<f64> = flights.iter().flat_map(|p| p.run.policy_step_s.iter().copied()).collect();
    let late_steps = flights.iter().map(|p| p.late_steps).sum();
    let steps = round_trips.len();
    Ok(ProcessSummary {
        blob: blob_path.display().to_string(),
        companion: companion.display().to_string(),
        real_time,
        fixed,
        round_trip: StepLatency::of(round_trips),
        steps,
        late_steps,
        on_time_fraction: if steps == 0 { 0.0 } else { 1.0 - late_steps as f64 / steps as f64 },
        faults: faults.any().then(|| FaultReport::of(faults, verdicts)),
    })
}

/// What `evpilot sil --fc betaflight-sitl|sitl-sim` measured (`<fc>/summary.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SitlSummary {
    /// The blob flown.
    pub blob: String,
    /// The flight controller: `betaflight-sitl at ADDR` or `sitl-sim`.
    pub fc: String,
    /// The blob through the SITL protocol (`fixed/`).
    pub fixed: EvalReport,
    /// The float student it was exported from through the same loop (`float/`).
    pub float: EvalReport,
    /// The blob's policy step in the loop.
    pub latency: StepLatency,
    /// State packet → motor packet, over all flights.
    pub round_trip: StepLatency,
    /// State packets sent (arming holds included).
    pub state_packets: u64,
}

/// Where a SITL-protocol flight controller comes from.
pub enum SitlFcSource {
    /// A Betaflight SITL binary at these addresses.
    Betaflight(SitlAddrs),
    /// Our simulated FC behind the protocol, started on loopback for each flight.
    Simulated,
}

/// Flies the blob at `blob_path` and the float student at `checkpoint` it came from through the
/// Betaflight SITL protocol on `cases`, one flight at a time: the policy in-process, its
/// commands as RC packets, the FC's motor packets driving the rotors; reports and plots into
/// `out/fixed/` and `out/float/`.
pub fn sil_sitl(
    cfg: &PipelineConfig,
    (blob_path, checkpoint): (&Path, &Path),
    cases: &[eval::EvalCase],
    source: &SitlFcSource,
    bridge_cfg: BridgeConfig,
    out: &Path,
) -> Result<SitlSummary> {
    let bytes = std::fs::read(blob_path).with_context(|| format!("reading {}", blob_path.display()))?;
    let blob = Blob::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: not a valid blob ({e:?})", blob_path.display()))?;
    let model = EnvModel::new(cfg.sim.clone())?;
    let vector_obs = EventPilot::load(checkpoint)?.student().vector_obs_indices();
    let betaflight = match source {
        SitlFcSource::Betaflight(addrs) => {
            let b = SitlBridge::bind(&model, *addrs, bridge_cfg).map_err(learn_error)?;
            if b.motors_reversed() {
                tracing::warn!("the rotors spin opposite to Betaflight's default: set yaw_motors_reversed = ON");
            }
            Some(b)
        }
        SitlFcSource::Simulated => None,
    };
    let measured = Mutex::new((Vec::new(), Vec::new(), 0u64));
    // One flight through the SITL: Betaflight's bridge, or a fresh simulated FC per flight.
    let fly_one = |case: &eval::EvalCase, scenario, pilot: &mut dyn EventPolicy, record: bool| {
        let simulated = match &betaflight {
            Some(_) => None,
            None => Some(LoopbackSitl::start(&model, bridge_cfg).map_err(learn_error)?),
        };
        let bridge = betaflight
            .as_ref()
            .or(simulated.as_ref().map(LoopbackSitl::bridge))
            .ok_or_else(|| LearnError::Data { path: out.into(), why: "no SITL bridge".into() })?;
        let (run, steps_s) = bridge.fly_events(&model, scenario, case.seed, pilot).map_err(learn_error)?;
        if record {
            let mut m = measured.lock().map_err(|_| poisoned(out))?;
            m.0.extend(steps_s);
            m.1.extend(&run.round_trip_s);
            m.2 += run.state_packets;
        }
        Ok((run.samples, run.stats).into())
    };
    let fly_fixed = |case: &eval::EvalCase, scenario| {
        let mut arena = vec![0i8; blob.arena_len];
        let mut pilot =
            BlobPilot::new(blob.clone(), &mut arena, model.quad.scaling, vector_obs.clone()).map_err(learn_error)?;
        fly_one(case, scenario, &mut pilot, true)
    };
    let fly_float = |case: &eval::EvalCase, scenario| {
        let mut pilot = FloatPilot { pilot: EventPilot::load(checkpoint)?, prev_action: None, obs: Vec::new() };
        fly_one(case, scenario, &mut pilot, false)
    };
    let (via, fc) = match source {
        SitlFcSource::Betaflight(a) => ("via Betaflight SITL", format!("betaflight-sitl at {}", a.fc_state)),
        SitlFcSource::Simulated => ("via the SITL protocol + simulated FC", "sitl-sim".to_owned()),
    };
    // One flight at a time: one flight controller.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut reports = Vec::new();
    for (what, dir, fly) in [("int8 blob", "fixed", &fly_fixed as &eval::FlyFn<'_>), ("float", "float", &fly_float)] {
        let label = format!("Approx IL student, {what} {via}");
        let bar =
            progress_bar(cases.len(), &format!("sil: {what} {via} {{bar:30}} {{pos}}/{{len}} forests [{{elapsed}}]"));
        let report =
            pool.install(|| eval::evaluate_with(&model, &label, cases, fly, Some(&out.join(dir)), &|| bar.inc(1)))?;
        bar.finish_and_clear();
        report.write(&out.join(dir))?;
        reports.push(report);
    }
    let (steps, round_trips, state_packets) = measured.into_inner().unwrap_or_default();
    let float = reports.pop().context("float report")?;
    let fixed = reports.pop().context("blob report")?;
    Ok(SitlSummary {
        blob: blob_path.display().to_string(),
        fc,
        fixed,
        float,
        latency: StepLatency::of(steps),
        round_trip: StepLatency::of(round_trips),
        state_packets,
    })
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
    let cases = crate::teacher_cmd::eval_cases(&args.seeds, &args.density)?;
    if matches!(args.fc.as_str(), "betaflight-sitl" | "sitl-sim") {
        if args.faults.any() {
            bail!("fault injection runs in the MSP loops (in-process or --process), not through the SITL protocol");
        }
        if args.process {
            bail!(
                "--fc {} flies the blob in-process; the companion over the SITL's UART is not supported yet",
                args.fc
            );
        }
        let conventions = Conventions {
            gyro_yaw: if args.sitl_gyro_yaw == "gazebo" { GyroYaw::GazeboBridge } else { GyroYaw::Legacy },
            position: if args.sitl_position == "ned" {
                PositionField::NedMetres
            } else {
                Conventions::default().position
            },
        };
        let bridge_cfg = BridgeConfig { conventions, fc: cfg.fc, ..BridgeConfig::default() };
        let source = if args.fc == "sitl-sim" {
            SitlFcSource::Simulated
        } else {
            let at = |port| std::net::SocketAddr::new(args.sitl_host, port);
            SitlFcSource::Betaflight(SitlAddrs {
                fc_state: at(evpilot_hil::sitl::PORT_STATE),
                fc_rc: at(evpilot_hil::sitl::PORT_RC),
                ..SitlAddrs::default()
            })
        };
        let out = out.join(&args.fc);
        let s = sil_sitl(&cfg, (&blob, &checkpoint), &cases, &source, bridge_cfg, &out)?;
        write_atomic(&out.join("summary.json"), serde_json::to_string_pretty(&s)?.as_bytes())?;
        for r in [&s.fixed, &s.float] {
            print!("{}:\n{}", r.policy, crate::teacher_cmd::summary_lines(r));
        }
        println!(
            "state packet → motor packet: median {:.3} ms, p99 {:.3} ms over {} packets; blob policy step median {:.3} ms",
            s.round_trip.median_ms, s.round_trip.p99_ms, s.state_packets, s.latency.median_ms
        );
        println!("plots and trajectories: {}/fixed/, {}/float/", out.display(), out.display());
        return Ok(());
    }
    if args.process {
        let companion = match &args.companion {
            Some(p) => p.clone(),
            None => evpilot_hil::process::companion_beside_exe().context(
                "no evpilot-companion beside this executable: build it (cargo build --release -p evpilot-companion) \
                 or pass --companion",
            )?,
        };
        let (protocol, dir) =
            if args.fc == "mavlink" { (FcProtocol::Mavlink, "process-mavlink") } else { (FcProtocol::Msp, "process") };
        let out = out.join(dir);
        let mode = (!args.no_real_time, protocol);
        let s = sil_process(&cfg, (&blob, &checkpoint), &cases, &companion, mode, &args.faults, &out)?;
        write_atomic(&out.join("summary.json"), serde_json::to_string_pretty(&s)?.as_bytes())?;
        print!("{}:\n{}", s.fixed.policy, crate::teacher_cmd::summary_lines(&s.fixed));
        println!(
            "round trip (events out → command back): median {:.3} ms, p99 {:.3} ms; {} of {} steps inside the period ({:.2} %)",
            s.round_trip.median_ms,
            s.round_trip.p99_ms,
            s.steps - s.late_steps,
            s.steps,
            100.0 * s.on_time_fraction
        );
        if let Some(f) = &s.faults {
            print!("{}", f.text());
        }
        println!("flight logs: {}/flights/forest-*/flight.evlog (evpilot log plot FILE)", out.display());
        return Ok(());
    }
    let summary = sil(&cfg, (&blob, &checkpoint), &cases, &args.faults, &out)?;
    write_atomic(&out.join("summary.json"), serde_json::to_string_pretty(&summary)?.as_bytes())?;
    print!("{}", summary_text(&summary));
    if let Some(f) = &summary.faults {
        print!("{}", f.text());
    }
    println!("plots and trajectories: {}/fixed/, {}/float/", out.display(), out.display());
    println!("flight logs of the blob: {}/fixed/flights/forest-*.evlog (evpilot log plot FILE)", out.display());
    Ok(())
}
