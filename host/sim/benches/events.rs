//! Criterion: one control window of events at 640×480 (16 frames, 4 bins, `/3` stack) by the band
//! generator and by the ESIM-style reference plus `evpilot-core`'s accumulator, on the synthetic video
//! of `evpilot bench events` (which also measures peak memory and 1–25 environments).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use evpilot_core::event_stack::{EventStack, EventStackSpec};
use evpilot_sim::events::band::BandGenerator;
use evpilot_sim::events::{Sensor, pixel_thresholds, random_walk_video};

fn bench(c: &mut Criterion) {
    let (frames_per_window, window_us) = (16, 20_000);
    let spec = EventStackSpec::paper(4, window_us);
    let pixels = usize::from(spec.sensor_width) * usize::from(spec.sensor_height);
    let (first, frames) = random_walk_video(pixels, frames_per_window, -3.0..0.0, 0.1 * 3f64.sqrt(), 1);
    let sensor = Sensor::from(pixel_thresholds(pixels, 0.2, 0.0, 0).expect("valid threshold"));
    let dt_us = f64::from(window_us) / frames_per_window as f64;
    let times: Vec<f64> = (1..=frames_per_window).map(|i| i as f64 * dt_us).collect();
    let mut counts = vec![0u16; spec.len()];
    let mut g = c.benchmark_group("events_640x480_16_frames");
    g.throughput(Throughput::Elements(1));
    g.bench_function("band_generator", |b| {
        b.iter(|| {
            let mut band = BandGenerator::new(spec, sensor.clone(), &first).expect("valid sensor");
            band.window(&frames, &mut counts).expect("valid frames");
        })
    });
    g.bench_function("esim_reference_plus_accumulator", |b| {
        b.iter(|| {
            let mut esim = sensor.reference(usize::from(spec.sensor_width), &first, 0.0).expect("valid sensor");
            let mut events = Vec::new();
            esim.frames(&frames, &times, &mut events).expect("valid frames");
            counts.fill(0);
            EventStack::new(spec, 0, &mut counts).expect("valid spec").extend(&events);
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
