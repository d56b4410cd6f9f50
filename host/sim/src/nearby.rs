//! The trees near one quadrotor, cached between control steps.
//!
//! A [`NearbyTrees`] holds a copy of every tree whose centre lies in a box around the quadrotor and is
//! refilled from the forest's grid only when the region a step needs (the distance map's field of
//! view, the collision test's path) leaves that box. A vectorised step then reads a short contiguous
//! list per env instead of grid rows scattered over a forest that the other envs' steps have evicted
//! from the caches.
//!
//! The copies keep the grid's storage order (row-major by cell), the order in which a grid query
//! visits trees, so anything summed over the trees a query keeps (the obstacle summary of the
//! distance map) is bit-identical to the same query on the grid.

use crate::forest::{Forest, Tree};

/// An axis-aligned box in the horizontal plane (world, m), closed; empty when a min exceeds its max.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoxXy {
    /// Lower corner `[x, y]`, m.
    pub min_m: [f64; 2],
    /// Upper corner `[x, y]`, m.
    pub max_m: [f64; 2],
}

impl BoxXy {
    /// The box grown by `by_m` on every side.
    pub fn grown(self, by_m: f64) -> BoxXy {
        BoxXy {
            min_m: [self.min_m[0] - by_m, self.min_m[1] - by_m],
            max_m: [self.max_m[0] + by_m, self.max_m[1] + by_m],
        }
    }

    /// The smallest box holding both.
    pub fn union(self, other: BoxXy) -> BoxXy {
        BoxXy {
            min_m: [self.min_m[0].min(other.min_m[0]), self.min_m[1].min(other.min_m[1])],
            max_m: [self.max_m[0].max(other.max_m[0]), self.max_m[1].max(other.max_m[1])],
        }
    }

    /// Whether `other` lies inside this box (false when either holds a NaN).
    pub fn contains(&self, other: &BoxXy) -> bool {
        (other.min_m[0] >= self.min_m[0])
            & (other.min_m[1] >= self.min_m[1])
            & (other.max_m[0] <= self.max_m[0])
            & (other.max_m[1] <= self.max_m[1])
    }

    /// Whether the point `xy_m` lies in the box.
    pub fn holds(&self, xy_m: [f64; 2]) -> bool {
        (xy_m[0] >= self.min_m[0])
            & (xy_m[0] <= self.max_m[0])
            & (xy_m[1] >= self.min_m[1])
            & (xy_m[1] <= self.max_m[1])
    }
}

/// Copies of the trees of one forest whose centres lie in a box (see the module docs).
#[derive(Clone, Debug)]
pub struct NearbyTrees {
    /// Every tree of the forest whose centre lies in this box is in `trees`; empty after [`NearbyTrees::clear`].
    covered: BoxXy,
    /// The trees, in the grid's storage order.
    trees: Vec<Tree>,
    /// Refills from the grid since this cache was made.
    refills: u64,
}

impl Default for NearbyTrees {
    fn default() -> Self {
        NearbyTrees {
            covered: BoxXy { min_m: [f64::INFINITY; 2], max_m: [f64::NEG_INFINITY; 2] },
            trees: Vec::new(),
            refills: 0,
        }
    }
}

impl NearbyTrees {
    /// Forgets the cached trees (call it when the forest changes); keeps the buffer and the count of refills.
    pub fn clear(&mut self) {
        self.covered = NearbyTrees::default().covered;
        self.trees.clear();
    }

    /// The cached trees: every tree of `forest` whose centre lies in `needed`, and possibly others
    /// nearby, in the grid's storage order. When `needed` is not covered, first refills the cache from
    /// the grid with `needed` grown by `margin_m`, so that the next steps' boxes nearby hit the cache.
    /// The forest must be the one the cache was filled from since the last [`NearbyTrees::clear`].
    pub fn covering(&mut self, forest: &Forest, needed: BoxXy, margin_m: f64) -> &[Tree] {
        if !self.covered.contains(&needed) {
            let covered = needed.grown(margin_m);
            self.trees.clear();
            for row in forest.tree_rows_in_box(covered.min_m, covered.max_m) {
                self.trees.extend(row.iter().filter(|t| covered.holds([t.x_m, t.y_m])));
            }
            self.covered = covered;
            self.refills += 1;
        }
        &self.trees
    }

    /// The cached trees as they are (for inspection and benchmarks).
    pub fn trees(&self) -> &[Tree] {
        &self.trees
    }

    /// How many times [`NearbyTrees::covering`] refilled the cache from the grid.
    pub fn refills(&self) -> u64 {
        self.refills
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SensorConfig, WorldConfig};
    use crate::distance_map::DistanceSensor;
    use crate::forest;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::PI;

    /// Random walks with random yaw, jumps, a forest swapped mid-walk and trips outside the box: the
    /// cached trees give the grid's distance map, obstacle summary and collision result bit for bit.
    #[test]
    fn cached_trees_give_the_grid_results_bit_for_bit() {
        let world = WorldConfig { size_m: [60.0, 60.0], ..WorldConfig::default() };
        let configs = [
            SensorConfig::default(),
            SensorConfig { n_bins: 3, bin_width_deg: 100.0, max_range_m: 6.0 },
            SensorConfig { n_bins: 1, bin_width_deg: 360.0, max_range_m: 5.0 },
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut steps, mut collisions, mut counted) = (0, 0, 0);
        // Steps and refills with the widest margin.
        let (mut wide_steps, mut wide_refills) = (0_u64, 0);
        for scene in 0..30_u64 {
            let cfg = &configs[scene as usize % configs.len()];
            let sensor = DistanceSensor::new(cfg).unwrap();
            let margin_m = [0.0, 1.0, 3.0][scene as usize % 3];
            let density = rng.random_range(0.03..0.2);
            let mut f = Forest::generate(&world, density, [0.0, 0.0], &mut ChaCha8Rng::seed_from_u64(scene));
            let mut nearby = NearbyTrees::default();
            let mut p: [f64; 3] = [rng.random_range(0.0..60.0), rng.random_range(0.0..60.0), 1.0];
            let mut yaw_rad: f64 = rng.random_range(-PI..PI);
            let (mut cached_bins, mut grid_bins) = (vec![0.0; cfg.n_bins], vec![0.0; cfg.n_bins]);
            for step in 0..400 {
                if step == 200 {
                    f.regenerate(&world, density, [0.0, 0.0], &mut ChaCha8Rng::seed_from_u64(scene + 100));
                    nearby.clear();
                }
                let prev = p;
                let reach_m = if rng.random_bool(0.02) { 8.0 } else { 0.3 };
                for xy in &mut p[..2] {
                    *xy = (*xy + rng.random_range(-reach_m..reach_m)).clamp(-5.0, 65.0);
                }
                yaw_rad += rng.random_range(-0.1..0.1);
                let heading_xy = [yaw_rad.cos(), yaw_rad.sin()];
                let (sphere_m, max_r_m) = (0.2, f.max_tree_radius_m());
                let needed = forest::sweep_box(prev, p, sphere_m + max_r_m)
                    .union(sensor.tree_centre_box(p[0], p[1], heading_xy, max_r_m));
                let refills_before = nearby.refills();
                nearby.covering(&f, needed, margin_m);
                if margin_m == 3.0 {
                    (wide_steps, wide_refills) = (wide_steps + 1, wide_refills + nearby.refills() - refills_before);
                }
                let trees = nearby.covering(&f, needed, margin_m);
                let cached = sensor.scan_trees_towards(trees, p[0], p[1], heading_xy, &mut cached_bins).unwrap();
                let grid = sensor.scan_towards(&f, p[0], p[1], heading_xy, &mut grid_bins).unwrap();
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&cached_bins), bits(&grid_bins), "scene {scene}, step {step}");
                assert_eq!(cached.count, grid.count, "scene {scene}, step {step}");
                assert_eq!(cached.proximity_sum.to_bits(), grid.proximity_sum.to_bits(), "scene {scene}, step {step}");
                let hit = forest::sweep_hits(trees, prev, p, sphere_m);
                assert_eq!(hit, f.sweep_hits_tree(prev, p, sphere_m), "scene {scene}, step {step}");
                (steps, collisions, counted) = (steps + 1, collisions + usize::from(hit), counted + grid.count);
            }
        }
        assert!(collisions > 100 && counted > 10_000, "too few collisions ({collisions}) or trees in view ({counted})");
        // The cache is reused: with a 3 m margin most steps need no refill.
        assert!(wide_refills < wide_steps / 5, "{wide_refills} refills in {wide_steps} steps");
    }

    #[test]
    fn a_cleared_cache_covers_nothing_and_a_nan_box_holds_no_trees() {
        let world = WorldConfig::default();
        let f = Forest::generate(&world, 0.05, [0.0, 0.0], &mut ChaCha8Rng::seed_from_u64(3));
        let mut nearby = NearbyTrees::default();
        let all = BoxXy { min_m: [-1.0, -1.0], max_m: [101.0, 101.0] };
        assert_eq!(nearby.covering(&f, all, 0.0).len(), f.trees().len());
        nearby.clear();
        assert!(nearby.trees().is_empty() && !nearby.covered.contains(&all));
        let nan = BoxXy { min_m: [f64::NAN, 0.0], max_m: [f64::NAN, 1.0] };
        assert!(nearby.covering(&f, nan, 1.0).is_empty());
    }
}
