//! `evpilot events`: convert a high-frame-rate video into event stacks (`.npy`) with the band
//! generator and, with `--sparse`, into sparse events from the ESIM-style reference (`.npy` or CSV).
//!
//! Input: a `.npy` array `[T, H, W]` of intensities — `uint8` (0–255) or `float32`/`float64` in
//! [0, 1] — or a folder of PNG frames (8-bit gray, RGB or RGBA, or 16-bit gray; taken in file-name
//! order, RGB as Rec. 601 luma), and either `--timestamps` (a 1-D `.npy`: floats are seconds,
//! integers microseconds) or `--fps`. Output stacks: `uint16 [windows, H/d, W/d, 2·bins]` (HWC per window, ON channels first;
//! `docs/formats.md`). Sparse events: `int64 [N, 4]` rows `(t_us, x, y, p)` with `p = ±1`, or CSV with
//! the header `t_us,x,y,p`.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use clap::Args;
use evpilot_sim::events::convert::{ConvertOptions, Video, prepare};
use evpilot_sim::events::noise::NoiseModel;
use npyz::WriterBuilder;

/// Arguments of `evpilot events`.
#[derive(Debug, Args)]
pub struct EventsArgs {
    /// Input video: `.npy` array `[T, H, W]` (uint8, or float in [0, 1]), or a folder of PNG frames.
    #[arg(long)]
    pub video: PathBuf,
    /// Frame timestamps: 1-D `.npy` (floats: seconds; integers: microseconds).
    #[arg(long, conflicts_with = "fps")]
    pub timestamps: Option<PathBuf>,
    /// Frame rate, Hz, when the frames are equally spaced (instead of `--timestamps`).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Contrast threshold C, log-intensity units (the ON threshold when --contrast-off is given).
    #[arg(long, default_value_t = 0.2)]
    pub contrast: f64,
    /// OFF threshold, log-intensity units (default: --contrast).
    #[arg(long)]
    pub contrast_off: Option<f64>,
    /// Standard deviation of the per-pixel threshold mismatch.
    #[arg(long, default_value_t = 0.0)]
    pub mismatch: f64,
    /// Seed of the threshold mismatch.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Temporal bins per stack.
    #[arg(long, default_value_t = 5)]
    pub bins: u16,
    /// Window per stack, ms (the control period).
    #[arg(long, default_value_t = 20.0)]
    pub window_ms: f64,
    /// Integer divisor of pixel coordinates (3: 640×480 → 213×160).
    #[arg(long, default_value_t = 1)]
    pub downsample: u16,
    /// Refractory period, ms (stacks and sparse events).
    #[arg(long, default_value_t = 0.0)]
    pub refractory_ms: f64,
    /// Shot-noise events per pixel per second added to the stacks (v2e "noisy": 5).
    #[arg(long, default_value_t = 0.0)]
    pub shot_hz: f64,
    /// Leak events per pixel per second added to the stacks (v2e "noisy": 0.1).
    #[arg(long, default_value_t = 0.0)]
    pub leak_hz: f64,
    /// Output event stacks (`.npy`).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write sparse events (`.npy` or `.csv`).
    #[arg(long)]
    pub sparse: Option<PathBuf>,
}

/// Reads a whole `.npy` file of any of `u8`, `f32`, `f64` as `f32` intensities in [0, 1] with its shape.
fn read_video(path: &Path) -> Result<(Vec<f32>, Vec<u64>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..]).with_context(|| format!("{}: not a .npy file", path.display()))?;
    let shape = npy.shape().to_vec();
    ensure!(shape.len() == 3, "{}: expected a [T, H, W] array, got shape {shape:?}", path.display());
    let npy = match npy.try_data::<u8>() {
        Ok(data) => {
            return Ok((data.into_iter().map(|v| v.map(|b| f32::from(b) / 255.0)).collect::<Result<_, _>>()?, shape));
        }
        Err(npy) => npy,
    };
    let npy = match npy.try_data::<f32>() {
        Ok(data) => return Ok((data.into_iter().collect::<Result<_, _>>()?, shape)),
        Err(npy) => npy,
    };
    match npy.try_data::<f64>() {
        Ok(data) => Ok((data.into_iter().map(|v| v.map(|x| x as f32)).collect::<Result<_, _>>()?, shape)),
        Err(npy) => bail!("{}: dtype {:?} not supported (uint8, float32, float64)", path.display(), npy.dtype()),
    }
}

/// Reads a folder of PNG frames (sorted by file name) as intensities in [0, 1] with shape `[T, H, W]`.
fn read_png_folder(dir: &Path) -> Result<(Vec<f32>, Vec<u64>)> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
        .collect();
    paths.sort();
    ensure!(!paths.is_empty(), "{}: no .png frames", dir.display());
    let mut out = Vec::new();
    let mut size = None;
    for p in &paths {
        let file = std::fs::File::open(p).with_context(|| format!("opening {}", p.display()))?;
        let mut reader = png::Decoder::new(std::io::BufReader::new(file))
            .read_info()
            .with_context(|| format!("{}: not a PNG", p.display()))?;
        let mut buf = vec![0u8; reader.output_buffer_size().context("PNG too large")?];
        let info = reader.next_frame(&mut buf).with_context(|| format!("decoding {}", p.display()))?;
        let (w, h) = (info.width as usize, info.height as usize);
        ensure!(size.is_none_or(|s| s == (w, h)), "{}: {w}×{h} differs from the first frame's {:?}", p.display(), size);
        size = Some((w, h));
        let data = &buf[..info.buffer_size()];
        let luma = |r: u8, g: u8, b: u8| (0.299 * f32::from(r) + 0.587 * f32::from(g) + 0.114 * f32::from(b)) / 255.0;
        match (info.color_type, info.bit_depth) {
            (png::ColorType::Grayscale, png::BitDepth::Eight) => out.extend(data.iter().map(|&v| f32::from(v) / 255.0)),
            (png::ColorType::Grayscale, png::BitDepth::Sixteen) => {
                out.extend(data.chunks_exact(2).map(|c| f32::from(u16::from_be_bytes([c[0], c[1]])) / 65535.0));
            }
            (png::ColorType::Rgb, png::BitDepth::Eight) => {
                out.extend(data.chunks_exact(3).map(|c| luma(c[0], c[1], c[2])))
            }
            (png::ColorType::Rgba, png::BitDepth::Eight) => {
                out.extend(data.chunks_exact(4).map(|c| luma(c[0], c[1], c[2])))
            }
            (c, d) => bail!("{}: {c:?} at {d:?} not supported (8-bit gray/RGB/RGBA, 16-bit gray)", p.display()),
        }
    }
    let (w, h) = size.unwrap_or((0, 0));
    Ok((out, vec![paths.len() as u64, h as u64, w as u64]))
}

/// Reads timestamps as microseconds.
fn read_times_us(path: &Path) -> Result<Vec<u64>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..]).with_context(|| format!("{}: not a .npy file", path.display()))?;
    ensure!(npy.shape().len() == 1, "{}: timestamps must be 1-D, got shape {:?}", path.display(), npy.shape());
    let seconds = |s: f64| -> Result<u64> {
        ensure!(s.is_finite() && s >= 0.0, "{}: timestamp {s} s is not a finite time ≥ 0", path.display());
        Ok((s * 1e6).round() as u64)
    };
    let npy = match npy.try_data::<f64>() {
        Ok(d) => return d.into_iter().map(|v| seconds(v?)).collect(),
        Err(npy) => npy,
    };
    let npy = match npy.try_data::<f32>() {
        Ok(d) => return d.into_iter().map(|v| seconds(f64::from(v?))).collect(),
        Err(npy) => npy,
    };
    let npy = match npy.try_data::<i64>() {
        Ok(d) => {
            return d
                .into_iter()
                .map(|v| u64::try_from(v?).with_context(|| format!("{}: negative timestamp", path.display())))
                .collect();
        }
        Err(npy) => npy,
    };
    match npy.try_data::<u64>() {
        Ok(d) => Ok(d.into_iter().collect::<Result<_, _>>()?),
        Err(npy) => {
            bail!("{}: timestamp dtype {:?} not supported (float seconds or int µs)", path.display(), npy.dtype())
        }
    }
}

/// Runs `evpilot events`.
pub fn run(args: &EventsArgs) -> Result<()> {
    let (intensity, shape) = if args.video.is_dir() { read_png_folder(&args.video)? } else { read_video(&args.video)? };
    let (frames, height, width) = (shape[0] as usize, shape[1] as usize, shape[2] as usize);
    let times_us = match (&args.timestamps, args.fps) {
        (Some(p), None) => read_times_us(p)?,
        (None, Some(fps)) => {
            ensure!(fps.is_finite() && fps > 0.0, "--fps {fps} must be > 0");
            (0..frames).map(|k| (k as f64 * 1e6 / fps).round() as u64).collect()
        }
        _ => bail!("give the frame times with --timestamps FILE.npy or --fps HZ"),
    };
    ensure!(
        args.window_ms > 0.0 && args.window_ms * 1e3 < f64::from(u32::MAX),
        "--window-ms {} must be > 0",
        args.window_ms
    );
    let opts = ConvertOptions {
        contrast: args.contrast,
        contrast_off: args.contrast_off,
        mismatch_sigma: args.mismatch,
        seed: args.seed,
        bins: args.bins,
        window_us: (args.window_ms * 1e3).round() as u32,
        downsample: args.downsample,
        refractory_us: args.refractory_ms * 1e3,
        noise: NoiseModel { shot_rate_hz: args.shot_hz, leak_rate_hz: args.leak_hz },
    };
    ensure!(args.shot_hz >= 0.0 && args.leak_hz >= 0.0, "--shot-hz and --leak-hz must be >= 0");
    let video = Video { width, height, intensity: &intensity, times_us: &times_us };
    let prepared = prepare(&video, &opts).with_context(|| format!("converting {}", args.video.display()))?;
    let (stacks, spec, n) = prepared.stacks(&opts)?;
    let dims = [n as u64, spec.height() as u64, spec.width() as u64, spec.channels() as u64];
    write_npy(&args.out, &dims, stacks.iter().copied())?;
    let total: u64 = stacks.iter().map(|&c| u64::from(c)).sum();
    println!(
        "{}: {n} stacks of {}x{}x{} ({total} events) -> {}",
        args.video.display(),
        dims[1],
        dims[2],
        dims[3],
        args.out.display()
    );
    if let Some(sparse) = &args.sparse {
        let events = prepared.events()?;
        let rows =
            events.iter().map(|e| [e.t_us as i64, i64::from(e.x), i64::from(e.y), if e.positive { 1 } else { -1 }]);
        if sparse.extension().is_some_and(|e| e == "csv") {
            let mut f = BufWriter::new(
                std::fs::File::create(sparse).with_context(|| format!("creating {}", sparse.display()))?,
            );
            writeln!(f, "t_us,x,y,p")?;
            for [t, x, y, p] in rows {
                writeln!(f, "{t},{x},{y},{p}")?;
            }
            f.flush()?;
        } else {
            write_npy(sparse, &[events.len() as u64, 4], rows.flatten())?;
        }
        println!("{} sparse events -> {}", events.len(), sparse.display());
    }
    Ok(())
}

fn write_npy<T: npyz::AutoSerialize>(path: &Path, shape: &[u64], data: impl IntoIterator<Item = T>) -> Result<()> {
    let tmp = path.with_extension("npy.tmp");
    {
        let file = std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let mut w = npyz::WriteOptions::new().default_dtype().shape(shape).writer(BufWriter::new(file)).begin_nd()?;
        w.extend(data)?;
        w.finish()?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}
