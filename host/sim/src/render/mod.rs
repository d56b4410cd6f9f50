//! The camera renderer: grayscale intensity of the forest by ray casting, for event generation.
//!
//! A pinhole camera ([`camera::Camera`]) rigidly mounted on the quadrotor casts one ray per pixel.
//! Trees are textured cylinders from the ground to the world's ceiling; which one a ray meets first
//! depends only on its horizontal direction, looked up in a per-frame azimuth index of the trees
//! ([`fan::AzimuthFan`], checked against a 2-D grid traversal, [`scene::Scene::cast`]); the ground is a textured plane at z = 0; the rest is sky with a
//! gradient and clouds ([`texture`]). Everything is a pure function of the scene, the pose and the
//! seed of the textures, so the same inputs give the same bytes, whatever the thread count.

pub mod camera;
pub mod distance_bands;
pub mod fan;
pub mod scene;
pub mod texture;

use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;

use crate::dynamics::QuadState;
use camera::{Camera, RayRow};
use fan::{AzimuthFan, RowCast};
use scene::{Hit, Scene};
use texture::TexelRow;

/// Pixels that go through the pipeline's passes together: enough to amortise each pass's set-up,
/// few enough that their scratch (≈ 90 B a pixel) stays in the L1 and L2 caches.
const RUN_PX: usize = 640;

/// `x` (an integer-valued f32 of magnitude below 2²²) as an i32, by the float's bits: unlike `as`,
/// whose saturation the compiler cannot do in lanes, this runs in lanes. Values outside that range
/// (and NaN) give some integer, never undefined behaviour.
#[inline(always)]
pub(crate) fn integral_f32_to_i32(x: f32) -> i32 {
    const SHIFT: f32 = 12_582_912.0; // 1.5 · 2²³: the sum's low mantissa bits are the integer
    ((x + SHIFT).to_bits() as i32).wrapping_sub(SHIFT.to_bits() as i32)
}

/// Frames rendered by this process so far (all threads), so a stage can prove it rendered none.
static FRAMES_RENDERED: AtomicU64 = AtomicU64::new(0);

/// Frames [`render`] has produced in this process.
pub fn frames_rendered() -> u64 {
    FRAMES_RENDERED.load(Ordering::Relaxed)
}

/// Renders `quad`'s camera view of `scene` into `intensity` (row-major, `width × height`, values in
/// [0, 1]) and, when given, the depth along each ray (m; `f32::INFINITY` for sky) into `depth_m`.
///
/// Row by row, in runs of [`RUN_PX`] pixels: the rays in lanes, each ray's first hit from the frame's [`AzimuthFan`], then the
/// texels shaded in lanes.
pub fn render(
    camera: &Camera,
    scene: &Scene,
    quad: &QuadState<f64>,
    intensity: &mut [f32],
    depth_m: Option<&mut [f32]>,
) {
    FRAMES_RENDERED.fetch_add(1, Ordering::Relaxed);
    let (origin, rot) = camera.pose(quad);
    let fan = AzimuthFan::new(scene, origin);
    let w = camera.width;
    let depth_rows = depth_m.map(|d| d.par_chunks_mut(w));
    let rows = intensity.par_chunks_mut(w).enumerate();
    let scratch = || (RayRow::new(RUN_PX), RowCast::new(RUN_PX), TexelRow::new(RUN_PX));
    let row = |(rays, cast, texels): &mut (RayRow, RowCast, TexelRow),
               v: usize,
               out: &mut [f32],
               mut depth: Option<&mut [f32]>| {
        for u0 in (0..w).step_by(RUN_PX) {
            let columns = u0..(u0 + RUN_PX).min(w);
            rays.fill(camera, &rot, v, columns.clone());
            fan.nearest_row(scene, origin, rays, cast);
            texels.fill(scene, origin, rays, cast);
            texels.shade(&mut out[columns.clone()]);
            if let Some(d) = depth.as_deref_mut() {
                d[columns.clone()].copy_from_slice(&texels.depth_m[..columns.len()]);
            }
        }
    };
    match depth_rows {
        Some(depth) => rows.zip(depth).for_each_init(scratch, |s, ((v, out), d)| row(s, v, out, Some(d))),
        None => rows.for_each_init(scratch, |s, (v, out)| row(s, v, out, None)),
    }
}

/// The reference for [`render`]: the same frame one pixel at a time, each ray walked through the
/// scene's grid ([`Scene::cast`]) and shaded alone, on the calling thread. [`render`] gives the same
/// bits; this is what its tests and `evpilot bench render` compare it with.
pub fn render_per_pixel(
    camera: &Camera,
    scene: &Scene,
    quad: &QuadState<f64>,
    intensity: &mut [f32],
    mut depth_m: Option<&mut [f32]>,
) {
    let (origin, rot) = camera.pose(quad);
    for (i, px) in intensity.iter_mut().enumerate().take(camera.width * camera.height) {
        let dir = camera.ray_world(&rot, i % camera.width, i / camera.width);
        let hit = scene.cast(origin, dir);
        *px = texture::Texel::of_hit(scene, origin, dir, &hit).intensity();
        if let Some(d) = depth_m.as_deref_mut() {
            d[i] = hit.distance_m() as f32;
        }
    }
}

/// The pose a fraction `s ∈ [0, 1]` of the way from `a` to `b` (position lerp, attitude nlerp), for
/// rendering several frames inside one control step.
pub fn pose_between(a: &QuadState<f64>, b: &QuadState<f64>, s: f64) -> QuadState<f64> {
    let lerp = |x: f64, y: f64| x + (y - x) * s;
    let (qa, mut qb) = (a.att_world_body, b.att_world_body);
    if qa.w * qb.w + qa.x * qb.x + qa.y * qb.y + qa.z * qb.z < 0.0 {
        qb = crate::math::Quat::new(-qb.w, -qb.x, -qb.y, -qb.z);
    }
    let q = crate::math::Quat::new(lerp(qa.w, qb.w), lerp(qa.x, qb.x), lerp(qa.y, qb.y), lerp(qa.z, qb.z)).normalized();
    let (pa, pb) = (a.pos_world_m, b.pos_world_m);
    QuadState {
        pos_world_m: crate::math::Vec3::new(lerp(pa.x, pb.x), lerp(pa.y, pb.y), lerp(pa.z, pb.z)),
        att_world_body: q,
        ..*b
    }
}

/// `k` poses equally spaced in time over a control step that started at `start` and went through
/// `substeps` (the states after each dynamics substep, equally spaced): pose `j` (1-based) is at
/// fraction `j / k` of the step, interpolated between the neighbouring substep states.
pub fn poses_in_step(start: &QuadState<f64>, substeps: &[QuadState<f64>], k: usize) -> Vec<QuadState<f64>> {
    let n = substeps.len();
    (1..=k)
        .map(|j| {
            let x = j as f64 / k as f64 * n as f64; // position in substep units, (0, n]
            let i = (x.ceil() as usize).clamp(1, n.max(1));
            let a = if i == 1 { start } else { &substeps[i - 2] };
            match substeps.get(i - 1) {
                Some(b) => pose_between(a, b, x - (i - 1) as f64),
                None => *start,
            }
        })
        .collect()
}

impl Hit {
    /// Distance along the (unit) ray, m; infinite for sky.
    pub fn distance_m(&self) -> f64 {
        match *self {
            Hit::Tree { t, .. } | Hit::Ground { t } => t,
            Hit::Sky => f64::INFINITY,
        }
    }
}

#[cfg(test)]
mod tests;
