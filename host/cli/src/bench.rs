//! `evpilot bench sim`: vectorised environment throughput (dynamics + distance map + reward + resets)
//! for 1 thread and all threads, the split between dynamics and distance map, and references measured
//! in the same run (scalar dynamics, brute-force ray-sweep distance map).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::{Args, ValueEnum};
use evpilot_sim::controller::HoverAndGo;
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
    /// How the envs are flown.
    #[arg(long, value_enum, default_value_t = Pattern::Wobble)]
    pub pattern: Pattern,
}

/// The actions the benchmark flies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Pattern {
    /// Hover plus small per-env wobbles: the envs drift, crash and reset (as early in training).
    Wobble,
    /// The scripted hover-and-go controller flies each env's command (as a trained policy does,
    /// at the configured speeds), steering around trees.
    HoverAndGo,
}

/// The actions of every env for the next step into `out` (`n × 4`), computed before the step is timed.
fn actions(pattern: Pattern, env: &VecEnv, step: usize, out: &mut Vec<f32>) {
    let model = env.model();
    out.clear();
    for i in 0..env.n_envs() {
        let a = match pattern {
            Pattern::Wobble => {
                let hover = model.hover_action();
                let ph = 0.05 * step as f32 + 0.37 * i as f32;
                [hover[0] + 0.05 * ph.sin(), 0.1 * (1.3 * ph).sin(), 0.1 * (0.7 * ph).cos(), 0.05 * ph.cos()]
            }
            Pattern::HoverAndGo => {
                let (quad, st) = (env.quad(i), env.env_state(i));
                let sc = &st.scenario;
                let t_s = f64::from(st.stats.steps) * model.quad.control_dt_s;
                let target_height_m = sc.start_pos_world_m[2];
                HoverAndGo::default().action(
                    model,
                    &quad,
                    sc.command_world_mps,
                    &st.distance_map_m,
                    target_height_m,
                    t_s,
                )
            }
        };
        out.extend_from_slice(&a);
    }
}

fn rate(env_steps: usize, secs: f64) -> f64 {
    env_steps as f64 / secs
}

/// What one timed run of a [`VecEnv`] measured.
struct VecEnvRun {
    /// Env-steps per second (the steps alone, not the action computation).
    env_steps_per_s: f64,
    /// Episodes that ended.
    resets: usize,
    /// Refills of the envs' cached nearby trees from the grid.
    nearby_refills: u64,
}

/// Times `steps` steps of a [`VecEnv`] of `n` envs flown by `pattern` on `threads` threads.
fn time_vec_env(
    model: &EnvModel,
    n: usize,
    steps: usize,
    threads: usize,
    pattern: Pattern,
    bar: &ProgressBar,
) -> Result<VecEnvRun> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    pool.install(|| -> Result<VecEnvRun> {
        let mut env = VecEnv::new(model.clone(), n, 1);
        let mut a = Vec::with_capacity(4 * n);
        for step in 0..20 {
            actions(pattern, &env, step, &mut a);
            env.step(&a)?;
        }
        let refills = |env: &VecEnv| (0..n).map(|i| env.env_state(i).nearby_refills()).sum::<u64>();
        let refills_before = refills(&env);
        let (mut resets, mut stepping_s) = (0, 0.0);
        for step in 20..20 + steps {
            actions(pattern, &env, step, &mut a);
            let t0 = Instant::now();
            let view = env.step(&a)?;
            stepping_s += t0.elapsed().as_secs_f64();
            resets += view.dones.iter().filter(|&&d| d).count();
            bar.inc(1);
        }
        let nearby_refills = refills(&env) - refills_before;
        Ok(VecEnvRun { env_steps_per_s: rate(n * steps, stepping_s), resets, nearby_refills })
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
    let one = time_vec_env(&model, n, steps, 1, args.pattern, &bar)?;
    let (one_thread, resets) = (one.env_steps_per_s, one.resets);
    let all_threads = time_vec_env(&model, n, steps, all, args.pattern, &bar)?.env_steps_per_s;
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
    // As the step scans: from each env's cached nearby trees; and, for reference, from the forest's grid.
    let time_scans = |cached: bool, bins: &mut [f64]| -> anyhow::Result<(f64, f64)> {
        let mut sink = 0.0;
        let t0 = Instant::now();
        for _ in 0..steps {
            for i in 0..n {
                let (q, st) = (env.quad(i), env.env_state(i));
                let (p, h) = (q.pos_world_m, q.att_world_body.heading_xy());
                let o = if cached {
                    model.sensor.scan_trees_towards(st.nearby_trees(), p.x, p.y, h, bins)?
                } else {
                    model.sensor.scan_towards(&st.scenario.forest, p.x, p.y, h, bins)?
                };
                sink += bins[0] + o.proximity_sum;
            }
        }
        Ok((t0.elapsed().as_secs_f64(), sink))
    };
    let (scan_s, sink_cached) = time_scans(true, &mut bins)?;
    let (scan_grid_s, sink_grid) = time_scans(false, &mut bins)?;
    sink += sink_cached + sink_grid;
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
    println!(
        "evpilot bench sim: {n} envs, {steps} steps, {} bins, max range {} m, pattern {:?}",
        sensor.n_bins, sensor.max_range_m, args.pattern
    );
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
        "  nearby-tree cache: {:.1} refills from the grid per 1000 env-steps ({:.1} of them at episode starts)",
        1000.0 * one.nearby_refills as f64 / (n * steps) as f64,
        1000.0 * resets as f64 / (n * steps) as f64
    );
    println!(
        "  distance map: exact {:.0} ns vs 64-ray/bin sweep {:.0} ns per scan ({:.0}x); from the grid {:.0} ns ({:.2}x)",
        ns(scan_s),
        1e9 * sweep_per_scan_s,
        1e9 * sweep_per_scan_s / ns(scan_s),
        ns(scan_grid_s),
        scan_grid_s / scan_s
    );
    Ok(())
}
