//! The teacher's gravity-aligned angular distance map, computed exactly from circle geometry, and the
//! summary of the trees in its field of view used by the obstacle reward.
//!
//! # Convention
//!
//! Everything lives in the horizontal plane; only the yaw `heading_rad` of the body matters. Bearings
//! are measured counter-clockwise from world +x (`atan2(dy, dx)`). With `n = n_bins`, bin width
//! `w = bin_width_deg` (in radians) and half field of view `H = n·w/2`, bin `k` (0-based) covers the
//! closed interval of bearings relative to the heading
//!
//! ```text
//! [H − (k + 1)·w,  H − k·w]
//! ```
//!
//! so **bin 0 is the leftmost** (most counter-clockwise, the body's +y side) and bin `n − 1` the
//! rightmost; adjacent bins share their edge ray. With an even `n` the heading is the edge between
//! bins `n/2 − 1` and `n/2`.
//!
//! The value of a bin is the minimum, over all rays of its interval, of the distance from the sensor
//! point to the first tree surface along the ray, capped at `max_range_m` (the value when no surface
//! lies within range). If the sensor point lies strictly inside a tree, every bin reads 0.
//!
//! # Method
//!
//! For a tree at centre distance `d > r`, the hit distance along a ray at angle `δ` from the centre
//! direction, `d·cos δ − sqrt(r² − d²·sin² δ)`, grows with `|δ|` up to the tangent `|δ| = asin(r/d)`.
//! So the bin containing the centre direction reads `d − r`, and every other bin's minimum lies on its
//! edge nearest the centre: the exact ray–circle hit distance along that edge, if the edge ray hits.
//! [`DistanceSensor::scan`] visits only the grid cells under the bounding box of the field-of-view
//! sector, rejects trees out of range or outside the field of view with dot and cross products in the
//! heading frame (no trigonometry, one data-dependent branch per tree), then, per remaining tree,
//! locates the centre bin from the centre bearing (whose `atan2` the obstacle summary needs anyway)
//! and walks outwards over the bin edges until an edge ray misses. Edges are precomputed unit
//! vectors, so angles never need wrapping. The bearings and proximity terms of a batch of candidates
//! come first, from the branch-free [`crate::fast_math`] functions in a loop that vectorises; the whole
//! scan is compiled for AVX2 where the CPU has it.

use thiserror::Error;

use crate::config::SensorConfig;
use crate::fast_math;
use crate::forest::{Forest, Tree};
use crate::nearby::BoxXy;

/// Largest supported `n_bins` (as allowed by config validation); the edge table lives inline.
pub const MAX_BINS: usize = 64;

/// Candidate trees buffered on the stack by [`DistanceSensor::scan`] before the exact pass.
const BATCH: usize = 16;

/// A tree kept by the cheap filter: its centre in the heading frame and its radius.
#[derive(Clone, Copy, Default)]
struct Candidate {
    c: [f64; 2],
    radius_m: f64,
}

/// Why a distance map could not be written.
#[derive(Debug, Error, Clone, Copy, PartialEq, Eq)]
pub enum DistanceMapError {
    /// The output buffer length differs from `n_bins`.
    #[error("distance-map buffer holds {got} bins, the sensor config has n_bins = {expected}")]
    BufferLength {
        /// `n_bins` of the sensor config.
        expected: usize,
        /// Length of the buffer passed.
        got: usize,
    },
    /// `n_bins` is 0 or larger than [`MAX_BINS`].
    #[error("sensor n_bins = {0} is outside 1..={max}", max = MAX_BINS)]
    BinCount(usize),
}

/// Summary of the trees in the field of view and range, for the obstacle reward
/// `r_obs_dist = −(1/N) Σ exp(−d_i − Δβ_i²)`.
///
/// A tree counts when its surface distance `d_i` is below `max_range_m` and its angular extent
/// overlaps the field of view (the union of the bins); `Δβ_i` is the bearing of its centre relative
/// to the heading, in [−π, π]. A tree containing the sensor point counts with `d_i = 0`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FovObstacles {
    /// Number `N` of trees counted.
    pub count: u32,
    /// `Σ exp(−d_i − Δβ_i²)` over the trees counted (d in m, Δβ in rad).
    pub proximity_sum: f64,
}

impl FovObstacles {
    /// Counts a tree whose term `exp(−d_i − Δβ_i²)` is `proximity`.
    fn add(&mut self, proximity: f64) {
        self.count += 1;
        self.proximity_sum += proximity;
    }
}

/// The sensor geometry derived once from a [`SensorConfig`]: bin edge directions in the heading
/// frame. Build it once per config and call [`DistanceSensor::scan`] in hot loops.
#[derive(Clone, Debug)]
pub struct DistanceSensor {
    /// `edges[k]`: unit vector at relative bearing `H − k·w`, `k = 0..=n`, mirror-symmetric about the heading.
    edges: [[f64; 2]; MAX_BINS + 1],
    n_bins: usize,
    half_fov_rad: f64,
    bins_per_rad: f64,
    max_range_m: f64,
    /// Whether the field of view spans at most π (then a convex cone).
    fov_convex: bool,
}

impl DistanceSensor {
    /// Precomputes the bin edges of `cfg`; fails when `n_bins` is outside `1..=MAX_BINS`.
    #[inline]
    pub fn new(cfg: &SensorConfig) -> Result<DistanceSensor, DistanceMapError> {
        let n = cfg.n_bins;
        if !(1..=MAX_BINS).contains(&n) {
            return Err(DistanceMapError::BinCount(n));
        }
        let w_rad = cfg.bin_width_deg.to_radians();
        let half_fov_rad = 0.5 * n as f64 * w_rad;
        let mut sensor = DistanceSensor {
            edges: [[0.0; 2]; MAX_BINS + 1],
            n_bins: n,
            half_fov_rad,
            bins_per_rad: 1.0 / w_rad,
            max_range_m: cfg.max_range_m,
            fov_convex: 2.0 * half_fov_rad <= std::f64::consts::PI,
        };
        // Start at the edge nearest the heading (bearing 0 or w/2), rotate outwards by w, mirror.
        let edges = &mut sensor.edges;
        let mid = n / 2;
        let (sin0, cos0) = (0.5 * (n % 2) as f64 * w_rad).sin_cos();
        let (sin_w, cos_w) = w_rad.sin_cos();
        edges[mid] = [cos0, sin0];
        for k in (0..mid).rev() {
            let [x, y] = edges[k + 1];
            edges[k] = [x * cos_w - y * sin_w, x * sin_w + y * cos_w];
        }
        for k in mid + 1..=n {
            let [x, y] = edges[n - k];
            edges[k] = [x, -y];
        }
        Ok(sensor)
    }

    /// Writes the exact distance map seen from `(x_m, y_m)` with yaw `heading_rad` into `out_bins_m`
    /// (bin 0 leftmost, see the module docs) and returns the field-of-view obstacle summary.
    pub fn scan(
        &self,
        forest: &Forest,
        x_m: f64,
        y_m: f64,
        heading_rad: f64,
        out_bins_m: &mut [f64],
    ) -> Result<FovObstacles, DistanceMapError> {
        let (sin_h, cos_h) = heading_rad.sin_cos();
        self.scan_towards(forest, x_m, y_m, [cos_h, sin_h], out_bins_m)
    }

    /// [`DistanceSensor::scan`] with the heading given as the unit vector `heading_xy` = (cos, sin) of
    /// the yaw, as the simulator has it from the attitude without trigonometry. Visits only the grid
    /// cells near the field of view; allocates nothing.
    pub fn scan_towards(
        &self,
        forest: &Forest,
        x_m: f64,
        y_m: f64,
        heading_xy: [f64; 2],
        out_bins_m: &mut [f64],
    ) -> Result<FovObstacles, DistanceMapError> {
        let sector_m = self.max_range_m + forest.max_tree_radius_m();
        let (min_xy_m, max_xy_m) = self.fov_box(x_m, y_m, heading_xy[0], heading_xy[1], sector_m);
        self.scan_rows(forest.tree_rows_in_box(min_xy_m, max_xy_m), x_m, y_m, heading_xy, out_bins_m)
    }

    /// [`DistanceSensor::scan_towards`] over the given trees instead of a forest's grid: the same
    /// result, bit for bit, when `trees` holds every tree of the forest whose centre lies in
    /// [`DistanceSensor::tree_centre_box`], in the grid's storage order (as a
    /// [`crate::nearby::NearbyTrees`] keeps them); the other trees are filtered out exactly.
    pub fn scan_trees_towards(
        &self,
        trees: &[Tree],
        x_m: f64,
        y_m: f64,
        heading_xy: [f64; 2],
        out_bins_m: &mut [f64],
    ) -> Result<FovObstacles, DistanceMapError> {
        self.scan_rows(std::iter::once(trees), x_m, y_m, heading_xy, out_bins_m)
    }

    /// A box (world, m) holding the centre of every tree of radius at most `max_tree_radius_m` that a
    /// scan from `(x_m, y_m)` towards `heading_xy` can see or count: the box of the field-of-view
    /// sector of radius `max_range_m` + that radius, grown by it.
    pub fn tree_centre_box(&self, x_m: f64, y_m: f64, heading_xy: [f64; 2], max_tree_radius_m: f64) -> BoxXy {
        let sector_m = self.max_range_m + max_tree_radius_m;
        let (min_m, max_m) = self.fov_box(x_m, y_m, heading_xy[0], heading_xy[1], sector_m);
        BoxXy { min_m, max_m }.grown(max_tree_radius_m)
    }

    /// Runs the scan over `rows` of candidate trees, compiled for AVX2 where the CPU has it.
    #[inline(always)]
    fn scan_rows<'t>(
        &self,
        rows: impl Iterator<Item = &'t [Tree]>,
        x_m: f64,
        y_m: f64,
        heading_xy: [f64; 2],
        out_bins_m: &mut [f64],
    ) -> Result<FovObstacles, DistanceMapError> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { self.scan_rows_avx2(rows, x_m, y_m, heading_xy, out_bins_m) };
        }
        self.scan_rows_lanes(rows, x_m, y_m, heading_xy, out_bins_m)
    }

    /// [`DistanceSensor::scan_rows_lanes`] compiled for AVX2 (the same IEEE operations: no FMA).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn scan_rows_avx2<'t>(
        &self,
        rows: impl Iterator<Item = &'t [Tree]>,
        x_m: f64,
        y_m: f64,
        heading_xy: [f64; 2],
        out_bins_m: &mut [f64],
    ) -> Result<FovObstacles, DistanceMapError> {
        self.scan_rows_lanes(rows, x_m, y_m, heading_xy, out_bins_m)
    }

    /// The body of [`DistanceSensor::scan_rows`], inlined into each instruction-set variant.
    #[inline(always)]
    fn scan_rows_lanes<'t>(
        &self,
        rows: impl Iterator<Item = &'t [Tree]>,
        x_m: f64,
        y_m: f64,
        heading_xy: [f64; 2],
        out_bins_m: &mut [f64],
    ) -> Result<FovObstacles, DistanceMapError> {
        let n = self.n_bins;
        if out_bins_m.len() != n {
            return Err(DistanceMapError::BufferLength { expected: n, got: out_bins_m.len() });
        }
        let [cos_h, sin_h] = heading_xy;
        let max_range_m = self.max_range_m;
        let (left, right) = (self.edges[0], self.edges[n]);
        out_bins_m.fill(max_range_m);
        let mut obstacles = FovObstacles::default();
        // Pass 1 keeps the trees in range and overlapping the field of view, in batches on the stack,
        // without data-dependent branches (`&`, `|` do not short-circuit); pass 2 lowers the bins.
        let mut batch = [Candidate::default(); BATCH];
        let mut len = 0;
        for row in rows {
            for tree in row {
                // Tree centre in the heading frame: c[0] forward, c[1] to the left.
                let (dx_m, dy_m) = (tree.x_m - x_m, tree.y_m - y_m);
                let c = [dx_m * cos_h + dy_m * sin_h, dy_m * cos_h - dx_m * sin_h];
                let d_sq_m2 = c[0] * c[0] + c[1] * c[1];
                let r_sq_m2 = tree.radius_m * tree.radius_m;
                let reach_m = max_range_m + tree.radius_m;
                let (cross_left, cross_right) = (cross(left, c), cross(right, c));
                let keep = (d_sq_m2 < reach_m * reach_m)
                    & ((d_sq_m2 < r_sq_m2)
                        | in_cone(cross_right, cross_left, self.fov_convex)
                        | touches(left, c, cross_left, r_sq_m2)
                        | touches(right, c, cross_right, r_sq_m2));
                batch[len] = Candidate { c, radius_m: tree.radius_m };
                len += usize::from(keep);
                if len == BATCH {
                    self.lower_bins(&batch, out_bins_m, &mut obstacles);
                    len = 0;
                }
            }
        }
        self.lower_bins(&batch[..len], out_bins_m, &mut obstacles);
        Ok(obstacles)
    }

    /// Axis-aligned bounding box (world, m) of the field-of-view sector of radius `range_m` at
    /// `(x_m, y_m)`: its apex, the two edge endpoints and the axis-extreme points inside the sector.
    fn fov_box(&self, x_m: f64, y_m: f64, cos_h: f64, sin_h: f64, range_m: f64) -> ([f64; 2], [f64; 2]) {
        let world = |e: [f64; 2]| [e[0] * cos_h - e[1] * sin_h, e[0] * sin_h + e[1] * cos_h];
        let (l, r) = (world(self.edges[0]), world(self.edges[self.n_bins]));
        // Whether the world axis directions +x, −x, +y, −y lie in the field of view.
        let axis_in = |cross_r: f64, cross_l: f64| in_cone(cross_r, cross_l, self.fov_convex);
        let extreme = |inside: bool, edge_max: f64| if inside { range_m } else { edge_max.max(0.0) };
        let max_x_m = extreme(axis_in(-r[1], -l[1]), range_m * l[0].max(r[0]));
        let min_x_m = -extreme(axis_in(r[1], l[1]), -range_m * l[0].min(r[0]));
        let max_y_m = extreme(axis_in(r[0], l[0]), range_m * l[1].max(r[1]));
        let min_y_m = -extreme(axis_in(-r[0], -l[0]), -range_m * l[1].min(r[1]));
        ([x_m + min_x_m, y_m + min_y_m], [x_m + max_x_m, y_m + max_y_m])
    }

    /// Lowers the bins to each candidate tree's exact minimum over them and adds it to `obstacles`.
    #[inline(always)]
    fn lower_bins(&self, candidates: &[Candidate], out_bins_m: &mut [f64], obstacles: &mut FovObstacles) {
        let n = self.n_bins;
        // The batch's bearings and proximity terms first, in a branch-free loop that vectorises.
        let mut bearing_rad = [0.0; BATCH];
        let mut surface_m = [0.0; BATCH];
        let mut proximity = [0.0; BATCH];
        for (i, &Candidate { c, radius_m }) in candidates.iter().enumerate() {
            let d_sq_m2 = c[0] * c[0] + c[1] * c[1];
            let s = if d_sq_m2 < radius_m * radius_m { 0.0 } else { d_sq_m2.sqrt() - radius_m };
            let b = fast_math::atan2(c[1], c[0]);
            (bearing_rad[i], surface_m[i]) = (b, s);
            proximity[i] = fast_math::exp(-s - b * b);
        }
        for (i, &Candidate { c, radius_m }) in candidates.iter().enumerate() {
            let d_sq_m2 = c[0] * c[0] + c[1] * c[1];
            let r_sq_m2 = radius_m * radius_m;
            let bearing_rad = bearing_rad[i];
            obstacles.add(proximity[i]);
            if d_sq_m2 < r_sq_m2 {
                out_bins_m.fill(0.0);
                continue;
            }
            let surface_m = surface_m[i];
            let centre_in_fov = in_cone(cross(self.edges[n], c), cross(self.edges[0], c), self.fov_convex);
            if centre_in_fov {
                let k = (((self.half_fov_rad - bearing_rad) * self.bins_per_rad).max(0.0) as usize).min(n - 1);
                out_bins_m[k] = out_bins_m[k].min(surface_m);
                self.walk_left(k, c, r_sq_m2, out_bins_m);
                self.walk_right(k + 1, c, r_sq_m2, out_bins_m);
            }
            if !centre_in_fov || !self.fov_convex {
                // Enter from the field-of-view edges (for a wide field of view, also across its back).
                self.walk_right(0, c, r_sq_m2, out_bins_m);
                self.walk_left(n, c, r_sq_m2, out_bins_m);
            }
        }
    }

    /// Lowers bins `j − 1, j − 2, …` to the hit distances of edges `j, j − 1, …` until an edge misses.
    #[inline(always)]
    fn walk_left(&self, mut j: usize, c: [f64; 2], r_sq_m2: f64, out_bins_m: &mut [f64]) {
        while j > 0 {
            let Some(t_m) = edge_hit_m(self.edges[j], c, r_sq_m2) else { break };
            out_bins_m[j - 1] = out_bins_m[j - 1].min(t_m);
            j -= 1;
        }
    }

    /// Lowers bins `j, j + 1, …` to the hit distances of edges `j, j + 1, …` until an edge misses.
    #[inline(always)]
    fn walk_right(&self, mut j: usize, c: [f64; 2], r_sq_m2: f64, out_bins_m: &mut [f64]) {
        while j < self.n_bins {
            let Some(t_m) = edge_hit_m(self.edges[j], c, r_sq_m2) else { break };
            out_bins_m[j] = out_bins_m[j].min(t_m);
            j += 1;
        }
    }
}

/// [`DistanceSensor::scan`] with a sensor built from `cfg` on the spot (two `sin_cos` and a 1 KiB
/// edge table per call); hot loops should build the [`DistanceSensor`] once.
pub fn scan(
    forest: &Forest,
    cfg: &SensorConfig,
    x_m: f64,
    y_m: f64,
    heading_rad: f64,
    out_bins_m: &mut [f64],
) -> Result<FovObstacles, DistanceMapError> {
    DistanceSensor::new(cfg)?.scan(forest, x_m, y_m, heading_rad, out_bins_m)
}

/// Bearing of the centre of bin `k` relative to the heading, rad (positive to the left).
pub fn bin_center_offset_rad(cfg: &SensorConfig, k: usize) -> f64 {
    let w = cfg.bin_width_deg.to_radians();
    0.5 * cfg.n_bins as f64 * w - (k as f64 + 0.5) * w
}

/// Brute-force reference for [`scan`]'s distance map: in each bin, `rays_per_bin` (at least 2) rays
/// evenly spaced over its closed interval, edges included, each intersected exactly with every tree of
/// the forest. It overestimates a bin by at most the rise of the hit distance between adjacent rays.
pub fn scan_by_ray_sweep(
    forest: &Forest,
    cfg: &SensorConfig,
    x_m: f64,
    y_m: f64,
    heading_rad: f64,
    rays_per_bin: usize,
    out_bins_m: &mut [f64],
) -> Result<(), DistanceMapError> {
    if !(1..=MAX_BINS).contains(&cfg.n_bins) {
        return Err(DistanceMapError::BinCount(cfg.n_bins));
    }
    if out_bins_m.len() != cfg.n_bins {
        return Err(DistanceMapError::BufferLength { expected: cfg.n_bins, got: out_bins_m.len() });
    }
    let w_rad = cfg.bin_width_deg.to_radians();
    let half_fov_rad = 0.5 * cfg.n_bins as f64 * w_rad;
    let rays = rays_per_bin.max(2);
    for (k, bin_m) in out_bins_m.iter_mut().enumerate() {
        let left_rad = heading_rad + half_fov_rad - k as f64 * w_rad;
        let mut best_m = cfg.max_range_m;
        for j in 0..rays {
            let (sin_phi, cos_phi) = (left_rad - w_rad * j as f64 / (rays - 1) as f64).sin_cos();
            for tree in forest.trees() {
                let c = [tree.x_m - x_m, tree.y_m - y_m];
                let r_sq_m2 = tree.radius_m * tree.radius_m;
                let t_m = if c[0] * c[0] + c[1] * c[1] < r_sq_m2 {
                    0.0
                } else {
                    edge_hit_m([cos_phi, sin_phi], c, r_sq_m2).unwrap_or(f64::INFINITY)
                };
                best_m = best_m.min(t_m);
            }
        }
        *bin_m = best_m;
    }
    Ok(())
}

/// `a × b` (z component): positive when `b` is counter-clockwise of `a`.
#[inline(always)]
fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

/// Whether the unit ray `e` hits the circle at `c` with squared radius `r_sq`, given `cross_ec = e × c`.
#[inline(always)]
fn touches(e: [f64; 2], c: [f64; 2], cross_ec: f64, r_sq_m2: f64) -> bool {
    (e[0] * c[0] + e[1] * c[1] > 0.0) & (cross_ec * cross_ec <= r_sq_m2)
}

/// Hit distance along the unit ray `e` to the circle at `c` (not containing the origin) with squared
/// radius `r_sq`; `None` on a miss.
#[inline(always)]
fn edge_hit_m(e: [f64; 2], c: [f64; 2], r_sq_m2: f64) -> Option<f64> {
    let along_m = e[0] * c[0] + e[1] * c[1];
    let cross_m = cross(e, c);
    let gap_sq_m2 = r_sq_m2 - cross_m * cross_m;
    (along_m > 0.0 && gap_sq_m2 >= 0.0).then(|| along_m - gap_sq_m2.sqrt())
}

/// Whether a direction lies in the closed cone swept counter-clockwise from the right edge to the
/// left edge, given `cross_right = right × c` and `cross_left = left × c`.
#[inline(always)]
fn in_cone(cross_right: f64, cross_left: f64, convex: bool) -> bool {
    if convex { (cross_right >= 0.0) & (cross_left <= 0.0) } else { (cross_right >= 0.0) | (cross_left <= 0.0) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::WorldConfig;
    use crate::forest::Tree;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::PI;

    fn world(size_m: f64) -> WorldConfig {
        WorldConfig { size_m: [size_m, size_m], ..WorldConfig::default() }
    }

    fn one_tree(x_m: f64, y_m: f64, radius_m: f64) -> Forest {
        Forest::from_trees(&world(100.0), vec![Tree { x_m, y_m, radius_m }])
    }

    fn scan_vec(forest: &Forest, cfg: &SensorConfig, x: f64, y: f64, heading: f64) -> (Vec<f64>, FovObstacles) {
        let mut out = vec![f64::NAN; cfg.n_bins];
        let obstacles = scan(forest, cfg, x, y, heading, &mut out).unwrap();
        (out, obstacles)
    }

    /// Tree at distance `d` and relative bearing `bearing_deg` from a sensor at (50, 50) with heading `heading`.
    fn tree_at(heading: f64, d: f64, bearing_deg: f64, r: f64) -> Forest {
        let phi = heading + bearing_deg.to_radians();
        one_tree(50.0 + d * phi.cos(), 50.0 + d * phi.sin(), r)
    }

    #[test]
    fn tree_straight_ahead_reads_surface_distance_in_the_centre_bins() {
        let cfg = SensorConfig::default();
        for heading in [0.0, 1.0, PI, -PI + 1e-9, -2.5] {
            let (bins, obstacles) = scan_vec(&tree_at(heading, 5.0, 0.0, 0.5), &cfg, 50.0, 50.0, heading);
            // α = asin(0.1) ≈ 5.7° < 11.25°: only the two bins sharing the heading edge see the tree.
            for (k, b) in bins.iter().enumerate() {
                let expected = if k == 4 || k == 5 { 4.5 } else { 10.0 };
                assert!((b - expected).abs() < 1e-12, "heading {heading}, bin {k}: {b}");
            }
            assert_eq!(obstacles.count, 1);
            assert!((obstacles.proximity_sum - (-4.5_f64).exp()).abs() < 1e-12);
        }
    }

    #[test]
    fn bin_zero_is_the_leftmost() {
        let cfg = SensorConfig::default();
        // Bin 2 covers [22.5°, 33.75°] and bin 7 covers [−33.75°, −22.5°].
        let (left, _) = scan_vec(&tree_at(0.3, 4.0, 28.0, 0.2), &cfg, 50.0, 50.0, 0.3);
        let (right, _) = scan_vec(&tree_at(0.3, 4.0, -28.0, 0.2), &cfg, 50.0, 50.0, 0.3);
        for k in 0..10 {
            let expected = if k == 2 { 3.8 } else { 10.0 };
            assert!((left[k] - expected).abs() < 1e-12, "left tree, bin {k}: {}", left[k]);
            assert!((right[9 - k] - expected).abs() < 1e-12, "right tree, bin {}: {}", 9 - k, right[9 - k]);
        }
    }

    #[test]
    fn tree_straddling_an_edge_reads_the_edge_hit_distance() {
        let cfg = SensorConfig::default();
        // Centre at 20° (bin 2, [22.5, 33.75] is left of it; bin 3 = [11.25, 22.5] contains it).
        let (d, r, theta_deg) = (3.0, 0.4, 20.0);
        let (bins, _) = scan_vec(&tree_at(0.0, d, theta_deg, r), &cfg, 50.0, 50.0, 0.0);
        let delta = (22.5_f64 - theta_deg).to_radians();
        let edge_t = d * delta.cos() - (r * r - d * d * delta.sin().powi(2)).sqrt();
        let far_delta = (theta_deg - 11.25_f64).to_radians();
        assert!(far_delta > (r / d).asin(), "the right edge of bin 3 must miss for this case");
        for (k, b) in bins.iter().enumerate() {
            let expected = match k {
                2 => edge_t,
                3 => d - r,
                _ => 10.0,
            };
            assert!((b - expected).abs() < 1e-12, "bin {k}: {b} vs {expected}");
        }
    }

    #[test]
    fn trees_outside_the_fov_or_beyond_range_leave_max_range() {
        let cfg = SensorConfig::default();
        for (d, bearing, r) in
            [(3.0, 180.0, 0.5), (3.0, 70.0, 0.3), (3.0, -70.0, 0.3), (10.6, 0.0, 0.5), (10.5, 3.0, 0.5)]
        {
            let (bins, obstacles) = scan_vec(&tree_at(2.0, d, bearing, r), &cfg, 50.0, 50.0, 2.0);
            assert!(bins.iter().all(|&b| b == 10.0), "tree at {d} m, {bearing}°: {bins:?}");
            assert_eq!(obstacles, FovObstacles::default());
        }
        // Just inside range: visible.
        let (bins, obstacles) = scan_vec(&tree_at(2.0, 10.4, 0.0, 0.5), &cfg, 50.0, 50.0, 2.0);
        assert!((bins[4] - 9.9).abs() < 1e-9 && obstacles.count == 1);
    }

    #[test]
    fn tree_touching_an_edge_ray_beyond_range_counts_at_every_heading() {
        // Centre 10.4 m away, 0.45 m outside the left edge ray: surface 9.9 m away and the angular
        // extent crosses the edge, so it counts (the definition), though the edge ray meets it only
        // beyond the range (bins stay at 10 m) and its disc misses the field-of-view sector.
        let cfg = SensorConfig::default();
        let half_fov_deg = 0.5 * cfg.n_bins as f64 * cfg.bin_width_deg;
        let outside_deg = (0.45_f64 / 10.4).asin().to_degrees();
        let world = WorldConfig { grid_cell_m: 0.5, ..world(100.0) };
        for step in 0..360 {
            let heading = (step as f64).to_radians();
            let phi = heading + (half_fov_deg + outside_deg).to_radians();
            let tree = Tree { x_m: 50.0 + 10.4 * phi.cos(), y_m: 50.0 + 10.4 * phi.sin(), radius_m: 0.5 };
            let forest = Forest::from_trees(&world, vec![tree]);
            let (bins, obstacles) = scan_vec(&forest, &cfg, 50.0, 50.0, heading);
            assert!(bins.iter().all(|&b| b == 10.0), "heading {step}°: {bins:?}");
            let brute = brute_obstacles(&forest, &cfg, 50.0, 50.0, heading);
            assert_eq!((obstacles.count, brute.count), (1, 1), "heading {step}°");
            assert!((obstacles.proximity_sum - brute.proximity_sum).abs() < 1e-12, "heading {step}°");
        }
    }

    #[test]
    fn wide_fov_sees_a_close_tree_across_its_back() {
        // FOV 300° ([−150°, 150°]); a tree centred at 148° with α = asin(0.9) ≈ 64° also reaches the
        // right edge at −150° (62° away across the back), so the rightmost bin reads that edge's hit.
        let cfg = SensorConfig { n_bins: 3, bin_width_deg: 100.0, max_range_m: 6.0 };
        let (d, r) = (1.0, 0.9);
        let f = tree_at(0.5, d, 148.0, r);
        let (bins, _) = scan_vec(&f, &cfg, 50.0, 50.0, 0.5);
        let delta = 62.0_f64.to_radians();
        let edge_t = d * delta.cos() - (r * r - d * d * delta.sin().powi(2)).sqrt();
        assert!((bins[0] - (d - r)).abs() < 1e-12, "{bins:?}");
        assert!((bins[2] - edge_t).abs() < 1e-12, "{bins:?} vs {edge_t}");
        let mut swept = vec![0.0; 3];
        scan_by_ray_sweep(&f, &cfg, 50.0, 50.0, 0.5, 2000, &mut swept).unwrap();
        for (e, s) in bins.iter().zip(&swept) {
            assert!(e <= &(s + 1e-9) && s - e < sweep_tolerance_m(&cfg, 2000), "{bins:?} vs {swept:?}");
        }
    }

    #[test]
    fn sensor_inside_a_tree_reads_zero_everywhere() {
        let cfg = SensorConfig::default();
        let (bins, obstacles) = scan_vec(&one_tree(50.0, 50.3, 0.5), &cfg, 50.0, 50.0, -1.0);
        assert!(bins.iter().all(|&b| b == 0.0), "{bins:?}");
        assert_eq!(obstacles.count, 1);
        let mut swept = vec![0.0; 10];
        scan_by_ray_sweep(&one_tree(50.0, 50.3, 0.5), &cfg, 50.0, 50.0, -1.0, 10, &mut swept).unwrap();
        assert_eq!(swept, bins);
    }

    #[test]
    fn headings_of_plus_and_minus_pi_agree() {
        let cfg = SensorConfig::default();
        let f = Forest::generate(&world(30.0), 0.2, [15.0, 15.0], &mut ChaCha8Rng::seed_from_u64(5));
        let (a, oa) = scan_vec(&f, &cfg, 15.0, 15.0, PI);
        let (b, ob) = scan_vec(&f, &cfg, 15.0, 15.0, -PI);
        assert!(a.iter().any(|&v| v < 10.0), "scene should have trees in view");
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-9);
        }
        assert_eq!(oa.count, ob.count);
        assert!((oa.proximity_sum - ob.proximity_sum).abs() < 1e-9);
    }

    #[test]
    fn wrong_buffer_or_bin_count_is_an_error() {
        let f = one_tree(50.0, 50.0, 0.3);
        let cfg = SensorConfig::default();
        let mut short = [0.0; 9];
        assert_eq!(
            scan(&f, &cfg, 0.0, 0.0, 0.0, &mut short),
            Err(DistanceMapError::BufferLength { expected: 10, got: 9 })
        );
        assert!(scan_by_ray_sweep(&f, &cfg, 0.0, 0.0, 0.0, 10, &mut short).is_err());
        for n_bins in [0, MAX_BINS + 1] {
            let cfg = SensorConfig { n_bins, ..cfg.clone() };
            let mut out = vec![0.0; n_bins];
            assert_eq!(scan(&f, &cfg, 0.0, 0.0, 0.0, &mut out), Err(DistanceMapError::BinCount(n_bins)));
        }
    }

    /// Upper bound on how much a sweep with `rays_per_bin` rays can overestimate a bin: the bin minimum
    /// lies on an edge (sampled exactly) or at the centre direction, at most half a ray spacing `h`
    /// from a sampled ray, where `t(δ) ≈ (d − r) + d(d − r)/(2r)·δ²`.
    fn sweep_tolerance_m(cfg: &SensorConfig, rays_per_bin: usize) -> f64 {
        let h = 0.5 * cfg.bin_width_deg.to_radians() / (rays_per_bin - 1) as f64;
        let (d_max, r_min) = (cfg.max_range_m + 0.5, 0.2);
        // Factor 4 covers the growth of t'' over |δ| ≤ h ≪ α_min = asin(r_min / d_max).
        4.0 * 0.5 * d_max * (d_max - r_min) / r_min * h * h + 1e-9
    }

    /// Brute-force field-of-view summary with angles (atan2, asin) over all trees.
    fn brute_obstacles(f: &Forest, cfg: &SensorConfig, x: f64, y: f64, heading: f64) -> FovObstacles {
        let half_fov = 0.5 * cfg.n_bins as f64 * cfg.bin_width_deg.to_radians();
        let mut out = FovObstacles::default();
        for t in f.trees() {
            let d = (t.x_m - x).hypot(t.y_m - y);
            let rel = {
                let b = (t.y_m - y).atan2(t.x_m - x) - heading;
                let w = b.rem_euclid(2.0 * PI);
                if w > PI { w - 2.0 * PI } else { w }
            };
            if d < t.radius_m {
                out.add((-rel * rel).exp());
            } else if d - t.radius_m < cfg.max_range_m && rel.abs() - half_fov <= (t.radius_m / d).asin() {
                out.add((-(d - t.radius_m) - rel * rel).exp());
            }
        }
        out
    }

    #[test]
    fn scan_matches_dense_ray_sweep_on_random_scenes() {
        let configs = [
            SensorConfig::default(),
            SensorConfig { n_bins: 3, bin_width_deg: 100.0, max_range_m: 6.0 },
            SensorConfig { n_bins: 1, bin_width_deg: 360.0, max_range_m: 5.0 },
            SensorConfig { n_bins: 7, bin_width_deg: 5.0, max_range_m: 12.0 },
        ];
        let rays = 2000;
        let mut rng = ChaCha8Rng::seed_from_u64(2024);
        let (mut scenes_with_hits, mut inside_scenes) = (0, 0);
        for scene in 0..160 {
            let cfg = &configs[scene % configs.len()];
            let density = rng.random_range(0.04..0.2);
            let f = Forest::generate(&world(30.0), density, [0.0, 0.0], &mut ChaCha8Rng::seed_from_u64(scene as u64));
            let (x, y) = (rng.random_range(-3.0..33.0), rng.random_range(-3.0..33.0));
            let heading = match scene % 5 {
                0 => PI - rng.random_range(0.0..1e-6),
                1 => -PI + rng.random_range(0.0..1e-6),
                _ => rng.random_range(-PI..PI),
            };
            let (exact, obstacles) = scan_vec(&f, cfg, x, y, heading);
            let mut swept = vec![0.0; cfg.n_bins];
            scan_by_ray_sweep(&f, cfg, x, y, heading, rays, &mut swept).unwrap();
            let tol = sweep_tolerance_m(cfg, rays);
            for k in 0..cfg.n_bins {
                assert!(
                    exact[k] <= swept[k] + 1e-9 && swept[k] - exact[k] <= tol,
                    "scene {scene}, bin {k}: exact {} vs sweep {} (tol {tol})",
                    exact[k],
                    swept[k]
                );
            }
            let brute = brute_obstacles(&f, cfg, x, y, heading);
            assert_eq!(obstacles.count, brute.count, "scene {scene}");
            assert!((obstacles.proximity_sum - brute.proximity_sum).abs() < 1e-9, "scene {scene}");
            scenes_with_hits += usize::from(exact.iter().any(|&b| b > 0.0 && b < cfg.max_range_m));
            inside_scenes += usize::from(exact.iter().all(|&b| b == 0.0));
        }
        assert!(scenes_with_hits > 120, "too few scenes with trees in view: {scenes_with_hits}");
        assert!(inside_scenes > 0, "no scene exercised the inside-a-tree case");
    }
}
