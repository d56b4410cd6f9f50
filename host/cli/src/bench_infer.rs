//! `evpilot bench infer`: latency of one deployed policy step (the fixed-point blob through
//! `evpilot_core::policy`, one thread) for the students of the given run configs, beside onnxruntime
//! running the same network's float ONNX export on the same core in the same run; both processes are
//! pinned to CPU 0. The students are freshly initialised (latency does not depend on the weights; a
//! trained one is timed with `--checkpoint`) and calibrated on synthetic event stacks.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use evpilot_core::blob::Blob;
use evpilot_core::policy::Policy;
use evpilot_export::graph::{Graph, Ranges};
use evpilot_export::split::ChannelSplit;
use evpilot_export::student::{Weights, calibrated_student_graph, student_graph};
use evpilot_learn::dataset::shapes_of;
use evpilot_learn::normalize::RunningNorm;
use evpilot_learn::student_model::{MapScales, Student, StudentShapes};
use evpilot_sim::EnvModel;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::export_cmd::student_arch;
use crate::pipeline::PipelineConfig;

/// Arguments of `evpilot bench infer`.
#[derive(Debug, Args)]
pub struct BenchInferArgs {
    /// Run configs whose `[student]` and camera define the networks timed.
    #[arg(long, num_args = 1.., default_values = ["configs/quick.toml", "configs/paper.toml"])]
    pub configs: Vec<PathBuf>,
    /// Timed steps per network (after 10 % warm-up); at least 10.
    #[arg(long, default_value_t = 200)]
    pub steps: usize,
    /// Time a trained student checkpoint instead of a fresh one (with the first config's camera).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Also time every op of the blob and print the slowest ones and the totals per kind of op.
    #[arg(long)]
    pub per_op: bool,
}

const ORT_BENCH: &str = include_str!("ort_bench.py");

/// Latency statistics of one network, ms.
struct Latency {
    median_ms: f64,
    p99_ms: f64,
}

fn stats(mut ms: Vec<f64>) -> Latency {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    Latency { median_ms: at(0.5), p99_ms: at(0.99) }
}

/// Synthetic steps: sparse event counts and observations around the normalisation's range.
fn synthetic_steps(hwc: [usize; 3], obs_dim: usize, n: usize, seed: u64) -> Vec<(Vec<u16>, Vec<f32>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let counts = (0..hwc.iter().product())
                .map(|_| if rng.random_bool(0.1) { rng.random_range(1..5) } else { 0 })
                .collect();
            let obs = (0..obs_dim).map(|_| rng.random_range(-2.0..2.0)).collect();
            (counts, obs)
        })
        .collect()
}

/// The student of `cfg` (fresh, or `checkpoint`) and its weights.
fn student(cfg: &PipelineConfig, checkpoint: Option<&Path>, scratch: &Path) -> Result<(Student, Weights)> {
    let path = match checkpoint {
        Some(p) => p.to_path_buf(),
        None => {
            let model = EnvModel::new(cfg.sim.clone())?;
            let s = shapes_of(&model);
            let shapes = StudentShapes {
                events_hwc: s.events_hwc,
                obs_dim: s.obs_dim,
                band_len: s.band_map_len,
                distance_bins: s.distance_bins,
            };
            let scales = MapScales { band_m: 1.0, distance_m: 1.0 };
            let norm = RunningNorm::new(s.obs_dim, 10.0);
            let fresh = Student::new(&cfg.student, shapes, norm, scales, cfg.seed, tch::Device::Cpu)?;
            let path = scratch.join(format!("{}-student.safetensors", cfg.name));
            fresh.checkpoint().save(&path)?;
            path
        }
    };
    let student = Student::load(&path, tch::Device::Cpu)?;
    let weights = Weights::from_safetensors(&std::fs::read(&path)?)?;
    Ok((student, weights))
}

/// Pins this process (and the threads it starts later) to CPU 0.
fn pin_to_cpu0() -> Result<()> {
    let ok = Command::new("taskset").args(["-p", "-c", "0", &std::process::id().to_string()]).output()?;
    if !ok.status.success() {
        bail!("taskset -p -c 0 failed: {}", String::from_utf8_lossy(&ok.stderr));
    }
    Ok(())
}

/// Runs `evpilot bench infer`.
pub fn infer(args: &BenchInferArgs) -> Result<()> {
    if args.steps < 10 {
        bail!("--steps must be ≥ 10");
    }
    // LibTorch builds the fresh students; with more than one thread its OpenMP workers keep spinning
    // after each call, on the one CPU the timed step runs on.
    tch::set_num_threads(1);
    pin_to_cpu0().context("pinning to CPU 0 (util-linux taskset)")?;
    let scratch = std::env::temp_dir().join(format!("evpilot-bench-infer-{}", std::process::id()));
    std::fs::create_dir_all(&scratch)?;
    println!("evpilot bench infer: one policy step, 1 thread on CPU 0, {} timed steps per network", args.steps);
    for path in &args.configs {
        let cfg = PipelineConfig::load(path)?;
        let (student, weights) = student(&cfg, args.checkpoint.as_deref(), &scratch)?;
        let hwc = student.shapes.events_hwc;
        let steps = synthetic_steps(hwc, student.shapes.obs_dim, args.steps + args.steps / 10, cfg.seed);
        let calibrate = |graph: &Graph| -> Result<Ranges> {
            let mut ranges = Ranges::new(graph);
            let mut state = graph.initial_state();
            for (counts, obs) in steps.iter().take(16) {
                let events: Vec<f32> = counts.iter().map(|&c| f32::from(c)).collect();
                ranges.observe(&graph.run(&[&events, &student.deployed_vector(obs)], &mut state)?);
            }
            Ok(ranges)
        };
        let arch = student_arch(&student);
        let (graph, ranges, _) = calibrated_student_graph(&weights, &arch, calibrate)?;
        let bytes = evpilot_export::lower::lower(&graph, &ranges, 0)?;
        let blob = Blob::parse(&bytes).map_err(|e| anyhow::anyhow!("blob: {e:?}"))?;
        let (macs, arena_len) = (blob.macs(), blob.arena_len);
        let mut arena = vec![0i8; arena_len];
        let model = EnvModel::new(cfg.sim.clone())?;
        let mut policy = Policy::new(blob, &mut arena, model.quad.scaling).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let mut scratch_q = vec![0i8; hwc.iter().product()];
        let vectors: Vec<Vec<f32>> = steps.iter().map(|(_, obs)| student.deployed_vector(obs)).collect();
        let mut ms = Vec::with_capacity(steps.len());
        for ((counts, _), v) in steps.iter().zip(&vectors) {
            let t0 = Instant::now();
            policy
                .step(counts, &mut scratch_q, [v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]], &v[7..])
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        let fixed = stats(ms.split_off(args.steps / 10));
        // The event input as the last step quantised it; the vector's values do not change the timing.
        let profile_inputs = args.per_op.then(|| (scratch_q.clone(), vec![0i8; policy.vector_len()]));

        let onnx_path = scratch.join(format!("{}.onnx", cfg.name));
        // The float network as `evpilot export --onnx` writes it (without the blob's channel groups).
        let plain = student_graph(&weights, &arch, &ChannelSplit::default())?.graph;
        std::fs::write(&onnx_path, evpilot_export::onnx::to_onnx(&plain, &cfg.name, Default::default())?)?;
        let ort = Command::new("taskset")
            .args(["-c", "0", "python3", "-c", ORT_BENCH, &onnx_path.display().to_string(), &args.steps.to_string()])
            .output()
            .context("starting python3 with onnxruntime (bash .ci/setup installs it)")?;
        if !ort.status.success() {
            bail!("onnxruntime benchmark failed: {}", String::from_utf8_lossy(&ort.stderr));
        }
        let ort_out = String::from_utf8_lossy(&ort.stdout);
        let nums: Vec<f64> = ort_out.split_whitespace().filter_map(|t| t.parse().ok()).collect();
        let [ort_median, ort_p99, ort_version] = nums[..] else {
            bail!("unexpected onnxruntime benchmark output `{ort_out}`");
        };
        println!(
            "{} student ({}×{}×{} events; blob {} bytes, arena {} bytes, {:.2} M MACs):",
            cfg.name,
            hwc[0],
            hwc[1],
            hwc[2],
            bytes.len(),
            arena_len,
            macs as f64 / 1e6
        );
        println!(
            "  fixed-point core:  median {:>8.3} ms, p99 {:>8.3} ms, {:.2} G MACs/s",
            fixed.median_ms,
            fixed.p99_ms,
            macs as f64 / fixed.median_ms / 1e6
        );
        println!(
            "  onnxruntime {ort_version} (float): median {:>8.3} ms, p99 {:>8.3} ms; core / onnxruntime {:.2}×",
            ort_median,
            ort_p99,
            fixed.median_ms / ort_median
        );
        if let Some((events_q, vector_q)) = &profile_inputs {
            let blob = Blob::parse(&bytes).map_err(|e| anyhow::anyhow!("blob: {e:?}"))?;
            crate::bench_ops::print_profile(&blob, &[events_q, vector_q], args.steps)?;
        }
    }
    let _ = std::fs::remove_dir_all(&scratch);
    Ok(())
}
