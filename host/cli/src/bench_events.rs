//! `evpilot bench events`: the band generator against the ESIM-style reference + accumulator on the
//! same frames, for 1…N environments at 640×480: wall time and peak heap memory of each, measured in
//! the same run, and a check that both give identical stacks.
//!
//! The frames are a synthetic video (every pixel a seeded random walk in log intensity; rendered
//! frames are not used here yet), shared by all environments; each environment has its own generator
//! state.

use std::time::Instant;

use anyhow::{Result, ensure};
use clap::Args;
use evpilot_core::event_stack::{EventStack, EventStackSpec};
use evpilot_sim::events::band::BandGenerator;
use evpilot_sim::events::esim::EsimReference;
use evpilot_sim::events::{Sensor, random_walk_video};
use rayon::prelude::*;

use crate::alloc_meter::peak_during;

/// Arguments of `evpilot bench events`.
#[derive(Debug, Args)]
pub struct BenchEventsArgs {
    /// Environment counts to measure.
    #[arg(long, value_delimiter = ',', default_value = "1,5,10,25")]
    pub envs: Vec<usize>,
    /// Frames per control window.
    #[arg(long, default_value_t = 16)]
    pub frames: usize,
    /// Temporal bins per stack (must divide `--frames`).
    #[arg(long, default_value_t = 4)]
    pub bins: u16,
    /// Contrast threshold, log units (the ON threshold with `--contrast-off`).
    #[arg(long, default_value_t = 0.2)]
    pub contrast: f64,
    /// A separate OFF threshold, log units (the band generator's counting form).
    #[arg(long)]
    pub contrast_off: Option<f64>,
    /// Refractory period, µs (0: none).
    #[arg(long, default_value_t = 0.0)]
    pub refractory_us: f64,
    /// Standard deviation of the per-frame log-intensity step of the synthetic video.
    #[arg(long, default_value_t = 0.1)]
    pub step: f64,
}

const WINDOW_US: u32 = 20_000;

/// Runs `evpilot bench events`.
pub fn events(args: &BenchEventsArgs) -> Result<()> {
    ensure!(args.frames >= 1 && args.bins >= 1, "--frames and --bins must be at least 1");
    ensure!(args.frames.is_multiple_of(usize::from(args.bins)), "--bins must divide --frames");
    ensure!(
        u32::try_from(args.frames).is_ok_and(|f| WINDOW_US.is_multiple_of(f)),
        "--frames must divide {WINDOW_US} µs"
    );
    let spec = EventStackSpec::paper(args.bins, WINDOW_US);
    let (w, h) = (usize::from(spec.sensor_width), usize::from(spec.sensor_height));
    let pixels = w * h;
    let (first, frames) = random_walk_video(pixels, args.frames, -3.0..0.0, args.step * 3f64.sqrt(), 1);
    let sensor = Sensor::seeded(pixels, (args.contrast, args.contrast_off), 0.0, args.refractory_us, 0)?;
    // The reference takes one threshold per pixel and polarity, shared by all its environments.
    let (c_on, c_off) = (sensor.on.to_vec(), sensor.off().to_vec());
    let dt = f64::from(WINDOW_US) / args.frames as f64;
    let times: Vec<f64> = (1..=args.frames).map(|i| i as f64 * dt).collect();

    println!(
        "evpilot bench events: {w}x{h} -> {}x{} stack, {} frames, {} bins, C = {}{}{}, synthetic random-walk video",
        spec.width(),
        spec.height(),
        args.frames,
        args.bins,
        args.contrast,
        args.contrast_off.map(|c| format!(" (OFF {c})")).unwrap_or_default(),
        if args.refractory_us > 0.0 { format!(", refractory {} µs", args.refractory_us) } else { String::new() },
    );
    println!(
        "  envs | band ms | ref ms | speed-up | band peak MB | ref peak MB | memory ratio | events/env | same stacks"
    );
    for &n in &args.envs {
        ensure!(n >= 1, "--envs values must be at least 1");
        let t0 = Instant::now();
        let (band, band_peak) = peak_during(|| -> Result<Vec<Vec<u16>>> {
            (0..n)
                .into_par_iter()
                .map(|_| {
                    let mut g = BandGenerator::new(spec, sensor.clone(), &first)?;
                    let mut counts = vec![0u16; spec.len()];
                    g.window(&frames, &mut counts)?;
                    Ok(counts)
                })
                .collect()
        });
        let band = band?;
        let band_s = t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        let (reference, ref_peak) = peak_during(|| -> Result<Vec<(Vec<u16>, usize)>> {
            // All environments' events exist at once, as in a batched sparse simulator.
            let events: Vec<_> = (0..n)
                .into_par_iter()
                .map(|_| {
                    let mut sim = EsimReference::new(w, &c_on, &c_off, args.refractory_us, &first, 0.0)?;
                    let mut ev = Vec::new();
                    sim.frames(&frames, &times, &mut ev)?;
                    Ok(ev)
                })
                .collect::<Result<_>>()?;
            events
                .par_iter()
                .map(|ev| {
                    let mut counts = vec![0u16; spec.len()];
                    EventStack::new(spec, 0, &mut counts).map_err(|e| anyhow::anyhow!("{e:?}"))?.extend(ev);
                    Ok((counts, ev.len()))
                })
                .collect()
        });
        let reference = reference?;
        let ref_s = t0.elapsed().as_secs_f64();
        let same = band.iter().zip(&reference).all(|(b, (r, _))| b == r);
        let mb = |b: usize| b as f64 / 1e6;
        println!(
            "  {n:>4} | {:>7.1} | {:>6.1} | {:>7.2}x | {:>12.1} | {:>11.1} | {:>11.1}x | {:>10} | {}",
            1e3 * band_s,
            1e3 * ref_s,
            ref_s / band_s,
            mb(band_peak),
            mb(ref_peak),
            ref_peak as f64 / band_peak.max(1) as f64,
            reference[0].1,
            if same { "yes" } else { "NO" }
        );
        ensure!(same, "band and reference stacks differ");
    }
    Ok(())
}
