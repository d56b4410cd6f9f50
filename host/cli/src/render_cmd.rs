//! `evpilot render`: what the event camera sees. Flies the scripted controller for `--steps` control
//! steps in a seeded training forest (or a test forest), then renders the last control step as
//! `--frames` frames at poses along its dynamics substeps, runs the band event generator over them, and writes
//! `frame.png` (the last grayscale frame) and `events.png` (ON events red, OFF events blue).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, ensure};
use clap::Args;
use evpilot_core::event_stack::EventStackSpec;
use evpilot_sim::controller::HoverAndGo;
use evpilot_sim::events::band::BandGenerator;
use evpilot_sim::events::pixel_thresholds;
use evpilot_sim::render::camera::Camera;
use evpilot_sim::render::scene::Scene;
use evpilot_sim::render::{poses_in_step, render};
use evpilot_sim::{Env, EnvModel};

use crate::pipeline::{PipelineConfig, pick_scenario};

/// Arguments of `evpilot render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Run config (TOML).
    #[arg(long, default_value = "configs/quick.toml")]
    pub config: PathBuf,
    /// Seed of the training forest (ignored with `--test-forest`).
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Render in test forest 0..20 instead.
    #[arg(long)]
    pub test_forest: Option<usize>,
    /// Control steps to fly before rendering.
    #[arg(long, default_value_t = 100)]
    pub steps: u32,
    /// Frames rendered over the last control step.
    #[arg(long, default_value_t = 16)]
    pub frames: usize,
    /// Contrast threshold of the event generator, log units.
    #[arg(long, default_value_t = 0.2)]
    pub contrast: f64,
    /// Output directory (default `runs/<name>/render-...`).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

fn write_png(path: &Path, width: usize, height: usize, color: png::ColorType, data: &[u8]) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width as u32, height as u32);
    enc.set_color(color);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(data)?;
    Ok(())
}

/// Runs `evpilot render`.
pub fn run(args: &RenderArgs) -> Result<()> {
    ensure!(args.frames >= 1, "--frames must be at least 1");
    let mut cfg = PipelineConfig::load(&args.config)?;
    cfg.sim.task.end_on_success = false;
    cfg.sim.task.max_steps = args.steps + 1;
    let model = EnvModel::new(cfg.sim.clone())?;
    let (scenario, label) = pick_scenario(&model, args.test_forest, args.seed)?;
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(&cfg.name).join(format!("render-{label}")));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let scene = Scene::new(&scenario.forest, 4.0, 150.0, args.seed);
    let mut env = Env::new(model, scenario);
    let ctl = HoverAndGo::default();
    let mut before = *env.quad();
    let mut substeps = Vec::new();
    for _ in 0..args.steps {
        before = *env.quad();
        substeps.clear();
        if env.step_recording(ctl.command_action(&env), &mut substeps)?.done.is_some() {
            break;
        }
    }
    let after = *env.quad();

    let cam = Camera::dvxplorer();
    let (w, h) = (cam.width, cam.height);
    let mut img = vec![0.0f32; w * h];
    render(&cam, &scene, &before, &mut img, None);
    let first: Vec<f32> = img.iter().map(|&i| (1e-3 + i).ln()).collect();
    let mut frames = Vec::with_capacity(args.frames * w * h);
    for pose in poses_in_step(&before, &substeps, args.frames) {
        render(&cam, &scene, &pose, &mut img, None);
        frames.extend(img.iter().map(|&i| (1e-3 + i).ln()));
    }
    let spec =
        EventStackSpec { sensor_width: w as u16, sensor_height: h as u16, downsample: 1, bins: 1, window_us: 20_000 };
    let mut band = BandGenerator::new(spec, pixel_thresholds(w * h, args.contrast, 0.0, 0)?.into(), &first)?;
    let mut counts = vec![0u16; spec.len()];
    band.window(&frames, &mut counts)?;

    let gray: Vec<u8> = img.iter().map(|&i| (i * 255.0).round().clamp(0.0, 255.0) as u8).collect();
    write_png(&out.join("frame.png"), w, h, png::ColorType::Grayscale, &gray)?;
    let scale = |c: u16| (80 + 60 * u32::from(c)).min(255) as u8;
    let rgb: Vec<u8> = counts
        .chunks_exact(2)
        .flat_map(|c| match (c[0], c[1]) {
            (0, 0) => [255, 255, 255],
            (on, off) if on >= off => [scale(on), 0, 0],
            (_, off) => [0, 0, scale(off)],
        })
        .collect();
    write_png(&out.join("events.png"), w, h, png::ColorType::Rgb, &rgb)?;
    let (on, off) = counts.chunks_exact(2).fold((0u64, 0u64), |(a, b), c| (a + u64::from(c[0]), b + u64::from(c[1])));
    let v = after.vel_world_mps;
    println!(
        "{label}: step {}, speed {:.2} m/s, {} frames over the last 20 ms: {on} ON + {off} OFF events",
        env.state().stats.steps,
        (v.x * v.x + v.y * v.y + v.z * v.z).sqrt(),
        args.frames
    );
    println!("wrote {} and {}", out.join("frame.png").display(), out.join("events.png").display());
    Ok(())
}
