//! Per-frame azimuth index of the trees seen from one optical centre.
//!
//! Trees are vertical cylinders spanning the whole height, so which tree a ray meets first depends
//! only on the ray's horizontal direction. Once per frame the full circle of directions around the
//! optical centre is cut into [`BINS`] bins of [`pseudo_angle`], and every tree in range is listed in
//! the bins its silhouette overlaps, nearest first. A tree that covers a whole bin hides every tree
//! behind its silhouette there, so those are left out. A pixel then tests only its bin's few trees
//! with the exact [`circle_hit`], instead of walking the grid: the same hits as [`Scene::cast`],
//! for a fraction of the work.

use super::camera::RayRow;
use super::scene::{Hit, Scene, circle_hit};

/// Bins over the full circle of horizontal directions (a pixel of the default camera spans 2–3).
pub const BINS: usize = 4096;
/// Trees listed per bin; a bin that needs more falls back to the grid traversal.
const CAP: usize = 6;
/// Bins per unit of pseudo-angle (the circle is 4 units).
const BINS_PER_UNIT: f64 = BINS as f64 / 4.0;

/// A monotonic stand-in for the angle of `(x, y)` around the origin, in [0, 4) (quarter turns),
/// without trigonometry: continuous around the circle except at the wrap from 4 back to 0.
#[inline(always)]
pub fn pseudo_angle(x: f64, y: f64) -> f64 {
    let s = x.abs() + y.abs();
    if s == 0.0 {
        return 0.0;
    }
    let p = y / s; // in [-1, 1]
    if x >= 0.0 { if p >= 0.0 { p } else { 4.0 + p } } else { 2.0 - p }
}

/// Bin of the horizontal direction `(x, y)`.
#[inline(always)]
fn bin_of(x: f64, y: f64) -> usize {
    ((pseudo_angle(x, y) * BINS_PER_UNIT) as usize).min(BINS - 1)
}

/// The trees each horizontal direction from one optical centre may hit first.
#[derive(Clone, Debug)]
pub struct AzimuthFan {
    /// Trees listed per bin; `CAP + 1` marks a bin that overflowed.
    counts: Vec<u8>,
    /// `CAP` tree indices per bin.
    entries: Vec<u32>,
    /// Per bin, the horizontal distance beyond which every tree is hidden, m.
    hidden_beyond_m: Vec<f64>,
}

impl AzimuthFan {
    /// Indexes the trees of `scene` that the optical centre `o` (world, m) can see within the scene's
    /// range; trees that contain `o` are never hit (as in [`circle_hit`]) and left out.
    pub fn new(scene: &Scene, o: [f64; 3]) -> Self {
        let mut fan =
            Self { counts: vec![0; BINS], entries: vec![0; BINS * CAP], hidden_beyond_m: vec![f64::INFINITY; BINS] };
        let mut near: Vec<(f64, u32)> = scene
            .trees()
            .iter()
            .enumerate()
            .filter_map(|(k, t)| {
                let (cx, cy) = (t.x_m - o[0], t.y_m - o[1]);
                let c = cx * cx + cy * cy - t.radius_m * t.radius_m;
                let near_m = (cx * cx + cy * cy).sqrt() - t.radius_m;
                (c > 0.0 && near_m <= scene.max_range_m).then_some((near_m, k as u32))
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for &(near_m, k) in &near {
            fan.insert(scene, o, near_m, k);
        }
        fan
    }

    /// Lists tree `k` (nearest horizontal distance `near_m`) in the bins of its silhouette.
    fn insert(&mut self, scene: &Scene, o: [f64; 3], near_m: f64, k: u32) {
        let t = &scene.trees()[k as usize];
        let (cx, cy) = (t.x_m - o[0], t.y_m - o[1]);
        let d2 = cx * cx + cy * cy;
        let tangent_m = (d2 - t.radius_m * t.radius_m).sqrt();
        // The tangent directions: the centre direction turned by ±asin(r / d), unnormalised.
        let (ca, sa) = (tangent_m, t.radius_m);
        let lo = pseudo_angle(cx * ca + cy * sa, cy * ca - cx * sa) * BINS_PER_UNIT;
        let hi = pseudo_angle(cx * ca - cy * sa, cy * ca + cx * sa) * BINS_PER_UNIT;
        let hi = if hi < lo { hi + BINS as f64 } else { hi };
        // One bin of margin each side against rounding; bins two inside the ends are fully covered.
        let (first, last) = (lo as i64 - 1, hi as i64 + 1);
        let hides_beyond_m = tangent_m * (1.0 + 1e-9) + 1e-9;
        for b in first..=last {
            let bin = b.rem_euclid(BINS as i64) as usize;
            if near_m > self.hidden_beyond_m[bin] {
                continue;
            }
            let n = usize::from(self.counts[bin]);
            if n < CAP {
                self.entries[bin * CAP + n] = k;
                self.counts[bin] += 1;
            } else {
                self.counts[bin] = (CAP + 1) as u8;
            }
            if b > first + 1 && b < last - 1 {
                self.hidden_beyond_m[bin] = self.hidden_beyond_m[bin].min(hides_beyond_m);
            }
        }
    }

    /// Bins whose trees did not fit and that fall back to the grid traversal.
    pub fn overflowing_bins(&self) -> usize {
        self.counts.iter().filter(|&&n| usize::from(n) > CAP).count()
    }

    /// First hit of the unit ray `o + t·d` (the `o` the fan was built for), exactly as
    /// [`Scene::cast`] finds it.
    #[inline]
    pub fn cast(&self, scene: &Scene, o: [f64; 3], d: [f64; 3]) -> Hit {
        let (t_ground, t_max) = scene.ray_limits(o, d);
        self.cast_in_bin(scene, o, d, ray_bin(d), t_ground, t_max)
    }

    /// [`AzimuthFan::cast`] of every ray of `rays` into `hits`: the bins and distance limits in lanes
    /// (AVX2 when the CPU has it), then each ray against its bin's trees.
    pub fn cast_row(&self, scene: &Scene, o: [f64; 3], rays: &RayRow, scratch: &mut RowCast, hits: &mut [Hit]) {
        scratch.prepare(scene, o, rays);
        for (i, hit) in hits.iter_mut().enumerate().take(scratch.bin.len()) {
            let d = [rays.x[i], rays.y[i], rays.z[i]];
            *hit = self.cast_in_bin(scene, o, d, scratch.bin[i], scratch.t_ground[i], scratch.t_max[i]);
        }
    }

    #[inline(always)]
    fn cast_in_bin(&self, scene: &Scene, o: [f64; 3], d: [f64; 3], bin: u32, t_ground: f64, t_max: f64) -> Hit {
        if bin != VERTICAL {
            let bin = bin as usize;
            let n = usize::from(self.counts[bin]);
            let tree = if n > CAP {
                scene.trees_along(o, d, t_max)
            } else {
                let mut best: Option<(f64, u32)> = None;
                for &k in &self.entries[bin * CAP..bin * CAP + n] {
                    if let Some(t) = circle_hit(o, d, &scene.trees()[k as usize])
                        && best.is_none_or(|(b, _)| t < b)
                    {
                        best = Some((t, k));
                    }
                }
                best.filter(|&(t, _)| t < t_max).map(|(t, index)| Hit::Tree { t, index })
            };
            if let Some(hit) = tree {
                return hit;
            }
        }
        scene.beyond_trees(t_ground)
    }
}

/// The bin of a ray with no horizontal extent, which meets no tree.
const VERTICAL: u32 = u32::MAX;

/// The bin of the unit ray `d`, or [`VERTICAL`].
#[inline(always)]
fn ray_bin(d: [f64; 3]) -> u32 {
    if d[0] * d[0] + d[1] * d[1] > 1e-24 { bin_of(d[0], d[1]) as u32 } else { VERTICAL }
}

/// Per-row scratch of [`AzimuthFan::cast_row`]: each ray's bin and distance limits.
#[derive(Clone, Debug, Default)]
pub struct RowCast {
    bin: Vec<u32>,
    t_ground: Vec<f64>,
    t_max: Vec<f64>,
}

impl RowCast {
    /// Room for rows of `width` rays.
    pub fn new(width: usize) -> Self {
        Self { bin: vec![0; width], t_ground: vec![0.0; width], t_max: vec![0.0; width] }
    }

    fn prepare(&mut self, scene: &Scene, o: [f64; 3], rays: &RayRow) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.prepare_avx2(scene, o, rays) };
            return;
        }
        self.prepare_generic(scene, o, rays);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn prepare_avx2(&mut self, scene: &Scene, o: [f64; 3], rays: &RayRow) {
        self.prepare_generic(scene, o, rays);
    }

    #[inline(always)]
    fn prepare_generic(&mut self, scene: &Scene, o: [f64; 3], rays: &RayRow) {
        let n = self.bin.len().min(self.t_ground.len()).min(self.t_max.len()).min(rays.x.len());
        let (xs, ys, zs) = (&rays.x[..n], &rays.y[..n], &rays.z[..n]);
        for i in 0..n {
            let d = [xs[i], ys[i], zs[i]];
            self.bin[i] = ray_bin(d);
            (self.t_ground[i], self.t_max[i]) = scene.ray_limits(o, d);
        }
    }
}
