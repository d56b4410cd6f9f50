//! M3ED recordings (Chaney et al., CVPR 2023) as real-world training pairs: event stacks in our
//! camera's layout and three-band distance maps from the ground-truth depth.
//!
//! Layout read (daniilidis-group/m3ed): `<seq>_data.h5` with `/prophesee/left/{x, y, t, p}` (u16,
//! u16, i64 µs, i8), `/prophesee/left/ms_map_idx` (index of the first event at or after each
//! millisecond) and `/prophesee/left/calib/intrinsics` (`fx, fy, cx, cy`); `<seq>_depth_gt.h5` beside
//! it with `/depth/prophesee/left` (f32, `N × H × W`, m, 0 or non-finite where unknown) and `/ts`
//! (µs). Datasets may be LZF-compressed.
//!
//! Geometry: M3ED's pinhole (distortion ignored) is mapped onto ours (same optical axis): every
//! event pixel goes to the nearest pixel of our sensor or is dropped outside it, and our depth image
//! is resampled from theirs (nearest, z-depth turned into ray distance; unknown = no obstacle). The
//! three-band map is then computed exactly as for rendered depth. Rows are consecutive control
//! windows from the recording's start; each row's map comes from the depth frame nearest to the
//! window's end. One file is one episode.

use std::path::{Path, PathBuf};

use evpilot_core::event_stack::EventStack;
use evpilot_sim::events::camera_rig::EventCameraConfig;
use evpilot_sim::render::distance_bands::three_band_distance_map;
use hdf5_metno as hdf5;

use crate::error::LearnError;
use crate::sequences::EventSequences;

/// Pinhole intrinsics of an M3ED camera, px.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal lengths.
    pub fx: f64,
    /// Focal lengths.
    pub fy: f64,
    /// Principal point.
    pub cx: f64,
    /// Principal point.
    pub cy: f64,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
}

/// The pixel correspondences between an M3ED camera and ours.
struct Remap {
    /// Our sensor pixel `(x, y)` of every M3ED pixel (row-major), if inside our sensor.
    event_px: Vec<Option<(u16, u16)>>,
    /// For every pixel of ours: the M3ED pixel index and the z-to-ray-distance factor.
    depth_src: Vec<Option<(usize, f32)>>,
}

impl Remap {
    fn new(theirs: &Intrinsics, ours: &EventCameraConfig) -> Self {
        let cam = ours.camera();
        let (w, h, f) = (cam.width as f64, cam.height as f64, cam.focal_px);
        let event_px = (0..theirs.height)
            .flat_map(|y| (0..theirs.width).map(move |x| (x, y)))
            .map(|(x, y)| {
                let (nx, ny) = ((x as f64 - theirs.cx) / theirs.fx, (y as f64 - theirs.cy) / theirs.fy);
                let (u, v) = ((nx * f + 0.5 * w - 0.5).round(), (ny * f + 0.5 * h - 0.5).round());
                (u >= 0.0 && v >= 0.0 && u < w && v < h).then_some((u as u16, v as u16))
            })
            .collect();
        let depth_src = (0..cam.height)
            .flat_map(|v| (0..cam.width).map(move |u| (u, v)))
            .map(|(u, v)| {
                let (nx, ny) = ((u as f64 + 0.5 - 0.5 * w) / f, (v as f64 + 0.5 - 0.5 * h) / f);
                let (x, y) = ((nx * theirs.fx + theirs.cx).round(), (ny * theirs.fy + theirs.cy).round());
                let inside = x >= 0.0 && y >= 0.0 && (x as usize) < theirs.width && (y as usize) < theirs.height;
                inside.then(|| (y as usize * theirs.width + x as usize, (1.0 + nx * nx + ny * ny).sqrt() as f32))
            })
            .collect();
        Self { event_px, depth_src }
    }

    /// Our depth image (ray distance, m; infinite where unknown or outside M3ED's view).
    fn depth(&self, theirs_z_m: &[f32], out: &mut [f32]) {
        for (d, src) in out.iter_mut().zip(&self.depth_src) {
            *d = match *src {
                Some((i, k)) if theirs_z_m[i].is_finite() && theirs_z_m[i] > 0.0 => theirs_z_m[i] * k,
                _ => f32::INFINITY,
            };
        }
    }
}

fn h5err(path: &Path, what: &str, e: hdf5::Error) -> LearnError {
    LearnError::Data { path: path.to_path_buf(), why: format!("{what}: {e}") }
}

/// The depth file next to `data` (`<seq>_data.h5` → `<seq>_depth_gt.h5`).
pub fn depth_path(data: &Path) -> Result<PathBuf, LearnError> {
    let name = data.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    let seq = name.strip_suffix("_data.h5").ok_or_else(|| LearnError::Data {
        path: data.to_path_buf(),
        why: "an M3ED data file is named `<sequence>_data.h5`".into(),
    })?;
    Ok(data.with_file_name(format!("{seq}_depth_gt.h5")))
}

/// Loads at most `max_windows` control windows of each file in `files` (see the module docs).
pub fn load(
    files: &[PathBuf],
    camera: &EventCameraConfig,
    control_dt_s: f64,
    max_windows: usize,
) -> Result<EventSequences, LearnError> {
    let spec = camera.spec(control_dt_s);
    let band_len = camera.band_map_len();
    let mut out =
        EventSequences { hwc: [spec.height(), spec.width(), spec.channels()], band_len, ..Default::default() };
    for file in files {
        let start = out.rows();
        load_file(file, camera, control_dt_s, max_windows, &mut out)?;
        if out.rows() > start {
            out.episodes.push(start..out.rows());
        }
    }
    Ok(out)
}

fn load_file(
    data_path: &Path,
    camera: &EventCameraConfig,
    control_dt_s: f64,
    max_windows: usize,
    out: &mut EventSequences,
) -> Result<(), LearnError> {
    let data = hdf5::File::open(data_path).map_err(|e| h5err(data_path, "opening", e))?;
    let depth_file_path = depth_path(data_path)?;
    let depth_file = hdf5::File::open(&depth_file_path).map_err(|e| h5err(&depth_file_path, "opening", e))?;
    let ds = |f: &hdf5::File, path: &Path, name: &str| f.dataset(name).map_err(|e| h5err(path, name, e));
    let k: Vec<f64> = ds(&data, data_path, "prophesee/left/calib/intrinsics")?
        .read_raw()
        .map_err(|e| h5err(data_path, "intrinsics", e))?;
    let depth = ds(&depth_file, &depth_file_path, "depth/prophesee/left")?;
    let shape = depth.shape();
    if k.len() != 4 || shape.len() != 3 {
        return Err(LearnError::Data {
            path: data_path.to_path_buf(),
            why: format!("intrinsics {k:?} (want fx, fy, cx, cy), depth shape {shape:?} (want N × H × W)"),
        });
    }
    let theirs = Intrinsics { fx: k[0], fy: k[1], cx: k[2], cy: k[3], width: shape[2], height: shape[1] };
    let remap = Remap::new(&theirs, camera);
    let depth_ts: Vec<i64> =
        ds(&depth_file, &depth_file_path, "ts")?.read_raw().map_err(|e| h5err(&depth_file_path, "ts", e))?;
    let ms_idx: Vec<u64> =
        ds(&data, data_path, "prophesee/left/ms_map_idx")?.read_raw().map_err(|e| h5err(data_path, "ms_map_idx", e))?;
    let [x_ds, y_ds, t_ds, p_ds] = ["x", "y", "t", "p"].map(|n| ds(&data, data_path, &format!("prophesee/left/{n}")));
    let (x_ds, y_ds, t_ds, p_ds) = (x_ds?, y_ds?, t_ds?, p_ds?);
    let spec = camera.spec(control_dt_s);
    let window_ms = (control_dt_s * 1000.0).round() as usize;
    if window_ms == 0 || depth_ts.is_empty() || depth_ts.len() != shape[0] {
        return Err(LearnError::Data {
            path: depth_file_path,
            why: format!("{} depth timestamps for {} frames", depth_ts.len(), shape[0]),
        });
    }
    let windows = (ms_idx.len().saturating_sub(1) / window_ms).min(max_windows);
    let mut counts = vec![0u16; spec.len()];
    let mut ours = vec![0.0f32; camera.width_px * camera.height_px];
    let mut band = vec![0.0f32; out.band_len];
    let mut loaded_frame = None;
    let read = |d: &hdf5::Dataset, what: &str, r: std::ops::Range<usize>| {
        d.read_slice_1d::<i64, _>(r).map(|a| a.to_vec()).map_err(|e| h5err(data_path, what, e))
    };
    for w in 0..windows {
        let (ms0, ms1) = (w * window_ms, (w + 1) * window_ms);
        let (i0, i1) = (ms_idx[ms0] as usize, ms_idx[ms1] as usize);
        let x = read(&x_ds, "x", i0..i1)?;
        let y = read(&y_ds, "y", i0..i1)?;
        let t = read(&t_ds, "t", i0..i1)?;
        let p = read(&p_ds, "p", i0..i1)?;
        counts.fill(0);
        let t0_us = (ms0 * 1000) as u64;
        let mut stack = EventStack::new(spec, t0_us, &mut counts)
            .map_err(|e| LearnError::Data { path: data_path.to_path_buf(), why: format!("event stack: {e:?}") })?;
        for k in 0..x.len() {
            let idx = y[k] as usize * theirs.width + x[k] as usize;
            if let (Some(Some((u, v))), Ok(t_us)) = (remap.event_px.get(idx), u64::try_from(t[k])) {
                stack.push(*u, *v, t_us, p[k] > 0);
            }
        }
        // The depth frame nearest to the window's end.
        let end_us = (ms1 * 1000) as i64;
        let frame = match depth_ts.binary_search(&end_us) {
            Ok(i) => i,
            Err(0) => 0,
            Err(i) if i >= depth_ts.len() => depth_ts.len() - 1,
            Err(i) => {
                if end_us - depth_ts[i - 1] <= depth_ts[i] - end_us {
                    i - 1
                } else {
                    i
                }
            }
        };
        if loaded_frame != Some(frame) {
            let z: Vec<f32> = depth
                .read_slice_2d::<f32, _>((frame, .., ..))
                .map_err(|e| h5err(&depth_file_path, "depth frame", e))?
                .iter()
                .copied()
                .collect();
            remap.depth(&z, &mut ours);
            let range = camera.band_range_m as f32;
            three_band_distance_map(&camera.camera(), &ours, camera.band_bin_deg, range, &mut band)
                .map_err(|e| LearnError::Data { path: depth_file_path.clone(), why: e.to_string() })?;
            loaded_frame = Some(frame);
        }
        out.events.extend_from_slice(&counts);
        out.band_map.extend_from_slice(&band);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_a_recording_in_m3ed_layout_written_by_h5py() {
        let dir = std::env::temp_dir().join(format!("evpilot-m3ed-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let n = evpilot_tests::python_peer("m3ed_h5py.py", &[dir.display().to_string()], "");
        assert_eq!(n, ["185"], "150 centre + 35 corner events");
        // Our camera: 48×36 with a 60° field of view, so M3ED's corner (0, 0) falls outside it.
        let camera = EventCameraConfig {
            width_px: 48,
            height_px: 36,
            hfov_deg: 60.0,
            downsample: 3,
            bins: 2,
            ..Default::default()
        };
        let seqs = load(&[dir.join("tiny_data.h5")], &camera, 0.02, 100).unwrap();
        assert_eq!(seqs.rows(), 5, "100 ms in 20 ms windows");
        assert_eq!(seqs.episodes, vec![0..5], "one episode per file");
        assert_eq!(seqs.hwc, [12, 16, 4]);
        let spec = camera.spec(0.02);
        // M3ED pixel (32, 24) → ours: u = (32 − 31.5)/32 · f + 23.5, f = 24 / tan 30° ≈ 41.57 → 24; v = 18.
        let (cx, cy) = (24 / 3, 18 / 3);
        for w in 0..5 {
            let stack = &seqs.events[w * seqs.stack_len()..(w + 1) * seqs.stack_len()];
            let n = 10 * (w as u32 + 1);
            let at = |positive: bool| -> u32 {
                (0..2).map(|b| u32::from(stack[spec.index(cx * 3, cy * 3, spec.channel(positive, b)).unwrap()])).sum()
            };
            assert_eq!((at(true), at(false)), (n.div_ceil(2), n / 2), "window {w}: ON/OFF at the centre");
            let total: u32 = stack.iter().map(|&c| u32::from(c)).sum();
            assert_eq!(total, n, "window {w}: the corner events are outside our view");
        }
        // Three-band maps (5 bins of 11.25° per band): window 1 ends at 40 ms, nearest depth frame
        // 50 ms (z = 3 m); window 0 ends at 20 ms → frame 0 (2 m); window 3 at 80 ms → frame 2 (4 m).
        let bins = 5;
        for (w, z) in [(0, 2.0f32), (1, 3.0), (3, 4.0)] {
            let middle = &seqs.band_map[w * 15 + bins..w * 15 + 2 * bins];
            assert!((z..z * 1.01).contains(&middle[2]), "window {w}: centre bin {} for z = {z}", middle[2]);
            // Columns x < 20 (1 m) lie left of −19.8°, inside bin 0 (−28.1° … −16.9°).
            assert!((1.0..1.25).contains(&middle[0]), "window {w}: left bin {}", middle[0]);
        }
        std::fs::remove_file(dir.join("tiny_depth_gt.h5")).unwrap();
        let err = load(&[dir.join("tiny_data.h5")], &camera, 0.02, 100).unwrap_err().to_string();
        assert!(err.contains("tiny_depth_gt.h5"), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
