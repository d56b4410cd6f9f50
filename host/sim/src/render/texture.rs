//! Procedural textures, so that motion produces events wherever a real camera would: bark on the
//! trees (per-tree brightness, vertical streaks), a mottled ground and a sky with a gradient and
//! clouds. Seeded value noise: the same seed gives the same world.

use super::scene::{Hit, Scene};

/// Lattice hash in [0, 1): one multiply-xorshift round, enough for texture noise.
fn hash(x: i64, y: i64, seed: u64) -> f64 {
    let mut h = seed ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h = (h ^ (h >> 32)).wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 29;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// A monotonic stand-in for the angle of `(x, y)` around the origin, in [0, 4) (quarter turns),
/// without trigonometry: continuous around the circle, so a texture coordinate built on it stays
/// attached to the surface.
fn pseudo_angle(x: f64, y: f64) -> f64 {
    let s = x.abs() + y.abs();
    if s == 0.0 {
        return 0.0;
    }
    let p = y / s; // in [-1, 1]
    if x >= 0.0 { if p >= 0.0 { p } else { 4.0 + p } } else { 2.0 - p }
}

/// `⌊x⌋` as an integer without a libm call (the x86-64 baseline has no rounding instruction).
#[inline(always)]
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    t.saturating_sub(i64::from(x < t as f64))
}

/// Smooth value noise in [0, 1] on the unit lattice.
fn noise(x: f64, y: f64, seed: u64) -> f64 {
    let (ix, iy) = (floor_i64(x), floor_i64(y));
    let (fx, fy) = (ix as f64, iy as f64);
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hash(ix, iy, seed) + (hash(ix + 1, iy, seed) - hash(ix, iy, seed)) * sx;
    let b = hash(ix, iy + 1, seed) + (hash(ix + 1, iy + 1, seed) - hash(ix, iy + 1, seed)) * sx;
    a + (b - a) * sy
}

fn fbm(x: f64, y: f64, seed: u64) -> f64 {
    0.65 * noise(x, y, seed) + 0.35 * noise(2.03 * x, 2.03 * y, seed ^ 1)
}

/// Intensity in [0, 1] seen along the unit ray `o + t·d` that hit `hit`.
pub fn shade(scene: &Scene, o: [f64; 3], d: [f64; 3], hit: &Hit) -> f32 {
    let (seed, f) = (scene.texture_seed, scene.texture_scale);
    let v = match *hit {
        Hit::Tree { t, index } => {
            let tree = &scene.trees()[index as usize];
            let (px, py, pz) = (o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]);
            let arc_m = pseudo_angle(px - tree.x_m, py - tree.y_m) * core::f64::consts::FRAC_PI_2 * tree.radius_m;
            let base = 0.2 + 0.25 * hash(i64::from(index), 7, seed);
            let bark = fbm(arc_m * 8.0 * f, pz * 1.2 * f, seed ^ 0xB4);
            base * (0.55 + 0.9 * bark)
        }
        Hit::Ground { t } => {
            let (px, py) = (o[0] + t * d[0], o[1] + t * d[1]);
            0.12 + 0.3 * fbm(px * 0.7 * f, py * 0.7 * f, seed ^ 0x6D)
        }
        Hit::Sky => {
            let up = d[2].max(0.0);
            let k = 1.0 / (up + 0.15);
            let cloud = fbm(d[0] * k * 1.5, d[1] * k * 1.5, seed ^ 0xC1);
            0.55 + 0.3 * up + 0.15 * cloud
        }
    };
    v.clamp(0.0, 1.0) as f32
}
