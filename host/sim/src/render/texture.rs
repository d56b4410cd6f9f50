//! Procedural textures, so that motion produces events wherever a real camera would: bark on the
//! trees (per-tree brightness, vertical streaks), a mottled ground and a sky with a gradient and
//! clouds. Seeded value noise: the same seed gives the same world.
//!
//! Every surface is `offset + gain · fbm(u, v, seed)` for a per-pixel [`Texel`], so a row of pixels,
//! whatever each one hit, is shaded in one pass over lanes ([`TexelRow::shade`], AVX2 when the CPU has
//! it): 32-bit integer hashing and `f32` arithmetic, the same operations in the same order as the
//! one-pixel [`Texel::intensity`], so the same bytes either way.

use super::fan::pseudo_angle;
use super::scene::{Hit, Scene};

/// Lattice hash in [0, 1): a 32-bit multiply-xorshift mix of the lattice point and the seed.
#[inline(always)]
fn hash(x: i32, y: i32, seed: u32) -> f32 {
    let mut h = seed ^ (x as u32).wrapping_mul(0x9E37_79B1) ^ (y as u32).wrapping_mul(0x85EB_CA77);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Smooth value noise in [0, 1] on the unit lattice.
#[inline(always)]
fn noise(x: f32, y: f32, seed: u32) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i32, fy as i32);
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (h00, h10) = (hash(ix, iy, seed), hash(ix.wrapping_add(1), iy, seed));
    let (h01, h11) = (hash(ix, iy.wrapping_add(1), seed), hash(ix.wrapping_add(1), iy.wrapping_add(1), seed));
    let a = h00 + (h10 - h00) * sx;
    let b = h01 + (h11 - h01) * sx;
    a + (b - a) * sy
}

/// Two octaves of value noise, in [0, 1].
#[inline(always)]
fn fbm(x: f32, y: f32, seed: u32) -> f32 {
    0.65 * noise(x, y, seed) + 0.35 * noise(2.03 * x, 2.03 * y, seed ^ 1)
}

/// What one pixel shows: `offset + gain · fbm(u, v, seed)`, clamped to [0, 1].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Texel {
    /// Texture coordinate along the surface (bark: around the trunk; ground: world x; sky: x), lattice units.
    pub u: f32,
    /// Texture coordinate across it (bark: height; ground: world y; sky: y), lattice units.
    pub v: f32,
    /// Seed of the surface's noise.
    pub seed: u32,
    /// Intensity with zero noise.
    pub offset: f32,
    /// Intensity per unit of noise.
    pub gain: f32,
}

impl Texel {
    /// The texel seen along the unit ray `o + t·d` that hit `hit`.
    #[inline]
    pub fn of_hit(scene: &Scene, o: [f64; 3], d: [f64; 3], hit: &Hit) -> Self {
        let seed = scene.texture_seed as u32 ^ (scene.texture_seed >> 32) as u32;
        let f = scene.texture_scale;
        match *hit {
            Hit::Tree { t, index } => {
                let tree = &scene.trees()[index as usize];
                let (px, py, pz) = (o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]);
                let arc_m = pseudo_angle(px - tree.x_m, py - tree.y_m) * core::f64::consts::FRAC_PI_2 * tree.radius_m;
                let base = 0.2 + 0.25 * hash(index as i32, 7, seed);
                Self {
                    u: (arc_m * 8.0 * f) as f32,
                    v: (pz * 1.2 * f) as f32,
                    seed: seed ^ 0xB4,
                    offset: 0.55 * base,
                    gain: 0.9 * base,
                }
            }
            Hit::Ground { t } => {
                let (px, py) = (o[0] + t * d[0], o[1] + t * d[1]);
                Self { u: (px * 0.7 * f) as f32, v: (py * 0.7 * f) as f32, seed: seed ^ 0x6D, offset: 0.12, gain: 0.3 }
            }
            Hit::Sky => {
                let up = d[2].max(0.0);
                let k = 1.5 / (up + 0.15);
                Self {
                    u: (d[0] * k) as f32,
                    v: (d[1] * k) as f32,
                    seed: seed ^ 0xC1,
                    offset: (0.55 + 0.3 * up) as f32,
                    gain: 0.15,
                }
            }
        }
    }

    /// The intensity of this texel, in [0, 1].
    #[inline(always)]
    pub fn intensity(&self) -> f32 {
        (self.offset + self.gain * fbm(self.u, self.v, self.seed)).clamp(0.0, 1.0)
    }
}

/// The texels of a row of pixels, one slice per field (so that shading runs in lanes).
#[derive(Clone, Debug, Default)]
pub struct TexelRow {
    u: Vec<f32>,
    v: Vec<f32>,
    seed: Vec<u32>,
    offset: Vec<f32>,
    gain: Vec<f32>,
}

impl TexelRow {
    /// A row of `len` default texels.
    pub fn new(len: usize) -> Self {
        Self { u: vec![0.0; len], v: vec![0.0; len], seed: vec![0; len], offset: vec![0.0; len], gain: vec![0.0; len] }
    }

    /// Sets texel `i`.
    #[inline]
    pub fn set(&mut self, i: usize, t: Texel) {
        (self.u[i], self.v[i], self.seed[i], self.offset[i], self.gain[i]) = (t.u, t.v, t.seed, t.offset, t.gain);
    }

    /// `out[i]` = the intensity of texel `i`, in lanes (AVX2 when the CPU has it).
    pub fn shade(&self, out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.shade_avx2(out) };
            return;
        }
        self.shade_generic(out);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn shade_avx2(&self, out: &mut [f32]) {
        self.shade_generic(out);
    }

    #[inline(always)]
    fn shade_generic(&self, out: &mut [f32]) {
        let n = out.len().min(self.u.len());
        let (u, v, seed, offset, gain) =
            (&self.u[..n], &self.v[..n], &self.seed[..n], &self.offset[..n], &self.gain[..n]);
        for i in 0..n {
            out[i] = Texel { u: u[i], v: v[i], seed: seed[i], offset: offset[i], gain: gain[i] }.intensity();
        }
    }
}
