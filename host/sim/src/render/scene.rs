//! Ray casting against the forest (trees up to the world's ceiling): a render grid in which every tree is listed in each cell its disc
//! overlaps, traversed along the ray's horizontal projection (Amanatides–Woo), so a ray tests only
//! the trees near its path and stops at the first cell that holds its hit.

use crate::forest::{Forest, Tree};

/// What a ray hits first.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Hit {
    /// Tree `index` (into [`Forest::trees`]) at distance `t`, m, along the unit ray.
    Tree {
        /// Distance, m.
        t: f64,
        /// Index of the tree.
        index: u32,
    },
    /// The ground at distance `t`, m.
    Ground {
        /// Distance, m.
        t: f64,
    },
    /// Nothing within the render range.
    Sky,
}

/// The forest prepared for rendering.
#[derive(Clone, Debug)]
pub struct Scene {
    trees: Vec<Tree>,
    origin_m: [f64; 2],
    cell_m: f64,
    n: [usize; 2],
    cell_start: Vec<u32>,
    entries: Vec<u32>,
    /// Rays stop after this distance, m.
    pub max_range_m: f64,
    /// Height of the tree tops (the world's ceiling), m.
    pub tree_height_m: f64,
    /// Seed of the textures.
    pub texture_seed: u64,
    /// Spatial frequency multiplier of the bark and ground textures (1 = the simulator's own).
    pub texture_scale: f64,
}

impl Scene {
    /// Builds the render grid of `forest` with cells of `cell_m` over the forest's box (padded by 1 m,
    /// enough for trees whose centres lie inside the box); rays are cut at `max_range_m`.
    pub fn new(forest: &Forest, cell_m: f64, max_range_m: f64, texture_seed: u64) -> Self {
        let [sx, sy] = forest.size_m();
        let pad = 1.0;
        let origin_m = [-pad, -pad];
        let n = [((sx + 2.0 * pad) / cell_m).ceil() as usize, ((sy + 2.0 * pad) / cell_m).ceil() as usize];
        let trees = forest.trees().to_vec();
        let cells_of = |t: &Tree| {
            let lo =
                |c: f64, o: f64, nmax: usize| (((c - t.radius_m - o) / cell_m).floor().max(0.0) as usize).min(nmax - 1);
            let hi =
                |c: f64, o: f64, nmax: usize| (((c + t.radius_m - o) / cell_m).floor().max(0.0) as usize).min(nmax - 1);
            (
                lo(t.x_m, origin_m[0], n[0]),
                hi(t.x_m, origin_m[0], n[0]),
                lo(t.y_m, origin_m[1], n[1]),
                hi(t.y_m, origin_m[1], n[1]),
            )
        };
        let mut counts = vec![0u32; n[0] * n[1] + 1];
        for t in &trees {
            let (x0, x1, y0, y1) = cells_of(t);
            for iy in y0..=y1 {
                for ix in x0..=x1 {
                    counts[iy * n[0] + ix + 1] += 1;
                }
            }
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let mut next = counts.clone();
        let mut entries = vec![0u32; counts[n[0] * n[1]] as usize];
        for (k, t) in trees.iter().enumerate() {
            let (x0, x1, y0, y1) = cells_of(t);
            for iy in y0..=y1 {
                for ix in x0..=x1 {
                    let c = iy * n[0] + ix;
                    entries[next[c] as usize] = k as u32;
                    next[c] += 1;
                }
            }
        }
        Self {
            trees,
            origin_m,
            cell_m,
            n,
            cell_start: counts,
            entries,
            max_range_m,
            tree_height_m: forest.ceiling_m(),
            texture_seed,
            texture_scale: 1.0,
        }
    }

    /// The trees.
    pub fn trees(&self) -> &[Tree] {
        &self.trees
    }

    /// First hit of the unit ray `o + t·d`, `t ∈ (0, max_range]`, by grid traversal (the reference
    /// for [`super::fan::AzimuthFan::cast`]). Trees reach from the ground to `tree_height_m`; a ray
    /// rising above their tops sees only sky beyond.
    pub fn cast(&self, o: [f64; 3], d: [f64; 3]) -> Hit {
        let (t_ground, t_max) = self.ray_limits(o, d);
        let hxy = (d[0] * d[0] + d[1] * d[1]).sqrt();
        if let Some(hit) = (hxy > 1e-12).then(|| self.trees_along(o, d, t_max)).flatten() {
            return hit;
        }
        self.beyond_trees(t_ground)
    }

    /// The ray's distance to the ground (infinite if it never gets there) and the distance within
    /// which a tree hit counts: before the ground, the tree tops and the range.
    #[inline(always)]
    pub(crate) fn ray_limits(&self, o: [f64; 3], d: [f64; 3]) -> (f64, f64) {
        let inv_dz = 1.0 / d[2];
        let t_ground = if d[2] < 0.0 && o[2] > 0.0 { -o[2] * inv_dz } else { f64::INFINITY };
        let t_top = if d[2] > 0.0 { ((self.tree_height_m - o[2]) * inv_dz).max(0.0) } else { f64::INFINITY };
        (t_ground, t_ground.min(t_top).min(self.max_range_m))
    }

    /// What a ray that meets no tree sees: the ground if it is within range, else sky.
    #[inline]
    pub(crate) fn beyond_trees(&self, t_ground: f64) -> Hit {
        if t_ground <= self.max_range_m { Hit::Ground { t: t_ground } } else { Hit::Sky }
    }

    /// Nearest tree hit with `t < t_max` by 2-D grid traversal.
    pub(crate) fn trees_along(&self, o: [f64; 3], d: [f64; 3], t_max: f64) -> Option<Hit> {
        let c = self.cell_m;
        let (px, py) = ((o[0] - self.origin_m[0]) / c, (o[1] - self.origin_m[1]) / c);
        let (nx, ny) = (self.n[0] as i64, self.n[1] as i64);
        let (mut ix, mut iy) = (px.floor() as i64, py.floor() as i64);
        let step = |dv: f64| if dv > 0.0 { 1 } else { -1 };
        let (sx, sy) = (step(d[0]), step(d[1]));
        // Ray parameter to cross one cell along each axis, and to the first crossing.
        let delta = |dv: f64| if dv != 0.0 { c / dv.abs() } else { f64::INFINITY };
        let first = |p: f64, i: i64, dv: f64| {
            if dv > 0.0 {
                ((i + 1) as f64 - p) * c / dv
            } else if dv < 0.0 {
                (p - i as f64) * c / -dv
            } else {
                f64::INFINITY
            }
        };
        let (dtx, dty) = (delta(d[0]), delta(d[1]));
        let (mut tx, mut ty) = (first(px, ix, d[0]), first(py, iy, d[1]));
        let mut t_cell_start = 0.0;
        let mut best: Option<(f64, u32)> = None;
        while t_cell_start < t_max {
            let t_cell_end = tx.min(ty);
            // Cells outside the grid hold no trees; the loop still ends at t_max.
            if (0..nx).contains(&ix) && (0..ny).contains(&iy) {
                let cell = (iy * nx + ix) as usize;
                let range = self.cell_start[cell] as usize..self.cell_start[cell + 1] as usize;
                for &k in &self.entries[range] {
                    let tree = &self.trees[k as usize];
                    if let Some(t) = circle_hit(o, d, tree)
                        && t < t_max
                        && best.is_none_or(|(b, _)| t < b)
                    {
                        best = Some((t, k));
                    }
                }
            }
            if let Some((t, k)) = best
                && t <= t_cell_end
            {
                return Some(Hit::Tree { t, index: k });
            }
            if tx < ty {
                ix += sx;
                tx += dtx;
            } else {
                iy += sy;
                ty += dty;
            }
            t_cell_start = t_cell_end;
        }
        best.filter(|&(t, _)| t < t_max).map(|(t, k)| Hit::Tree { t, index: k })
    }
}

/// First positive intersection of the unit ray with the infinite vertical cylinder of `tree`
/// (in the horizontal plane); `None` when it misses or starts inside.
#[inline]
pub fn circle_hit(o: [f64; 3], d: [f64; 3], tree: &Tree) -> Option<f64> {
    let terms = CircleTerms::new(o, d, tree.x_m, tree.y_m, tree.radius_m);
    terms.hits().then(|| terms.t())
}

/// The terms of the ray–circle quadratic `a·t² + 2b·t + c = 0` in the horizontal plane, split out
/// so that the row pipeline computes the same bits in lanes.
#[derive(Clone, Copy, Debug)]
pub(crate) struct CircleTerms {
    a: f64,
    b: f64,
    c: f64,
    disc: f64,
}

impl CircleTerms {
    /// The terms for the ray `o + t·d` and the circle of radius `r` about `(x, y)`.
    #[inline(always)]
    pub(crate) fn new(o: [f64; 3], d: [f64; 3], x: f64, y: f64, r: f64) -> Self {
        let (ox, oy) = (o[0] - x, o[1] - y);
        let a = d[0] * d[0] + d[1] * d[1];
        let b = ox * d[0] + oy * d[1];
        let c = ox * ox + oy * oy - r * r;
        Self { a, b, c, disc: b * b - a * c }
    }

    /// Whether the ray starts outside the circle and meets it ahead.
    #[inline(always)]
    pub(crate) fn hits(&self) -> bool {
        (self.c > 0.0) & (self.b < 0.0) & (self.disc >= 0.0)
    }

    /// The distance to the first intersection (meaningful when [`CircleTerms::hits`]).
    #[inline(always)]
    pub(crate) fn t(&self) -> f64 {
        (-self.b - self.disc.sqrt()) / self.a
    }
}
