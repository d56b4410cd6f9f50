//! Poisson forests: trees as vertical cylinders in the world box, a uniform grid for neighbour
//! queries, and swept-sphere collision tests.
//!
//! The world box is `x ∈ [0, size_x]`, `y ∈ [0, size_y]`, `z ∈ [0, ceiling]`. Every tree spans the
//! whole height, so all tree geometry lives in the horizontal plane and heights are ignored here
//! (leaving the box through the ground or ceiling is the environment's business).
//!
//! The grid covers the box and every tree centre (trees given to [`Forest::from_trees`] may lie
//! outside the box); queries visit only the cells near the query point, so they cost O(nearby trees).

use rand::Rng;
use rand_distr::{Distribution, Poisson};

use crate::config::WorldConfig;
use crate::nearby::BoxXy;

/// Upper bound on the number of grid cells; a finer `grid_cell_m` is coarsened to respect it.
const MAX_CELLS: usize = 1 << 20;

/// One tree: a vertical cylinder from the ground to the ceiling.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tree {
    /// Axis position along world x, m.
    pub x_m: f64,
    /// Axis position along world y, m.
    pub y_m: f64,
    /// Radius, m.
    pub radius_m: f64,
}

/// An immutable forest: its trees, the box they stand in, and a spatial grid over them.
#[derive(Clone, Debug)]
pub struct Forest {
    trees: Vec<Tree>,
    size_m: [f64; 2],
    ceiling_m: f64,
    grid: Grid,
}

impl Forest {
    /// Samples a homogeneous Poisson forest: the tree count is Poisson(`density_per_m2` · box area),
    /// centres are uniform in the box and radii uniform in `world.tree_radius_m`. Trees whose surface
    /// comes within `world.keep_out_radius_m` of `keep_out_xy_m` (or that contain that point) are then
    /// removed; this thinning keeps the rest a Poisson process. The same rng state gives the same forest.
    /// A density that is not finite and positive gives an empty forest.
    pub fn generate(world: &WorldConfig, density_per_m2: f64, keep_out_xy_m: [f64; 2], rng: &mut impl Rng) -> Forest {
        let mut forest = Forest::from_trees(world, Vec::new());
        forest.regenerate(world, density_per_m2, keep_out_xy_m, rng);
        forest
    }

    /// [`Forest::generate`] in place: the same draws give the same forest, and the buffers of this one
    /// are reused (an auto-reset allocates nothing once they have grown).
    pub fn regenerate(
        &mut self,
        world: &WorldConfig,
        density_per_m2: f64,
        keep_out_xy_m: [f64; 2],
        rng: &mut impl Rng,
    ) {
        let [size_x_m, size_y_m] = world.size_m;
        let [r_lo_m, r_hi_m] = world.tree_radius_m;
        let mean_count = density_per_m2 * size_x_m * size_y_m;
        let count = match Poisson::new(mean_count) {
            Ok(poisson) => poisson.sample(rng) as u64,
            Err(_) => 0,
        };
        self.trees.clear();
        self.trees.reserve(count as usize);
        for _ in 0..count {
            let tree = Tree {
                x_m: size_x_m * rng.random::<f64>(),
                y_m: size_y_m * rng.random::<f64>(),
                radius_m: r_lo_m + (r_hi_m - r_lo_m) * rng.random::<f64>(),
            };
            let dx_m = tree.x_m - keep_out_xy_m[0];
            let dy_m = tree.y_m - keep_out_xy_m[1];
            // Surface clearance ≥ keep-out radius, i.e. centre distance ≥ keep-out + tree radius.
            let reach_m = world.keep_out_radius_m + tree.radius_m;
            if dx_m * dx_m + dy_m * dy_m >= reach_m * reach_m {
                self.trees.push(tree);
            }
        }
        self.size_m = world.size_m;
        self.ceiling_m = world.ceiling_m;
        self.grid.rebuild(&self.trees, world.size_m, world.grid_cell_m);
    }

    /// A forest of the given trees (tests, scripted scenes), in the box of `world`; builds the grid.
    pub fn from_trees(world: &WorldConfig, trees: Vec<Tree>) -> Forest {
        let mut grid = Grid::default();
        grid.rebuild(&trees, world.size_m, world.grid_cell_m);
        Forest { trees, size_m: world.size_m, ceiling_m: world.ceiling_m, grid }
    }

    /// The trees, in generation (or given) order.
    pub fn trees(&self) -> &[Tree] {
        &self.trees
    }

    /// Extent `[x, y]` of the world box, m.
    pub fn size_m(&self) -> [f64; 2] {
        self.size_m
    }

    /// Ceiling height above the ground, m.
    pub fn ceiling_m(&self) -> f64 {
        self.ceiling_m
    }

    /// Radius of the largest tree, m (0 for an empty forest).
    pub fn max_tree_radius_m(&self) -> f64 {
        self.grid.max_radius_m
    }

    /// Calls `f` once for every tree whose surface may lie within `range_m` of `(x_m, y_m)`: all trees
    /// of the grid cells that overlap the square around the disc of radius `range_m` + largest tree
    /// radius. The set is a superset of the exact one; callers filter exactly.
    pub fn for_each_tree_near(&self, x_m: f64, y_m: f64, range_m: f64, f: impl FnMut(&Tree)) {
        self.for_each_tree_in_box([x_m - range_m, y_m - range_m], [x_m + range_m, y_m + range_m], f);
    }

    /// Calls `f` once for every tree whose surface may meet the axis-aligned box
    /// `[min_xy_m, max_xy_m]`: all trees of the grid cells that overlap the box grown by the largest
    /// tree radius (a superset; callers filter exactly). Nothing for an empty or NaN box.
    pub fn for_each_tree_in_box(&self, min_xy_m: [f64; 2], max_xy_m: [f64; 2], mut f: impl FnMut(&Tree)) {
        for row in self.tree_rows_in_box(min_xy_m, max_xy_m) {
            row.iter().for_each(&mut f);
        }
    }

    /// The trees of [`Forest::for_each_tree_in_box`] as one slice per grid row, for hot loops that
    /// should not go through a callback.
    #[inline(always)]
    pub fn tree_rows_in_box(&self, min_xy_m: [f64; 2], max_xy_m: [f64; 2]) -> impl Iterator<Item = &[Tree]> {
        // An empty row range when the box misses the grid.
        let ((x_lo, x_hi), (y_lo, y_hi)) = self.grid.spans(min_xy_m, max_xy_m).unwrap_or(((0, 0), (1, 0)));
        (y_lo..=y_hi).map(move |iy| self.grid.cells(iy * self.grid.n_cells[0], x_lo, x_hi))
    }

    /// Whether a sphere of radius `radius_m` moving on the straight segment `p0 → p1` (world, m) touches
    /// a tree: whether the distance from some tree axis to the segment's horizontal projection is less
    /// than the tree radius plus `radius_m`. Exact (no sampling along the segment); heights are ignored.
    pub fn sweep_hits_tree(&self, p0: [f64; 3], p1: [f64; 3], radius_m: f64) -> bool {
        let path = sweep_box(p0, p1, radius_m);
        sweep_hits(self.tree_rows_in_box(path.min_m, path.max_m).flatten(), p0, p1, radius_m)
    }

    /// The smallest horizontal distance from the segment `p0 → p1` (world, m) to a tree surface, among
    /// the trees whose surface comes within `range_m` of it; `None` if none does. Exact, heights
    /// ignored; negative when the segment enters a tree.
    pub fn sweep_clearance_m(&self, p0: [f64; 3], p1: [f64; 3], range_m: f64) -> Option<f64> {
        let path = sweep_box(p0, p1, range_m);
        let segment = SegmentXy::new(p0, p1);
        self.tree_rows_in_box(path.min_m, path.max_m)
            .flatten()
            .map(|tree| segment.axis_distance_sq_m2(tree).sqrt() - tree.radius_m)
            .filter(|&gap_m| gap_m < range_m)
            .min_by(f64::total_cmp)
    }
}

/// The box (world, m) swept by the horizontal disc of radius `radius_m` moving on `p0 → p1`: a tree
/// of radius `r` can touch the sphere only if its centre lies in this box grown by `r`.
pub fn sweep_box(p0: [f64; 3], p1: [f64; 3], radius_m: f64) -> BoxXy {
    BoxXy { min_m: [p0[0].min(p1[0]), p0[1].min(p1[1])], max_m: [p0[0].max(p1[0]), p0[1].max(p1[1])] }.grown(radius_m)
}

/// [`Forest::sweep_hits_tree`] over the given trees (which must include every tree whose centre lies
/// in [`sweep_box`] grown by its radius, e.g. the trees of a [`crate::nearby::NearbyTrees`]).
pub fn sweep_hits<'t>(trees: impl IntoIterator<Item = &'t Tree>, p0: [f64; 3], p1: [f64; 3], radius_m: f64) -> bool {
    let segment = SegmentXy::new(p0, p1);
    trees.into_iter().any(|tree| {
        let reach_m = tree.radius_m + radius_m;
        segment.axis_distance_sq_m2(tree) < reach_m * reach_m
    })
}

/// The horizontal projection of a straight segment `p0 → p1` (world, m).
#[derive(Clone, Copy, Debug)]
struct SegmentXy {
    start_m: [f64; 2],
    step_m: [f64; 2],
    len_sq_m2: f64,
}

impl SegmentXy {
    fn new(p0: [f64; 3], p1: [f64; 3]) -> Self {
        let step_m = [p1[0] - p0[0], p1[1] - p0[1]];
        Self { start_m: [p0[0], p0[1]], step_m, len_sq_m2: step_m[0] * step_m[0] + step_m[1] * step_m[1] }
    }

    /// Squared distance from `tree`'s axis to the segment, m² (exact: the closest point of the
    /// segment, not of its line).
    fn axis_distance_sq_m2(&self, tree: &Tree) -> f64 {
        let [sx_m, sy_m] = self.step_m;
        let (cx_m, cy_m) = (tree.x_m - self.start_m[0], tree.y_m - self.start_m[1]);
        // Parameter of the point of the segment closest to the axis, clamped to the segment.
        let s = if self.len_sq_m2 > 0.0 { ((cx_m * sx_m + cy_m * sy_m) / self.len_sq_m2).clamp(0.0, 1.0) } else { 0.0 };
        let (ex_m, ey_m) = (cx_m - s * sx_m, cy_m - s * sy_m);
        ex_m * ex_m + ey_m * ey_m
    }
}

/// Uniform grid in CSR layout: the trees of cell `c = iy · nx + ix` are
/// `binned[cell_start[c]..cell_start[c + 1]]`, copies of the trees stored contiguously by cell.
#[derive(Clone, Debug, Default)]
struct Grid {
    origin_m: [f64; 2],
    cells_per_m: f64,
    n_cells: [usize; 2],
    /// `u32` offsets: half the cache lines of `usize` on the hot path (a forest holds far fewer trees).
    cell_start: Vec<u32>,
    binned: Vec<Tree>,
    max_radius_m: f64,
    /// Scratch of [`Grid::rebuild`]: each tree's cell, in tree order.
    cell_of_tree: Vec<u32>,
}

impl Grid {
    /// Rebuilds the grid over the box `[0, size]` extended to every tree centre, with cells of side
    /// `cell_m` (coarsened so that there are at most [`MAX_CELLS`] cells; the whole extent if `cell_m`
    /// is not finite and positive), reusing its buffers.
    fn rebuild(&mut self, trees: &[Tree], size_m: [f64; 2], cell_m: f64) {
        assert!(u32::try_from(trees.len()).is_ok(), "a forest holds at most u32::MAX trees");
        let mut lo_m = [0.0_f64; 2];
        let mut hi_m = [f64::max(0.0, size_m[0]), f64::max(0.0, size_m[1])];
        let mut max_radius_m = 0.0_f64;
        for t in trees {
            lo_m = [lo_m[0].min(t.x_m), lo_m[1].min(t.y_m)];
            hi_m = [hi_m[0].max(t.x_m), hi_m[1].max(t.y_m)];
            max_radius_m = t.radius_m.max(max_radius_m);
        }
        let extent_m = [hi_m[0] - lo_m[0], hi_m[1] - lo_m[1]];
        let requested_m =
            if cell_m.is_finite() && cell_m > 0.0 { cell_m } else { extent_m[0].max(extent_m[1]).max(1.0) };
        let side_m = requested_m.max((extent_m[0] * extent_m[1] / MAX_CELLS as f64).sqrt());
        self.origin_m = lo_m;
        self.cells_per_m = 1.0 / side_m;
        self.n_cells = extent_m.map(|e| ((e / side_m).ceil() as usize).clamp(1, MAX_CELLS));
        self.max_radius_m = max_radius_m;
        // Counting sort by cell (stable). `cell_start[c + 1]` counts cell c, the prefix sums turn the
        // counts into each cell's end, placing decrements them back to each cell's start.
        self.cell_start.clear();
        self.cell_start.resize(self.n_cells[0] * self.n_cells[1] + 1, 0);
        let mut cell_of_tree = std::mem::take(&mut self.cell_of_tree);
        cell_of_tree.clear();
        for t in trees {
            let c = self.cell_of(t);
            cell_of_tree.push(c as u32);
            self.cell_start[c + 1] += 1;
        }
        for c in 1..self.cell_start.len() {
            self.cell_start[c] += self.cell_start[c - 1];
        }
        self.binned.clear();
        self.binned.resize(trees.len(), Tree { x_m: 0.0, y_m: 0.0, radius_m: 0.0 });
        for (t, &c) in trees.iter().zip(&cell_of_tree).rev() {
            let end = &mut self.cell_start[c as usize + 1];
            *end -= 1;
            self.binned[*end as usize] = *t;
        }
        self.cell_of_tree = cell_of_tree;
        // Each `cell_start[c + 1]` now holds the start of cell c; shift back by one.
        self.cell_start.copy_within(1.., 0);
        let last = self.cell_start.len() - 1;
        self.cell_start[last] = trees.len() as u32;
    }

    /// The trees of the cells `row + x_lo ..= row + x_hi` (contiguous in the CSR layout).
    #[inline(always)]
    fn cells(&self, row: usize, x_lo: usize, x_hi: usize) -> &[Tree] {
        &self.binned[self.cell_start[row + x_lo] as usize..self.cell_start[row + x_hi + 1] as usize]
    }

    /// Index of the cell holding the tree's centre.
    fn cell_of(&self, tree: &Tree) -> usize {
        let index = |axis: usize, coord_m: f64| {
            let f = (coord_m - self.origin_m[axis]) * self.cells_per_m;
            if f >= 0.0 { (f as usize).min(self.n_cells[axis] - 1) } else { 0 }
        };
        index(1, tree.y_m) * self.n_cells[0] + index(0, tree.x_m)
    }

    /// Inclusive cell-index range along `axis` overlapping `[lo_m, hi_m]`, clamped to the grid; `None`
    /// when the interval misses the grid (or is empty or NaN).
    fn span(&self, axis: usize, lo_m: f64, hi_m: f64) -> Option<(usize, usize)> {
        let n = self.n_cells[axis];
        let lo = (lo_m - self.origin_m[axis]) * self.cells_per_m;
        let hi = (hi_m - self.origin_m[axis]) * self.cells_per_m;
        if !(hi >= 0.0 && lo < n as f64 && lo <= hi) {
            return None;
        }
        let lo = if lo > 0.0 { lo as usize } else { 0 };
        Some((lo, (hi as usize).min(n - 1)))
    }

    /// Cell-index spans `(x, y)` of the box `[min_xy_m, max_xy_m]` grown by the largest tree radius.
    fn spans(&self, min_xy_m: [f64; 2], max_xy_m: [f64; 2]) -> Option<((usize, usize), (usize, usize))> {
        let grow_m = self.max_radius_m;
        let x_span = self.span(0, min_xy_m[0] - grow_m, max_xy_m[0] + grow_m);
        x_span.zip(self.span(1, min_xy_m[1] - grow_m, max_xy_m[1] + grow_m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn world() -> WorldConfig {
        WorldConfig::default()
    }

    fn forest(seed: u64, density_per_m2: f64, keep_out_radius_m: f64, keep_out_xy_m: [f64; 2]) -> Forest {
        let world = WorldConfig { keep_out_radius_m, ..world() };
        Forest::generate(&world, density_per_m2, keep_out_xy_m, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    fn mean_and_variance(xs: &[f64]) -> (f64, f64) {
        let n = xs.len() as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
        (mean, var)
    }

    #[test]
    fn tree_count_is_poisson() {
        let density = 0.04;
        let expected = density * 100.0 * 100.0;
        let n_seeds = 1000;
        let counts: Vec<f64> =
            (0..n_seeds).map(|seed| forest(seed, density, 0.0, [50.0, 50.0]).trees().len() as f64).collect();
        let (mean, var) = mean_and_variance(&counts);
        let sigma_mean = (expected / n_seeds as f64).sqrt();
        assert!((mean - expected).abs() < 3.0 * sigma_mean, "mean {mean}, expected {expected} ± {sigma_mean}");
        // Var(s²) ≈ 2σ⁴/(N−1): a 20 % band is ~4.5 standard errors at N = 1000.
        assert!((var / mean - 1.0).abs() < 0.2, "variance {var} vs mean {mean}");
    }

    #[test]
    fn trees_are_spread_homogeneously() {
        // Chi-square of the pooled counts on an 8 × 8 grid: 63 degrees of freedom (mean 63, sd ≈ 11.2).
        let cells = 8;
        let mut counts = vec![0.0_f64; cells * cells];
        let n_seeds = 100;
        for seed in 0..n_seeds {
            for t in forest(seed, 0.04, 0.0, [50.0, 50.0]).trees() {
                assert!((0.0..=100.0).contains(&t.x_m) && (0.0..=100.0).contains(&t.y_m), "{t:?}");
                let ix = ((t.x_m / 100.0 * cells as f64) as usize).min(cells - 1);
                let iy = ((t.y_m / 100.0 * cells as f64) as usize).min(cells - 1);
                counts[iy * cells + ix] += 1.0;
            }
        }
        let expected = 0.04 * 100.0 * 100.0 * n_seeds as f64 / (cells * cells) as f64;
        let chi2: f64 = counts.iter().map(|c| (c - expected).powi(2) / expected).sum();
        assert!(chi2 < 63.0 + 4.5 * 11.2, "chi² = {chi2}");
        // Quadrants: each pooled count within 3σ of its expectation.
        let quadrant_expected = expected * (cells * cells / 4) as f64;
        for (qx, qy) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            let q: f64 = (0..cells * cells)
                .filter(|&c| (c % cells) / (cells / 2) == qx && (c / cells) / (cells / 2) == qy)
                .map(|c| counts[c])
                .sum();
            assert!((q - quadrant_expected).abs() < 3.0 * quadrant_expected.sqrt(), "quadrant {q}");
        }
    }

    #[test]
    fn radii_lie_in_range_and_fill_it() {
        let [lo, hi] = world().tree_radius_m;
        let f = forest(7, 0.05, 0.0, [50.0, 50.0]);
        let radii: Vec<f64> = f.trees().iter().map(|t| t.radius_m).collect();
        assert!(radii.iter().all(|r| (lo..=hi).contains(r)));
        let min = radii.iter().copied().fold(f64::INFINITY, f64::min);
        let max = radii.iter().copied().fold(0.0, f64::max);
        assert!(min < lo + 0.01 && max > hi - 0.01, "radii span [{min}, {max}]");
    }

    #[test]
    fn keep_out_is_respected_and_density_outside_is_unchanged() {
        let (keep_out_m, centre) = (10.0, [50.0, 50.0]);
        let r_max = world().tree_radius_m[1];
        let untouched_r = keep_out_m + r_max;
        let n_seeds = 300;
        let mut outside = Vec::new();
        for seed in 0..n_seeds {
            let f = forest(seed, 0.04, keep_out_m, centre);
            for t in f.trees() {
                let clearance = (t.x_m - centre[0]).hypot(t.y_m - centre[1]) - t.radius_m;
                assert!(clearance >= keep_out_m, "{t:?} within the keep-out disc");
            }
            let far = f.trees().iter().filter(|t| (t.x_m - centre[0]).hypot(t.y_m - centre[1]) > untouched_r).count();
            outside.push(far as f64);
        }
        let expected = 0.04 * (100.0 * 100.0 - std::f64::consts::PI * untouched_r * untouched_r);
        let (mean, _) = mean_and_variance(&outside);
        let sigma_mean = (expected / n_seeds as f64).sqrt();
        assert!((mean - expected).abs() < 3.0 * sigma_mean, "mean {mean}, expected {expected}");
    }

    #[test]
    fn same_seed_gives_identical_trees() {
        let a = forest(42, 0.05, 3.0, [2.0, 50.0]);
        let b = forest(42, 0.05, 3.0, [2.0, 50.0]);
        let c = forest(43, 0.05, 3.0, [2.0, 50.0]);
        assert_eq!(a.trees(), b.trees());
        assert_ne!(a.trees(), c.trees());
        assert_eq!(a.size_m(), [100.0, 100.0]);
        assert_eq!(a.ceiling_m(), 10.0);
    }

    #[test]
    fn invalid_density_gives_empty_forest() {
        for density in [0.0, -1.0, f64::NAN] {
            assert!(forest(1, density, 0.0, [0.0, 0.0]).trees().is_empty());
        }
    }

    fn near(f: &Forest, x: f64, y: f64, range: f64) -> Vec<Tree> {
        let mut out = Vec::new();
        f.for_each_tree_near(x, y, range, |t| out.push(*t));
        out
    }

    proptest! {
        #[test]
        fn near_query_is_a_local_superset_of_brute_force(
            seed in 0_u64..20,
            x in -30.0_f64..130.0,
            y in -30.0_f64..130.0,
            range in 0.0_f64..25.0,
        ) {
            let f = forest(seed, 0.05, 0.0, [50.0, 50.0]);
            let visited = near(&f, x, y, range);
            let mut keys: Vec<[u64; 3]> =
                visited.iter().map(|t| [t.x_m.to_bits(), t.y_m.to_bits(), t.radius_m.to_bits()]).collect();
            keys.sort_unstable();
            keys.dedup();
            prop_assert_eq!(keys.len(), visited.len(), "a tree was visited twice");
            for t in f.trees() {
                if (t.x_m - x).hypot(t.y_m - y) - t.radius_m <= range {
                    prop_assert!(visited.contains(t), "missed {:?}", t);
                }
            }
            // Locality: only trees of cells overlapping the query square are visited.
            let bound = range + world().tree_radius_m[1] + world().grid_cell_m;
            for t in &visited {
                prop_assert!((t.x_m - x).abs() <= bound && (t.y_m - y).abs() <= bound, "far tree {:?}", t);
            }
        }
    }

    proptest! {
        #[test]
        fn box_query_is_a_superset_of_brute_force(
            seed in 0_u64..20,
            x in -30.0_f64..130.0,
            y in -30.0_f64..130.0,
            w in 0.0_f64..30.0,
            h in 0.0_f64..30.0,
        ) {
            let f = forest(seed, 0.05, 0.0, [50.0, 50.0]);
            let mut visited = Vec::new();
            f.for_each_tree_in_box([x, y], [x + w, y + h], |t| visited.push(*t));
            for t in f.trees() {
                // Distance from the tree axis to the box.
                let dx = (x - t.x_m).max(t.x_m - x - w).max(0.0);
                let dy = (y - t.y_m).max(t.y_m - y - h).max(0.0);
                if dx.hypot(dy) <= t.radius_m {
                    prop_assert!(visited.contains(t), "missed {:?}", t);
                }
            }
            let bound = world().tree_radius_m[1] + world().grid_cell_m;
            for t in &visited {
                prop_assert!(t.x_m >= x - bound && t.x_m <= x + w + bound, "far tree {:?}", t);
                prop_assert!(t.y_m >= y - bound && t.y_m <= y + h + bound, "far tree {:?}", t);
            }
        }
    }

    #[test]
    fn grid_handles_points_and_trees_outside_the_box() {
        let outside = Tree { x_m: -7.0, y_m: 130.0, radius_m: 0.4 };
        let inside = Tree { x_m: 50.0, y_m: 50.0, radius_m: 0.3 };
        let f = Forest::from_trees(&world(), vec![outside, inside]);
        assert_eq!(near(&f, -7.5, 130.5, 1.0), vec![outside]);
        assert!(near(&f, -500.0, 50.0, 10.0).is_empty());
        assert!(near(&f, 50.0, 1e9, 10.0).is_empty());
        assert!(near(&f, f64::NAN, 50.0, 10.0).is_empty());
        assert!(near(&f, 50.0, 50.0, f64::NAN).is_empty());
        assert!(near(&f, 50.0, 50.0, -100.0).is_empty());
        assert_eq!(near(&f, 50.0, 50.0, 0.0), vec![inside]);
        assert!(f.sweep_hits_tree([-7.0, 125.0, 1.0], [-7.0, 135.0, 1.0], 0.1));
        assert!(Forest::from_trees(&world(), Vec::new()).trees().is_empty());
    }

    #[test]
    fn sphere_touching_a_tree_is_hit_from_every_direction() {
        let tree = Tree { x_m: 50.0, y_m: 50.0, radius_m: 0.3 };
        let f = Forest::from_trees(&world(), vec![tree]);
        let (r_sphere, reach) = (0.2, 0.5);
        for step in 0..3600 {
            let psi = f64::from(step) * std::f64::consts::TAU / 3600.0;
            let (s, c) = psi.sin_cos();
            let at = |dist: f64| [tree.x_m + dist * c, tree.y_m + dist * s, 2.0];
            assert!(f.sweep_hits_tree(at(5.0), at(reach - 1e-6), r_sphere), "ψ = {psi}: touch missed");
            assert!(!f.sweep_hits_tree(at(5.0), at(reach + 1e-3), r_sphere), "ψ = {psi}: false hit");
            assert!(f.sweep_hits_tree(at(reach - 1e-6), at(reach - 1e-6), r_sphere), "ψ = {psi}: resting");
            assert!(!f.sweep_hits_tree(at(reach + 1e-3), at(reach + 1e-3), r_sphere), "ψ = {psi}: resting");
        }
    }

    #[test]
    fn segment_through_a_tree_does_not_tunnel() {
        let tree = Tree { x_m: 50.0, y_m: 50.0, radius_m: 0.3 };
        let f = Forest::from_trees(&world(), vec![tree]);
        let (r_sphere, reach) = (0.2, 0.5);
        for step in 0..360 {
            let psi = f64::from(step).to_radians();
            let (s, c) = psi.sin_cos();
            // Perpendicular offset `off` from the axis, endpoints 8 m either side of the closest point.
            let seg = |off: f64| {
                let p = |along: f64| [tree.x_m + along * c - off * s, tree.y_m + along * s + off * c, 1.0];
                (p(-8.0), p(8.0))
            };
            for off in [0.0, 0.3, -(reach - 1e-6), reach - 1e-6] {
                let (a, b) = seg(off);
                assert!(f.sweep_hits_tree(a, b, r_sphere), "ψ = {psi}, offset {off}: tunnelled");
            }
            for off in [reach + 1e-3, -(reach + 1e-3), 3.0] {
                let (a, b) = seg(off);
                assert!(!f.sweep_hits_tree(a, b, r_sphere), "ψ = {psi}, offset {off}: false hit");
            }
        }
    }

    #[test]
    fn sweep_matches_brute_force_in_a_forest() {
        let f = forest(3, 0.2, 0.0, [50.0, 50.0]);
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let mut hits = 0;
        for _ in 0..2000 {
            let a = [rng.random_range(-5.0..105.0), rng.random_range(-5.0..105.0), 1.0];
            let len = rng.random_range(0.0..3.0);
            let psi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let b = [a[0] + len * psi.cos(), a[1] + len * psi.sin(), 1.0];
            let r_sphere = rng.random_range(0.05..0.4);
            let brute = f.trees().iter().any(|t| {
                let (sx, sy) = (b[0] - a[0], b[1] - a[1]);
                let s = (((t.x_m - a[0]) * sx + (t.y_m - a[1]) * sy) / (sx * sx + sy * sy)).clamp(0.0, 1.0);
                let s = if s.is_nan() { 0.0 } else { s };
                (a[0] + s * sx - t.x_m).hypot(a[1] + s * sy - t.y_m) < t.radius_m + r_sphere
            });
            assert_eq!(f.sweep_hits_tree(a, b, r_sphere), brute, "{a:?} → {b:?}");
            hits += usize::from(brute);
        }
        assert!(hits > 100 && hits < 1900, "test scenes should mix hits and misses: {hits}");
    }

    #[test]
    fn sweep_clearance_is_the_closest_surface_of_a_densely_sampled_segment() {
        let f = forest(4, 0.2, 0.0, [50.0, 50.0]);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (range_m, samples) = (0.5, 4000);
        let mut found = 0;
        for _ in 0..500 {
            let a = [rng.random_range(0.0..100.0), rng.random_range(0.0..100.0), 1.0];
            let len_m = rng.random_range(0.0..3.0);
            let psi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let b = [a[0] + len_m * psi.cos(), a[1] + len_m * psi.sin(), 1.0];
            // Trees farther from the start than the segment, the range and the largest radius cannot count.
            let reach_m = len_m + range_m + f.max_tree_radius_m();
            let trees: Vec<&Tree> = f.trees().iter().filter(|t| (t.x_m - a[0]).hypot(t.y_m - a[1]) < reach_m).collect();
            let sampled = (0..=samples)
                .flat_map(|i| {
                    let s = f64::from(i) / f64::from(samples);
                    let p = [a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])];
                    trees.iter().map(move |t| (p[0] - t.x_m).hypot(p[1] - t.y_m) - t.radius_m)
                })
                .fold(f64::INFINITY, f64::min);
            // Sampled points lie at most half a spacing from the segment's closest point.
            let tol_m = 0.5 * len_m / f64::from(samples) + 1e-9;
            match f.sweep_clearance_m(a, b, range_m) {
                Some(gap_m) => {
                    assert!(gap_m <= sampled + 1e-9 && sampled - gap_m <= tol_m, "{a:?} → {b:?}: {gap_m} vs {sampled}");
                    assert!(gap_m < range_m);
                    found += 1;
                }
                None => assert!(sampled >= range_m - tol_m, "{a:?} → {b:?}: missed a tree {sampled} m away"),
            }
        }
        assert!(found > 100 && found < 500, "test scenes should mix near and far trees: {found}");
    }
}
