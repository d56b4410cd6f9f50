//! Band generator == ESIM reference + accumulator, continuity across windows, and a moving edge.

use evpilot_core::event_stack::{EventStack, EventStackSpec};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::band::BandGenerator;
use super::esim::EsimReference;
use super::{Sensor, Thresholds, pixel_thresholds, random_walk_video};

/// Window length: divisible by every frame count used, so frame times are whole microseconds.
const WINDOW_US: u32 = 60_000;

/// A random continuous log-intensity video: per-pixel random walks, `frames` frames after the first.
fn video(w: usize, h: usize, frames: usize, step: f64, seed: u64) -> (Vec<f32>, Vec<f32>) {
    random_walk_video(w * h, frames, -2.0..0.0, step, seed)
}

/// Stacks of consecutive windows from the reference: events accumulated per window.
fn reference_stacks(spec: EventStackSpec, sensor: &Sensor, first: &[f32], frames: &[f32], k: usize) -> Vec<Vec<u16>> {
    reference_stacks_and_events(spec, sensor, first, frames, k).0
}

/// [`reference_stacks`] and every event they hold, in order.
fn reference_stacks_and_events(
    spec: EventStackSpec,
    sensor: &Sensor,
    first: &[f32],
    frames: &[f32],
    k: usize,
) -> (Vec<Vec<u16>>, Vec<evpilot_core::event_stack::Event>) {
    let w = usize::from(spec.sensor_width);
    let pixels = first.len();
    let mut esim = sensor.reference(w, first, 0.0).unwrap();
    let dt = f64::from(WINDOW_US) / k as f64;
    let (mut stacks, mut all) = (Vec::new(), Vec::new());
    for (win, chunk) in frames.chunks_exact(k * pixels).enumerate() {
        let t0 = win as f64 * f64::from(WINDOW_US);
        let times: Vec<f64> = (1..=k).map(|i| t0 + i as f64 * dt).collect();
        let mut events = Vec::new();
        esim.frames(chunk, &times, &mut events).unwrap();
        let mut counts = vec![0u16; spec.len()];
        let mut st = EventStack::new(spec, t0 as u64, &mut counts).unwrap();
        st.extend(&events);
        assert_eq!(st.stats().outside_window, 0);
        stacks.push(counts);
        all.extend(events);
    }
    (stacks, all)
}

fn band_stacks(spec: EventStackSpec, sensor: &Sensor, first: &[f32], frames: &[f32], k: usize) -> Vec<Vec<u16>> {
    let mut band = BandGenerator::new(spec, sensor.clone(), first).unwrap();
    frames
        .chunks_exact(k * first.len())
        .map(|chunk| {
            let mut counts = vec![0u16; spec.len()];
            band.window(chunk, &mut counts).unwrap();
            counts
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    /// Exactly equal stacks on random continuous videos with several crossings per frame, both
    /// polarities, per-pixel threshold mismatch and three consecutive windows.
    #[test]
    fn band_equals_reference_plus_accumulator(seed in any::<u64>(), step in 0.05f64..1.5, bins in 1u16..6, mismatch in 0.0f64..0.05) {
        let (w, h) = (13usize, 11usize);
        // Frames per window: a multiple of the bin count, dividing the window into whole microseconds.
        let k = 4 * usize::from(bins);
        let spec = EventStackSpec { sensor_width: w as u16, sensor_height: h as u16, downsample: 2, bins, window_us: WINDOW_US };
        let c = pixel_thresholds(w * h, 0.2, mismatch, seed ^ 1).unwrap().into();
        let (first, frames) = video(w, h, 3 * k, step, seed);
        let reference = reference_stacks(spec, &c, &first, &frames, k);
        let band = band_stacks(spec, &c, &first, &frames, k);
        let events: u64 = reference.iter().flatten().map(|&v| u64::from(v)).sum();
        prop_assert!(events > 0);
        prop_assert_eq!(band, reference);
    }

    /// The same with separate ON and OFF thresholds (the counting form) and a refractory period, alone
    /// and together.
    #[test]
    fn options_equal_reference_plus_accumulator(
        seed in any::<u64>(),
        step in 0.05f64..1.5,
        bins in 1u16..6,
        mismatch in 0.0f64..0.05,
        off in prop::option::of(0.1f64..0.4),
        refractory_us in prop::option::of(100.0f64..3000.0),
    ) {
        let (w, h) = (13usize, 11usize);
        let k = 4 * usize::from(bins);
        let spec = EventStackSpec { sensor_width: w as u16, sensor_height: h as u16, downsample: 2, bins, window_us: WINDOW_US };
        let sensor = Sensor::seeded(w * h, (0.2, off), mismatch, refractory_us.unwrap_or(0.0), seed ^ 1).unwrap();
        let (first, frames) = video(w, h, 3 * k, step, seed);
        let reference = reference_stacks(spec, &sensor, &first, &frames, k);
        let band = band_stacks(spec, &sensor, &first, &frames, k);
        prop_assert_eq!(BandGenerator::new(spec, sensor.clone(), &first).unwrap().counts_levels(), off.is_some());
        prop_assert_eq!(&band, &reference);
        let plain = band_stacks(spec, &pixel_thresholds(w * h, 0.2, mismatch, seed ^ 1).unwrap().into(), &first, &frames, k);
        let events = |s: &[Vec<u16>]| s.iter().flatten().map(|&v| u64::from(v)).sum::<u64>();
        if off.is_none() {
            // The levels move through dropped events, so the period only ever removes events.
            prop_assert!(events(&band) <= events(&plain));
        }
    }
}

#[test]
fn one_long_window_equals_the_sum_of_consecutive_windows() {
    let (w, h) = (9usize, 7usize);
    // Three windows of 20 frames, or one of 60 frames and three times as long: the same frame times.
    let spec = |bins: u16| EventStackSpec {
        sensor_width: w as u16,
        sensor_height: h as u16,
        downsample: 1,
        bins,
        window_us: WINDOW_US * if bins == 1 { 3 } else { 1 },
    };
    let c = Sensor::seeded(w * h, (0.15, Some(0.25)), 0.02, 500.0, 3).unwrap();
    let (first, frames) = video(w, h, 60, 0.4, 77);
    let short = band_stacks(spec(2), &c, &first, &frames, 20);
    let long = band_stacks(spec(1), &c, &first, &frames, 60);
    // Per pixel and polarity, the long window's single bin holds all the short windows' bins.
    let (s, l) = (spec(2), spec(1));
    for p in 0..w * h {
        for positive in [true, false] {
            let sum: u32 = short
                .iter()
                .map(|st| (0..2).map(|b| u32::from(st[p * s.channels() + s.channel(positive, b)])).sum::<u32>())
                .sum();
            assert_eq!(sum, u32::from(long[0][p * l.channels() + l.channel(positive, 0)]));
        }
    }
}

#[test]
fn a_moving_textured_edge_fires_on_events_only_where_it_passes() {
    // Bright textured region on the left, dark on the right; the edge moves right by 0.5 px per frame.
    let (w, h) = (40usize, 8usize);
    let k = 16;
    let spec = EventStackSpec {
        sensor_width: w as u16,
        sensor_height: h as u16,
        downsample: 1,
        bins: 4,
        window_us: WINDOW_US,
    };
    let image = |edge: f64| -> Vec<f32> {
        (0..w * h)
            .map(|p| {
                let (x, y) = ((p % w) as f64 + 0.5, (p / w) as f64);
                // Soft edge over one pixel, texture varying along y.
                let a = ((edge - x) + 0.5).clamp(0.0, 1.0);
                let bright = 0.6 + 0.3 * (y * 1.3).sin();
                ((0.05 + a * bright) as f32).ln()
            })
            .collect()
    };
    let first = image(10.0);
    let frames: Vec<f32> = (1..=k).flat_map(|i| image(10.0 + 0.5 * i as f64)).collect();
    let c = pixel_thresholds(w * h, 0.2, 0.0, 0).unwrap();
    let mut band = BandGenerator::new(spec, c.into(), &first).unwrap();
    let mut counts = vec![0u16; spec.len()];
    band.window(&frames, &mut counts).unwrap();
    for p in 0..w * h {
        let x = p % w;
        let on: u32 = (0..4).map(|b| u32::from(counts[p * 8 + spec.channel(true, b)])).sum();
        let off: u32 = (0..4).map(|b| u32::from(counts[p * 8 + spec.channel(false, b)])).sum();
        assert_eq!(off, 0, "pixel {p}: OFF events behind a brightening edge");
        if !(9..=18).contains(&x) {
            assert_eq!(on, 0, "column {x} is never crossed by the edge");
        }
    }
    let fired: usize = (10..18).filter(|&x| (0..h).all(|y| (0..4).any(|b| counts[(y * w + x) * 8 + b] > 0))).count();
    assert_eq!(fired, 8, "every column the edge sweeps fires in every row");
}

#[test]
fn bad_inputs_are_errors() {
    let spec = EventStackSpec { sensor_width: 4, sensor_height: 2, downsample: 1, bins: 2, window_us: WINDOW_US };
    let c = vec![0.2; 8];
    let per_pixel = Sensor::from(Thresholds::PerPixel(c.clone()));
    assert!(BandGenerator::new(spec, per_pixel.clone(), &[0.0; 7]).is_err());
    assert!(BandGenerator::new(spec, Thresholds::PerPixel(vec![0.0; 8]).into(), &[0.0; 8]).is_err());
    assert!(BandGenerator::new(spec, Thresholds::Uniform { pixels: 8, contrast: -0.2 }.into(), &[0.0; 8]).is_err());
    assert!(BandGenerator::new(spec, Thresholds::Uniform { pixels: 7, contrast: 0.2 }.into(), &[0.0; 8]).is_err());
    let bad_off = Sensor { off: Some(Thresholds::Uniform { pixels: 8, contrast: 0.0 }), ..per_pixel.clone() };
    assert!(matches!(BandGenerator::new(spec, bad_off, &[0.0; 8]), Err(super::EventError::Contrast(_))));
    let bad_refractory = Sensor { refractory_us: f64::NAN, ..per_pixel.clone() };
    assert!(BandGenerator::new(spec, bad_refractory, &[0.0; 8]).is_err());
    let mut band = BandGenerator::new(spec, per_pixel, &[0.0; 8]).unwrap();
    let mut counts = vec![0u16; spec.len()];
    assert!(band.window(&[0.0; 12], &mut counts).is_err());
    let mut nan = [0.0f32; 8];
    nan[5] = f32::NAN;
    assert!(matches!(band.window(&nan, &mut counts), Err(super::EventError::NonFinite(5))));
    band.frame(&[0.1; 8], 100.0, 0, &mut counts).unwrap();
    assert!(band.frame(&[0.1; 8], 100.0, 0, &mut counts).is_err(), "a frame must follow the previous one");
    assert!(pixel_thresholds(4, -0.1, 0.0, 0).is_err());
    assert!(EsimReference::new(4, &c, &c, 0.0, &[0.0; 6], 0.0).is_err());
}

#[test]
fn refractory_period_drops_events_but_moves_the_reference() {
    // One pixel ramps from 0 to 1.25 within one frame interval of 1001 µs: 12 crossings of C = 0.1,
    // at 80.08 µs, 160.16 µs, … (k · 0.1 / 1.25 · 1001), none on a whole microsecond.
    let c = vec![0.1];
    let mut esim = EsimReference::new(1, &c, &c, 250.0, &[0.0], 0.0).unwrap();
    let mut events = Vec::new();
    esim.frames(&[1.25, 1.25], &[1001.0, 2001.0], &mut events).unwrap();
    let times: Vec<u64> = events.iter().map(|e| e.t_us).collect();
    // Kept: 80.08; then the first ≥ 330.08 is 400.4; then ≥ 650.4: 720.72; then ≥ 970.72: none within
    // the ramp (960.96 is too early). The reference still moved through every level, so the next rise
    // starts from 1.2.
    assert_eq!(times, [80, 400, 720], "a 250 µs refractory period keeps every fourth crossing");
    esim.frames(&[1.31], &[3001.0], &mut events).unwrap();
    assert_eq!(events.len(), 4, "1.31 crosses 1.3 only: the reference had reached 1.2");
    assert!(events.iter().all(|e| e.positive));
}

#[test]
fn a_level_reached_exactly_at_a_frame_time_stays_in_that_frames_window() {
    // C = 0.5 and a frame at exactly 0.5: the crossing's interpolated time is the frame time, 1000 µs,
    // the end of the window [0, 1000) that the band generator counts it in.
    let spec = EventStackSpec { sensor_width: 1, sensor_height: 1, downsample: 1, bins: 2, window_us: 1000 };
    let c = vec![0.5];
    let mut esim = EsimReference::new(1, &c, &c, 0.0, &[0.0], 0.0).unwrap();
    let mut events = Vec::new();
    esim.frames(&[0.25, 0.5], &[500.0, 1000.0], &mut events).unwrap();
    assert_eq!(events.iter().map(|e| e.t_us).collect::<Vec<_>>(), [999]);
    let mut reference = vec![0u16; spec.len()];
    let mut stack = EventStack::new(spec, 0, &mut reference).unwrap();
    stack.extend(&events);
    assert_eq!(stack.stats().outside_window, 0);
    let mut band = BandGenerator::new(spec, Thresholds::PerPixel(c).into(), &[0.0]).unwrap();
    let mut counts = vec![0u16; spec.len()];
    band.window(&[0.25, 0.5], &mut counts).unwrap();
    assert_eq!(counts[spec.channel(true, 1)], 1, "the second frame's bin");
    assert_eq!(counts, reference);
}

#[test]
fn the_band_generator_applies_the_same_refractory_period() {
    // The reference test's ramp through the band generator: 3 of 12 crossings in the first interval,
    // then the single crossing of 1.3.
    let spec = EventStackSpec { sensor_width: 1, sensor_height: 1, downsample: 1, bins: 1, window_us: 1000 };
    let sensor = Sensor { refractory_us: 250.0, ..Thresholds::PerPixel(vec![0.1]).into() };
    let mut band = BandGenerator::new(spec, sensor, &[0.0]).unwrap();
    let mut counts = vec![0u16; spec.len()];
    let on = |counts: &[u16]| counts[spec.channel(true, 0)];
    band.window(&[1.25], &mut counts).unwrap();
    assert_eq!(on(&counts), 3);
    band.window(&[1.25], &mut counts).unwrap();
    assert_eq!(on(&counts), 0);
    band.window(&[1.31], &mut counts).unwrap();
    assert_eq!(on(&counts), 1);
}

#[test]
fn converting_a_video_matches_the_reference_and_rejects_bad_input() {
    use super::convert::{ConvertOptions, Video, prepare};
    let (w, h, frames) = (10usize, 6usize, 41usize);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut cur: Vec<f32> = (0..w * h).map(|_| rng.random_range(0.2..0.8)).collect();
    let mut intensity = Vec::new();
    for _ in 0..frames {
        intensity.extend_from_slice(&cur);
        for v in &mut cur {
            *v = (*v + rng.random_range(-0.08..0.08)).clamp(0.0, 1.0);
        }
    }
    // 1 kHz frames: 40 intervals over two 20 ms windows of 4 bins.
    let times: Vec<u64> = (0..frames as u64).map(|k| 5_000 + 1_000 * k).collect();
    let video = Video { width: w, height: h, intensity: &intensity, times_us: &times };
    let opts = ConvertOptions {
        contrast: 0.15,
        contrast_off: None,
        mismatch_sigma: 0.01,
        seed: 4,
        bins: 4,
        window_us: 20_000,
        downsample: 2,
        refractory_us: 0.0,
        noise: super::noise::NoiseModel::default(),
    };
    let with_options = ConvertOptions { contrast_off: Some(0.22), refractory_us: 1500.0, ..opts };
    for opts in [opts, with_options] {
        let prepared = prepare(&video, &opts).unwrap();
        let (stacks, spec, n) = prepared.stacks(&opts).unwrap();
        assert_eq!((n, stacks.len()), (2, 2 * spec.len()));
        let events = prepared.events().unwrap();
        assert!(!events.is_empty());
        for win in 0..n {
            let mut counts = vec![0u16; spec.len()];
            let mut st = EventStack::new(spec, 5_000 + 20_000 * win as u64, &mut counts).unwrap();
            st.extend(&events);
            assert_eq!(&stacks[win * spec.len()..(win + 1) * spec.len()], &counts[..], "window {win}, {opts:?}");
        }
    }
    let bad_times: Vec<u64> = times.iter().map(|&t| if t == 9_000 { 7_000 } else { t }).collect();
    let err = prepare(&Video { times_us: &bad_times, ..video }, &opts).unwrap_err().to_string();
    assert!(err.contains("increase strictly"), "{err}");
    let mut nan = intensity.clone();
    nan[77] = f32::NAN;
    let err = prepare(&Video { intensity: &nan, ..video }, &opts).unwrap_err().to_string();
    assert!(err.contains("frame 1, pixel 17"), "{err}");
    let err = prepare(&video, &ConvertOptions { contrast: 0.0, ..opts }).unwrap_err().to_string();
    assert!(err.contains("contrast"), "{err}");
    let err = prepare(&Video { times_us: &times[..3], ..video }, &opts).unwrap_err().to_string();
    assert!(err.contains("3 timestamps for 41 frames"), "{err}");
}

/// On 8-bit videos a pixel can return exactly to a contrast level; there the reference (which counts a
/// crossing that reaches the level, `cross ≥ now`) and the band rule (`⌊(L − L₀)/C⌋`, which needs the
/// level to be passed) disagree by one event. The stacks then differ only by such ties: measured here
/// 1.2 % of the events at worst over 20 seeds with a tie-prone threshold; the test bounds it at 2 %
/// (REFERENCE.md: "differs only at exact lattice ties").
#[test]
fn eight_bit_videos_with_level_ties_give_equal_stacks() {
    let (w, h, k) = (16usize, 12usize, 20usize);
    let spec = EventStackSpec {
        sensor_width: w as u16,
        sensor_height: h as u16,
        downsample: 1,
        bins: 4,
        window_us: WINDOW_US,
    };
    let dt = WINDOW_US as usize / k;
    let (mut ties, mut total) = (0, 0);
    for seed in 0..20u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut q: Vec<i32> = (0..w * h).map(|_| rng.random_range(40..200)).collect();
        let log8 = |q: &[i32]| q.iter().map(|&v| (1e-3 + v as f32 / 255.0).ln()).collect::<Vec<f32>>();
        let first = log8(&q);
        let mut frames = Vec::new();
        for _ in 0..2 * k {
            for v in &mut q {
                *v = (*v + rng.random_range(-12..=12)).clamp(0, 255);
            }
            frames.extend(log8(&q));
        }
        // A contrast that is exactly a log-ratio of 8-bit values makes ties frequent.
        let c = vec![(1e-3f32 + 120.0 / 255.0).ln() - (1e-3f32 + 100.0 / 255.0).ln(); w * h];
        let sensor = Thresholds::PerPixel(c).into();
        let (reference, events) = reference_stacks_and_events(spec, &sensor, &first, &frames, k);
        // A level reached at a frame time is stamped in the frame's last microsecond, where a crossing
        // between frames lands with probability 1 / 3000.
        ties += events.iter().filter(|e| (e.t_us as usize + 1).is_multiple_of(dt)).count();
        total += events.len();
        assert_eq!(band_stacks(spec, &sensor, &first, &frames, k), reference, "seed {seed}");
    }
    assert!(ties > 10 * total / dt, "the 8-bit video should produce level ties: {ties} of {total} events");
}

#[test]
fn bands_beyond_i16_widen_the_storage_and_still_match_the_reference() {
    // Pixels drifting ~1 log unit a frame, up or down, at C = 0.001: ~1000 crossings a frame, and
    // bands past ±32,767 after ~33 frames.
    let (w, h, k, windows) = (6, 3, 4, 12);
    let spec = EventStackSpec { sensor_width: 6, sensor_height: 3, downsample: 3, bins: 2, window_us: WINDOW_US };
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let first: Vec<f32> = (0..w * h).map(|_| rng.random_range(-1.0..1.0)).collect();
    let sign: Vec<f32> = (0..w * h).map(|p| if p % 3 == 0 { -1.0 } else { 1.0 }).collect();
    let mut cur = first.clone();
    let mut frames = Vec::new();
    for _ in 0..k * windows {
        for (v, s) in cur.iter_mut().zip(&sign) {
            *v += s * rng.random_range(0.9..1.1f32);
        }
        frames.extend_from_slice(&cur);
    }
    let c = Sensor::from(Thresholds::Uniform { pixels: w * h, contrast: 0.001 });
    let reference = reference_stacks(spec, &c, &first, &frames, k);
    let mut band = BandGenerator::new(spec, c, &first).unwrap();
    let mut stacks = Vec::new();
    for (i, chunk) in frames.chunks_exact(k * w * h).enumerate() {
        let mut counts = vec![0u16; spec.len()];
        band.window(chunk, &mut counts).unwrap();
        stacks.push(counts);
        assert_eq!(band.bands_are_wide(), i >= 8, "narrow until the bands pass ±32,767 (window {i})");
    }
    assert_eq!(stacks, reference);
    assert!(reference.iter().flatten().any(|&n| n > 10_000), "thousands of events per stack pixel and bin");
}

#[test]
fn levels_reached_exactly_are_crossed_rising_and_falling_as_in_esim() {
    // Threshold and intensities are exact binary fractions, so frames land exactly on levels (but not
    // a window's last frame: its events would fall on the window's end, outside the stack).
    let spec = EventStackSpec { sensor_width: 1, sensor_height: 1, downsample: 1, bins: 1, window_us: WINDOW_US };
    let sensor: Sensor = Thresholds::Uniform { pixels: 1, contrast: 0.25 }.into();
    let frames = [-0.25, -0.5, -0.25, -0.125, 0.0, 0.25, 0.0, -0.125, -0.25, -0.25, -0.75, -0.625];
    let reference = reference_stacks(spec, &sensor, &[0.0], &frames, 4);
    let band = band_stacks(spec, &sensor, &[0.0], &frames, 4);
    assert_eq!(reference, [vec![1, 2], vec![2, 1], vec![0, 3]], "ESIM's counts (ON, OFF) per window");
    assert_eq!(band, reference);
}
