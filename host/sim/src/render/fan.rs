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
use super::integral_f32_to_i32;
use super::scene::{Hit, Scene, circle_hit};
use crate::forest::Tree;

/// Bins over the full circle of horizontal directions (a pixel of the default camera spans 2–3).
pub const BINS: usize = 8192;
/// Trees listed per bin; a bin that needs more falls back to the grid traversal.
const CAP: usize = 6;
/// Bins per unit of pseudo-angle (the circle is 4 units).
const BINS_PER_UNIT: f64 = BINS as f64 / 4.0;

/// A monotonic stand-in for the angle of `(x, y)` around the origin, in [0, 4) (quarter turns),
/// without trigonometry: continuous around the circle except at the wrap from 4 back to 0.
#[inline(always)]
pub fn pseudo_angle<F: Float>(x: F, y: F) -> F {
    let s = x.abs() + y.abs();
    if s == F::ZERO {
        return F::ZERO;
    }
    let p = y / s; // in [-1, 1]
    if x >= F::ZERO { if p >= F::ZERO { p } else { F::FOUR + p } } else { F::TWO - p }
}

/// The float types [`pseudo_angle`] runs in.
pub trait Float:
    Copy + PartialOrd + core::ops::Add<Output = Self> + core::ops::Sub<Output = Self> + core::ops::Div<Output = Self>
{
    /// 0.
    const ZERO: Self;
    /// 2.
    const TWO: Self;
    /// 4.
    const FOUR: Self;
    /// `|self|`.
    fn abs(self) -> Self;
}

macro_rules! float {
    ($t:ty) => {
        impl Float for $t {
            const ZERO: Self = 0.0;
            const TWO: Self = 2.0;
            const FOUR: Self = 4.0;
            #[inline(always)]
            fn abs(self) -> Self {
                <$t>::abs(self)
            }
        }
    };
}
float!(f32);
float!(f64);

/// Bin of the horizontal direction `(x, y)`, from the pseudo-angle in f32 (4× cheaper in lanes; its
/// error, under 1e-3 bin, is well inside the bins of margin the fan leaves around each tree).
#[inline(always)]
fn bin_of(x: f64, y: f64) -> usize {
    let bin = integral_f32_to_i32((pseudo_angle(x as f32, y as f32) * BINS_PER_UNIT as f32).floor());
    (bin.max(0) as usize).min(BINS - 1)
}

/// The trees each horizontal direction from one optical centre may hit first. Every per-bin array
/// has one slot more than [`BINS`]: bin [`VERTICAL`], of rays with no horizontal extent, always empty.
#[derive(Clone, Debug)]
pub struct AzimuthFan {
    /// Trees listed per bin; `CAP + 1` marks a bin that overflowed.
    counts: Vec<u8>,
    /// The nearest listed tree per bin, [`NO_TREE`] for an empty bin: what a ray of a bin that
    /// lists one tree is tested against in lanes.
    first: Vec<u32>,
    /// `CAP` tree indices per bin.
    entries: Vec<u32>,
    /// Per bin, the horizontal distance beyond which every tree is hidden, m.
    hidden_beyond_m: Vec<f64>,
}

impl AzimuthFan {
    /// Indexes the trees of `scene` that the optical centre `o` (world, m) can see within the scene's
    /// range; trees that contain `o` are never hit (as in [`circle_hit`]) and left out.
    pub fn new(scene: &Scene, o: [f64; 3]) -> Self {
        let mut fan = Self {
            counts: vec![0; BINS + 1],
            first: vec![NO_TREE; BINS + 1],
            entries: vec![0; BINS * CAP],
            hidden_beyond_m: vec![f64::INFINITY; BINS],
        };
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
            if n == 0 {
                self.first[bin] = k;
            }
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

    /// Whether the bin of the unit ray `d` listed too many trees and falls back to the grid traversal.
    #[cfg(test)]
    pub(crate) fn overflows_at(&self, d: [f64; 3]) -> bool {
        usize::from(self.counts[ray_bin(d) as usize]) > CAP
    }

    /// First hit of the unit ray `o + t·d` (the `o` the fan was built for), exactly as
    /// [`Scene::cast`] finds it: the single-ray form of what [`AzimuthFan::nearest_row`] and the
    /// texel pass do, with which the tests check the index against the grid, ray by ray.
    #[cfg(test)]
    pub(crate) fn cast(&self, scene: &Scene, o: [f64; 3], d: [f64; 3]) -> Hit {
        let (t_ground, t_max) = scene.ray_limits(o, d);
        let bin = ray_bin(d) as usize;
        if bin != VERTICAL {
            let n = usize::from(self.counts[bin]);
            let tree = if n > CAP {
                scene.trees_along(o, d, t_max)
            } else {
                let trees = scene.trees();
                self.nearest_of(trees, &self.entries[bin * CAP..bin * CAP + n], o, d)
                    .and_then(|k| circle_hit(o, d, &trees[k as usize]).map(|t| (t, k)))
                    .filter(|&(t, _)| t < t_max)
                    .map(|(t, index)| Hit::Tree { t, index })
            };
            if let Some(hit) = tree {
                return hit;
            }
        }
        scene.beyond_trees(t_ground)
    }

    /// For every ray of `rays`, the tree it may meet first, into `row`: in lanes (AVX2 when the CPU
    /// has it) the bins and distance limits, and each bin's nearest tree; then, one by one, the
    /// nearest of several for the rays whose bins list more. Whether the ray meets that tree within
    /// range and below the tops, [`crate::render::texture::TexelRow::fill`] tests with the texels.
    pub fn nearest_row(&self, scene: &Scene, o: [f64; 3], rays: &RayRow, row: &mut RowCast) {
        row.prepare(self, scene, o, rays);
        let trees = scene.trees();
        for i in 0..rays.len.min(row.bin.len()) {
            let bin = row.bin[i] as usize;
            let n = usize::from(self.counts[bin]);
            if n < 2 {
                continue;
            }
            let d = [rays.x[i], rays.y[i], rays.z[i]];
            let nearest = if n > CAP {
                match scene.trees_along(o, d, row.t_max[i]) {
                    Some(Hit::Tree { index, .. }) => Some(index),
                    _ => None,
                }
            } else {
                self.nearest_of(trees, &self.entries[bin * CAP..bin * CAP + n], o, d)
            };
            let (k, t) = match nearest {
                Some(k) => (k, trees[k as usize]),
                None => (NO_TREE, NOWHERE),
            };
            (row.tree[i], row.tree_x_m[i], row.tree_y_m[i], row.tree_radius_m[i]) = (k, t.x_m, t.y_m, t.radius_m);
        }
    }

    /// The tree of `candidates` that the ray meets first, if any.
    #[inline(always)]
    fn nearest_of(&self, trees: &[Tree], candidates: &[u32], o: [f64; 3], d: [f64; 3]) -> Option<u32> {
        let mut best: Option<(f64, u32)> = None;
        for &k in candidates {
            if let Some(t) = circle_hit(o, d, &trees[k as usize])
                && best.is_none_or(|(b, _)| t < b)
            {
                best = Some((t, k));
            }
        }
        best.map(|(_, k)| k)
    }
}

/// The bin of a ray with no horizontal extent, which meets no tree.
const VERTICAL: usize = BINS;

/// The bin of the unit ray `d`, or [`VERTICAL`].
#[inline(always)]
fn ray_bin(d: [f64; 3]) -> u32 {
    (if d[0] * d[0] + d[1] * d[1] > 1e-24 { bin_of(d[0], d[1]) } else { VERTICAL }) as u32
}

/// The tree index of a ray that meets none.
pub const NO_TREE: u32 = u32::MAX;
/// The stand-in circle of a ray that meets no tree (its terms are computed in lanes, then ignored).
const NOWHERE: Tree = Tree { x_m: 0.0, y_m: 0.0, radius_m: 0.0 };

/// One row of rays against the fan ([`AzimuthFan::nearest_row`]): each ray's bin, distance limits
/// and the tree it meets first.
#[derive(Clone, Debug, Default)]
pub struct RowCast {
    bin: Vec<u32>,
    /// Distance to the ground along each ray (infinite if it never gets there), m.
    pub(crate) t_ground: Vec<f64>,
    /// Distance within which a tree hit counts along each ray, m.
    pub(crate) t_max: Vec<f64>,
    /// The tree each ray meets first, or [`NO_TREE`]; for a ray whose bin lists one tree, that
    /// tree, which the ray may miss ([`super::scene::CircleTerms::hits`] tells).
    pub(crate) tree: Vec<u32>,
    /// That tree's centre x (world), m.
    pub(crate) tree_x_m: Vec<f64>,
    /// That tree's centre y (world), m.
    pub(crate) tree_y_m: Vec<f64>,
    /// That tree's radius, m.
    pub(crate) tree_radius_m: Vec<f64>,
}

impl RowCast {
    /// Room for runs of up to `width` rays.
    pub fn new(width: usize) -> Self {
        Self {
            bin: vec![0; width],
            t_ground: vec![0.0; width],
            t_max: vec![0.0; width],
            tree: vec![NO_TREE; width],
            tree_x_m: vec![0.0; width],
            tree_y_m: vec![0.0; width],
            tree_radius_m: vec![0.0; width],
        }
    }

    fn prepare(&mut self, fan: &AzimuthFan, scene: &Scene, o: [f64; 3], rays: &RayRow) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.prepare_avx2(fan, scene, o, rays) };
            return;
        }
        self.prepare_generic(fan, scene, o, rays);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn prepare_avx2(&mut self, fan: &AzimuthFan, scene: &Scene, o: [f64; 3], rays: &RayRow) {
        self.prepare_generic(fan, scene, o, rays);
    }

    /// Each ray's bin and limits in lanes, and its bin's nearest tree.
    #[inline(always)]
    fn prepare_generic(&mut self, fan: &AzimuthFan, scene: &Scene, o: [f64; 3], rays: &RayRow) {
        let n = rays.len.min(self.bin.len()).min(rays.x.len());
        // Every slice cut to its length, so the loop has no bounds checks and runs in lanes.
        let (xs, ys, zs) = (&rays.x[..n], &rays.y[..n], &rays.z[..n]);
        let (bins, t_ground, t_max) = (&mut self.bin[..n], &mut self.t_ground[..n], &mut self.t_max[..n]);
        let (tree, tree_x, tree_y, tree_r) =
            (&mut self.tree[..n], &mut self.tree_x_m[..n], &mut self.tree_y_m[..n], &mut self.tree_radius_m[..n]);
        let (first, trees) = (&fan.first[..=BINS], scene.trees());
        for i in 0..n {
            let d = [xs[i], ys[i], zs[i]];
            bins[i] = ray_bin(d);
            (t_ground[i], t_max[i]) = scene.ray_limits(o, d);
        }
        // The bins' nearest trees, copied out one by one (lanes would need gathers); whether the
        // ray meets its tree is tested in lanes with the texels.
        for i in 0..n {
            let k = first[(bins[i] as usize).min(BINS)];
            let t = trees.get(k as usize).copied().unwrap_or(NOWHERE);
            (tree[i], tree_x[i], tree_y[i], tree_r[i]) = (k, t.x_m, t.y_m, t.radius_m);
        }
    }
}
