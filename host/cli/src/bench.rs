//! `evpilot bench sim`: vectorised environment throughput (dynamics + distance map + reward + resets)
//! for 1 thread and all threads, the split between dynamics and distance map, and references measured
//! in the same run (scalar dynamics, brute-force ray-sweep distance map).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use evpilot_sim::dynamics::{Ctbr, QuadState};
use evpilot_sim::math::{F64x4, LANES, Real, Vec3};
use evpilot_sim::{EnvModel, Scenario, VecEnv, distance_map};
use indicatif::ProgressBar;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::pipeline::PipelineConfig;

/// Arguments of `evpilot bench sim`.
#[derive(Debug, Args)]
pub struct BenchSimArgs {
    /// Run config (TOML).
    #[arg(long, default_value = "configs/quick.toml")]
    pub config: PathBuf,
    /// Number of environments.
    #[arg(long, default_value_t = 1024)]
    pub envs: usize,
    /// Timed control steps per measurement (after 20 warm-up steps).
    #[arg(long, default_value_t = 200)]
    pub steps: usize,
}

/// A deterministic action pattern: hover plus small per-env wobbles, so envs fly, drift and reset.
fn actions(model: &EnvModel, n: usize, step: usize) -> Vec<f32> {
    let hover = model.hover_action();
    (0..n)
        .flat_map(|i| {
            let ph = 0.05 * step as f32 + 0.37 * i as f32;
            [hover[0] + 0.05 * ph.sin(), 0.1 * (1.3 * ph).sin(), 0.1 * (0.7 * ph).cos(), 0.05 * ph.cos()]
        })
        .collect()
}

fn rate(env_steps: usize, secs: f64) -> f64 {
    env_steps as f64 / secs
}

/// Env-steps per second of a [`VecEnv`] on `threads` threads, and the episodes that ended meanwhile.
fn time_vec_env(model: &EnvModel, n: usize, steps: usize, threads: usize, bar: &ProgressBar) -> Result<(f64, usize)> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let pattern: Vec<Vec<f32>> = (0..steps + 20).map(|s| actions(model, n, s)).collect();
    pool.install(|| -> Result<(f64, usize)> {
        let mut env = VecEnv::new(model.clone(), n, 1);
        for a in &pattern[..20] {
            env.step(a)?;
        }
        let mut resets = 0;
        let t0 = Instant::now();
        for a in &pattern[20..] {
            resets += env.step(a)?.dones.iter().filter(|&&d| d).count();
            bar.inc(1);
        }
        Ok((rate(n * steps, t0.elapsed().as_secs_f64()), resets))
    })
}

/// Runs `evpilot bench sim`.
pub fn sim(args: &BenchSimArgs) -> Result<()> {
    anyhow::ensure!(args.envs >= 1 && args.steps >= 1, "--envs and --steps must be at least 1");
    let cfg = PipelineConfig::load(&args.config)?;
    let model = EnvModel::new(cfg.sim)?;
    let (n, steps) = (args.envs, args.steps);
    let all = rayon::current_num_threads();
    let bar = ProgressBar::new((2 * steps) as u64);
    let (one_thread, resets) = time_vec_env(&model, n, steps, 1, &bar)?;
    let (all_threads, _) = time_vec_env(&model, n, steps, all, &bar)?;
    bar.finish_and_clear();

    // Split on one thread: dynamics alone (lanes and scalar), distance map alone (exact and ray sweep).
    let env = VecEnv::new(model.clone(), n, 1);
    let cmd = Ctbr { thrust_mps2: model.quad.gravity_mps2, rate_body_rad_s: Vec3::new(0.3, -0.2, 0.1) };
    let lane_cmd = Ctbr { thrust_mps2: Real::splat(cmd.thrust_mps2), rate_body_rad_s: Vec3::splat([0.3, -0.2, 0.1]) };
    let mut blocks: Vec<QuadState<F64x4>> = (0..n.div_ceil(LANES))
        .map(|b| {
            let mut s = QuadState::default();
            for l in 0..LANES {
                s.set_lane(l, &env.quad((b * LANES + l).min(n - 1)));
            }
            s
        })
        .collect();
    let t0 = Instant::now();
    for _ in 0..steps {
        for s in &mut blocks {
            model.quad.step_lanes(s, &lane_cmd);
        }
    }
    let dyn_lanes_s = t0.elapsed().as_secs_f64();
    let mut scalar: Vec<QuadState<f64>> = (0..n).map(|i| env.quad(i)).collect();
    let t0 = Instant::now();
    for _ in 0..steps {
        for s in &mut scalar {
            model.quad.step(s, &cmd);
        }
    }
    let dyn_scalar_s = t0.elapsed().as_secs_f64();

    let sensor = &model.cfg.sensor;
    let mut bins = vec![0.0; sensor.n_bins];
    let mut sink = 0.0;
    let t0 = Instant::now();
    for _ in 0..steps {
        for i in 0..n {
            let q = env.quad(i);
            let h = q.att_world_body.heading_rad();
            let o =
                model.sensor.scan(&env.env_state(i).scenario.forest, q.pos_world_m.x, q.pos_world_m.y, h, &mut bins)?;
            sink += bins[0] + o.proximity_sum;
        }
    }
    let scan_s = t0.elapsed().as_secs_f64();
    let sweep_envs = n.min(64);
    let t0 = Instant::now();
    for i in 0..sweep_envs {
        let q = env.quad(i);
        let h = q.att_world_body.heading_rad();
        distance_map::scan_by_ray_sweep(
            &env.env_state(i).scenario.forest,
            sensor,
            q.pos_world_m.x,
            q.pos_world_m.y,
            h,
            64,
            &mut bins,
        )?;
        sink += bins[0];
    }
    let sweep_per_scan_s = t0.elapsed().as_secs_f64() / sweep_envs as f64;
    // As the envs reset: a new seeded scenario regenerated in place.
    let n_resets = 64;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut scenario = Scenario::sample_training(&model, &mut rng);
    let t0 = Instant::now();
    for _ in 0..n_resets {
        scenario.resample_training(&model, &mut rng);
        sink += scenario.forest.trees().len() as f64;
    }
    let reset_s = t0.elapsed().as_secs_f64() / n_resets as f64;
    std::hint::black_box(sink);

    let ns = |secs: f64| 1e9 * secs / (n * steps) as f64;
    println!("evpilot bench sim: {n} envs, {steps} steps, {} bins, max range {} m", sensor.n_bins, sensor.max_range_m);
    println!("  vec env step, 1 thread:   {:>12.0} env-steps/s", one_thread);
    println!(
        "  vec env step, {all} threads:  {:>12.0} env-steps/s  ({:.2}x the 1-thread reference)",
        all_threads,
        all_threads / one_thread
    );
    println!(
        "  split (1 thread): dynamics {:.0} ns/env-step ({:.0}%), distance map {:.0} ns/env-step ({:.0}%), rest {:.0} ns",
        ns(dyn_lanes_s),
        100.0 * dyn_lanes_s * one_thread / (n * steps) as f64,
        ns(scan_s),
        100.0 * scan_s * one_thread / (n * steps) as f64,
        1e9 / one_thread - ns(dyn_lanes_s) - ns(scan_s)
    );
    println!(
        "  dynamics: {LANES}-lane SIMD {:.0} ns vs scalar {:.0} ns per env-step ({:.2}x)",
        ns(dyn_lanes_s),
        ns(dyn_scalar_s),
        dyn_scalar_s / dyn_lanes_s
    );
    println!(
        "  resets: {:.1} per 1000 env-steps, {:.1} µs each (new seeded forest) = {:.0} ns per env-step",
        1000.0 * resets as f64 / (n * steps) as f64,
        1e6 * reset_s,
        1e9 * reset_s * resets as f64 / (n * steps) as f64
    );
    println!(
        "  distance map: exact {:.0} ns vs 64-ray/bin sweep {:.0} ns per scan ({:.0}x)",
        ns(scan_s),
        1e9 * sweep_per_scan_s,
        1e9 * sweep_per_scan_s / ns(scan_s)
    );
    Ok(())
}
