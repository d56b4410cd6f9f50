//! Procedural textures, so that motion produces events wherever a real camera would: bark on the
//! trees (per-tree brightness, vertical streaks), a mottled ground and a sky with a gradient and
//! clouds. Seeded value noise: the same seed gives the same world.
//!
//! Every surface is `offset + gain · fbm(u, v, seed)` for a per-pixel [`Texel`], so a row of pixels,
//! whatever each one hit, is shaded in one pass over lanes ([`TexelRow::shade`], AVX2 when the CPU has
//! it): 32-bit integer hashing and `f32` arithmetic, the same operations in the same order as the
//! one-pixel [`Texel::intensity`], so the same bytes either way.

use super::camera::RayRow;
use super::fan::pseudo_angle;
use super::fan::{NO_TREE, RowCast};
use super::integral_f32_to_i32;
use super::scene::{CircleTerms, Hit, Scene};

/// Lattice hash in [0, 1) of the point whose coordinates were premixed by [`MIX_X`] and [`MIX_Y`]:
/// one 32-bit multiply-xorshift round (enough for texture noise: no lattice pattern shows).
#[inline(always)]
fn hash(mixed_x: u32, mixed_y: u32, seed: u32) -> f32 {
    let mut h = seed ^ mixed_x ^ mixed_y;
    h ^= h >> 16;
    h = h.wrapping_mul(0x7FEB_352D);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Multiplier that mixes the lattice x coordinate into the hash.
const MIX_X: u32 = 0x9E37_79B1;
/// Multiplier that mixes the lattice y coordinate into the hash.
const MIX_Y: u32 = 0x85EB_CA77;

/// Smooth value noise in [0, 1] on the unit lattice. The next lattice line's mix is the previous
/// one's plus the multiplier (the same bits as multiplying it again).
#[inline(always)]
fn noise(x: f32, y: f32, seed: u32) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (integral_f32_to_i32(fx) as u32, integral_f32_to_i32(fy) as u32);
    let (mx0, my0) = (ix.wrapping_mul(MIX_X), iy.wrapping_mul(MIX_Y));
    let (mx1, my1) = (mx0.wrapping_add(MIX_X), my0.wrapping_add(MIX_Y));
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (h00, h10) = (hash(mx0, my0, seed), hash(mx1, my0, seed));
    let (h01, h11) = (hash(mx0, my1, seed), hash(mx1, my1, seed));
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
        let seed = surface_seed(scene);
        match *hit {
            Hit::Tree { t, index } => {
                let tree = &scene.trees()[index as usize];
                Self::bark(scene, seed, o, d, t, [tree.x_m, tree.y_m, tree.radius_m], index)
            }
            Hit::Ground { t } => Self::ground(scene, seed, o, d, t),
            Hit::Sky => Self::sky(seed, d),
        }
    }

    /// Bark of tree `index` (centre x, y and radius `tree`, m) where the ray meets it at `t`.
    #[inline(always)]
    fn bark(scene: &Scene, seed: u32, o: [f64; 3], d: [f64; 3], t: f64, tree: [f64; 3], index: u32) -> Self {
        let f = scene.texture_scale;
        let (px, py, pz) = (o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]);
        // Around the trunk in f32 (a texture coordinate: 1e-7 of a turn is plenty).
        let turns = pseudo_angle((px - tree[0]) as f32, (py - tree[1]) as f32);
        let arc_m = turns * core::f32::consts::FRAC_PI_2 * tree[2] as f32;
        let base = 0.2 + 0.25 * hash(index.wrapping_mul(MIX_X), 7u32.wrapping_mul(MIX_Y), seed);
        Self {
            u: arc_m * (8.0 * f) as f32,
            v: (pz * 1.2 * f) as f32,
            seed: seed ^ 0xB4,
            offset: 0.55 * base,
            gain: 0.9 * base,
        }
    }

    /// Ground where the ray meets it at `t`.
    #[inline(always)]
    fn ground(scene: &Scene, seed: u32, o: [f64; 3], d: [f64; 3], t: f64) -> Self {
        let f = scene.texture_scale;
        let (px, py) = (o[0] + t * d[0], o[1] + t * d[1]);
        Self { u: (px * 0.7 * f) as f32, v: (py * 0.7 * f) as f32, seed: seed ^ 0x6D, offset: 0.12, gain: 0.3 }
    }

    /// Sky in the direction `d`.
    #[inline(always)]
    fn sky(seed: u32, d: [f64; 3]) -> Self {
        let up = (d[2] as f32).max(0.0);
        let k = 1.5 / (up + 0.15);
        Self { u: d[0] as f32 * k, v: d[1] as f32 * k, seed: seed ^ 0xC1, offset: 0.55 + 0.3 * up, gain: 0.15 }
    }

    /// The intensity of this texel, in [0, 1].
    #[inline(always)]
    pub fn intensity(&self) -> f32 {
        (self.offset + self.gain * fbm(self.u, self.v, self.seed)).clamp(0.0, 1.0)
    }
}

/// `a` where `c`, else `b`, by bit masks (a lane blend, never a branch).
#[inline(always)]
fn blend(c: bool, a: u32, b: u32) -> u32 {
    let mask = u32::from(c).wrapping_neg();
    (a & mask) | (b & !mask)
}

/// The scene's texture seed folded to the 32 bits the hash takes.
fn surface_seed(scene: &Scene) -> u32 {
    scene.texture_seed as u32 ^ (scene.texture_seed >> 32) as u32
}

/// The texels of a row of pixels, one slice per field (so that shading runs in lanes).
#[derive(Clone, Debug, Default)]
pub struct TexelRow {
    u: Vec<f32>,
    v: Vec<f32>,
    seed: Vec<u32>,
    offset: Vec<f32>,
    gain: Vec<f32>,
    /// Distance along each ray to what it shows, m (infinite for sky).
    pub depth_m: Vec<f32>,
}

impl TexelRow {
    /// A row of `len` default texels.
    pub fn new(len: usize) -> Self {
        Self {
            u: vec![0.0; len],
            v: vec![0.0; len],
            seed: vec![0; len],
            offset: vec![0.0; len],
            gain: vec![0.0; len],
            depth_m: vec![0.0; len],
        }
    }

    /// The texels (and depths) of the row of unit rays `rays` from `o`, whose nearest trees are in
    /// `cast`: each bit for bit [`Texel::of_hit`] of what [`Scene::cast`] finds, in lanes (AVX2
    /// when the CPU has it): every surface is computed and the one hit selected.
    pub fn fill(&mut self, scene: &Scene, o: [f64; 3], rays: &RayRow, cast: &RowCast) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.fill_avx2(scene, o, rays, cast) };
            return;
        }
        self.fill_generic(scene, o, rays, cast);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn fill_avx2(&mut self, scene: &Scene, o: [f64; 3], rays: &RayRow, cast: &RowCast) {
        self.fill_generic(scene, o, rays, cast);
    }

    #[inline(always)]
    fn fill_generic(&mut self, scene: &Scene, o: [f64; 3], rays: &RayRow, cast: &RowCast) {
        let seed = surface_seed(scene);
        let n = rays.len.min(self.u.len()).min(rays.x.len()).min(cast.tree.len());
        // Every slice cut to `n`, so the loop has no bounds checks and runs in lanes.
        let (dx, dy, dz) = (&rays.x[..n], &rays.y[..n], &rays.z[..n]);
        let (index, tx, ty, tr) = (&cast.tree[..n], &cast.tree_x_m[..n], &cast.tree_y_m[..n], &cast.tree_radius_m[..n]);
        let (t_ground, t_max) = (&cast.t_ground[..n], &cast.t_max[..n]);
        let (u, v, seeds) = (&mut self.u[..n], &mut self.v[..n], &mut self.seed[..n]);
        let (offset, gain, depth) = (&mut self.offset[..n], &mut self.gain[..n], &mut self.depth_m[..n]);
        for i in 0..n {
            let d = [dx[i], dy[i], dz[i]];
            let tree = [tx[i], ty[i], tr[i]];
            let terms = CircleTerms::new(o, d, tree[0], tree[1], tree[2]);
            let t_tree = terms.t();
            let on_tree = (index[i] != NO_TREE) & terms.hits() & (t_tree < t_max[i]);
            let on_ground = t_ground[i] <= scene.max_range_m;
            let bark = Texel::bark(scene, seed, o, d, t_tree, tree, index[i]);
            let (ground, sky) = (Texel::ground(scene, seed, o, d, t_ground[i]), Texel::sky(seed, d));
            // Field by field with bit masks, so that the choice compiles to lane blends, not branches.
            let pick = |b: u32, g: u32, s: u32| blend(on_tree, b, blend(on_ground, g, s));
            let pick_f = |b: f32, g: f32, s: f32| f32::from_bits(pick(b.to_bits(), g.to_bits(), s.to_bits()));
            u[i] = pick_f(bark.u, ground.u, sky.u);
            v[i] = pick_f(bark.v, ground.v, sky.v);
            offset[i] = pick_f(bark.offset, ground.offset, sky.offset);
            gain[i] = pick_f(bark.gain, ground.gain, sky.gain);
            seeds[i] = pick(bark.seed, ground.seed, sky.seed);
            depth[i] = pick_f(t_tree as f32, t_ground[i] as f32, f32::INFINITY);
        }
    }

    /// Sets texel `i`.
    #[cfg(test)]
    pub(crate) fn set(&mut self, i: usize, t: Texel) {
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
