//! Criterion: one 640×480 frame of test forest 0 by the renderer (all threads) and by its per-pixel
//! reference (one ray at a time through the grid, one thread).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use evpilot_sim::dynamics::QuadState;
use evpilot_sim::math::{Quat, Vec3};
use evpilot_sim::render::camera::Camera;
use evpilot_sim::render::scene::Scene;
use evpilot_sim::render::{render, render_per_pixel};
use evpilot_sim::{EnvModel, SimConfig, testset};

fn bench(c: &mut Criterion) {
    let model = EnvModel::new(SimConfig::default()).expect("default config");
    let forest = testset::scenario(&model, &testset::test_forests()[0]).forest;
    let scene = Scene::new(&forest, 4.0, 150.0, 1);
    let cam = Camera::dvxplorer();
    let quad = QuadState {
        pos_world_m: Vec3::new(4.0, 50.0, 2.0),
        att_world_body: Quat::new(0.999, 0.0, 0.03, 0.0).normalized(),
        ..QuadState::default()
    };
    let mut img = vec![0.0f32; cam.width * cam.height];
    let mut g = c.benchmark_group("render_640x480");
    g.throughput(Throughput::Elements(1));
    g.bench_function("fan_rows_in_lanes", |b| b.iter(|| render(&cam, &scene, &quad, &mut img, None)));
    g.bench_function("per_pixel_grid_reference", |b| b.iter(|| render_per_pixel(&cam, &scene, &quad, &mut img, None)));
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
