//! `evpilot bench render`: frames per second of the 640×480 grayscale renderer along a straight flight
//! through test forest 0, for 1 and all threads, beside the per-pixel reference renderer (one ray at a
//! time through the grid, one thread) on the same frames in the same run.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use evpilot_sim::dynamics::QuadState;
use evpilot_sim::math::{Quat, Vec3};
use evpilot_sim::render::camera::Camera;
use evpilot_sim::render::scene::Scene;
use evpilot_sim::render::{render, render_per_pixel};
use evpilot_sim::{EnvModel, SimConfig, testset};

/// Arguments of `evpilot bench render`.
#[derive(Debug, Args)]
pub struct BenchRenderArgs {
    /// Frames per measurement.
    #[arg(long, default_value_t = 40)]
    pub frames: usize,
}

/// Runs `evpilot bench render`.
pub fn render_fps(args: &BenchRenderArgs) -> Result<()> {
    let model = EnvModel::new(SimConfig::default())?;
    let forest = testset::scenario(&model, &testset::test_forests()[0]).forest;
    let scene = Scene::new(&forest, 4.0, 150.0, 1);
    let cam = Camera::dvxplorer();
    let mut img = vec![0.0f32; cam.width * cam.height];
    let quad = |k: usize| QuadState {
        pos_world_m: Vec3::new(2.0 + 0.1 * k as f64, 50.0, 2.0),
        att_world_body: Quat::new(0.999, 0.0, 0.03, 0.0).normalized(),
        ..QuadState::default()
    };
    let mut measure = |threads: usize| -> Result<f64> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        let t0 = Instant::now();
        pool.install(|| (0..args.frames).for_each(|k| render(&cam, &scene, &quad(k), &mut img, None)));
        Ok(args.frames as f64 / t0.elapsed().as_secs_f64())
    };
    let one = measure(1)?;
    let all_threads = rayon::current_num_threads();
    let all = measure(all_threads)?;
    let t0 = Instant::now();
    for k in 0..args.frames {
        render_per_pixel(&cam, &scene, &quad(k), &mut img, None);
    }
    let reference = args.frames as f64 / t0.elapsed().as_secs_f64();
    println!("evpilot bench render: {}x{} grayscale, test forest 0, {} frames", cam.width, cam.height, args.frames);
    println!("  per-pixel reference, 1 thread: {reference:>8.1} frames/s");
    println!("  1 thread:  {one:>8.1} frames/s ({:.2}x the reference)", one / reference);
    println!("  {all_threads} threads: {all:>8.1} frames/s ({:.2}x the 1-thread rate)", all / one);
    Ok(())
}
