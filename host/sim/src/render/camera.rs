//! Pinhole camera rigidly mounted on the body: resolution, horizontal field of view, up-tilt and
//! mounting offset. Pixel rays are built in the camera frame (x right, y down, z forward) and rotated
//! into the body frame (FLU) and the world.

use core::ops::Range;

use crate::dynamics::QuadState;
use crate::math::Vec3;

/// Camera intrinsics and mounting.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// Focal length, px.
    pub focal_px: f64,
    /// Up-tilt of the optical axis above the body x axis, rad.
    pub tilt_up_rad: f64,
    /// Optical centre in the body frame, m.
    pub offset_body_m: [f64; 3],
}

impl Camera {
    /// A camera of `width × height` px with horizontal field of view `hfov_deg`.
    pub fn new(width: usize, height: usize, hfov_deg: f64, tilt_up_deg: f64, offset_body_m: [f64; 3]) -> Self {
        let focal_px = 0.5 * width as f64 / (0.5 * hfov_deg.to_radians()).tan();
        Self { width, height, focal_px, tilt_up_rad: tilt_up_deg.to_radians(), offset_body_m }
    }

    /// The DVXplorer Micro-like default: 640×480, 90° horizontal FOV, level, at the centre of mass.
    pub fn dvxplorer() -> Self {
        Self::new(640, 480, 90.0, 0.0, [0.0; 3])
    }

    /// Optical centre in the world and the camera → world rotation (rows: world x, y, z of the camera
    /// right, down and forward axes).
    pub fn pose(&self, quad: &QuadState<f64>) -> ([f64; 3], [[f64; 3]; 3]) {
        let q = quad.att_world_body;
        let (s, c) = self.tilt_up_rad.sin_cos();
        // Camera axes in the body frame (FLU): forward tilted up about body y, right = −y, down.
        let fwd_b = Vec3::new(c, 0.0, s);
        let right_b = Vec3::new(0.0, -1.0, 0.0);
        let down_b = Vec3::new(s, 0.0, -c);
        let [rw, dw, fw] = [right_b, down_b, fwd_b].map(|a| q.rotate(a));
        let o = quad.pos_world_m + q.rotate(Vec3::splat(self.offset_body_m));
        ([o.x, o.y, o.z], [[rw.x, dw.x, fw.x], [rw.y, dw.y, fw.y], [rw.z, dw.z, fw.z]])
    }

    /// World direction of the ray through the centre of pixel `(u, v)`, unit to within 1e-7.
    #[inline(always)]
    pub fn ray_world(&self, rot: &[[f64; 3]; 3], u: usize, v: usize) -> [f64; 3] {
        let per_px = 1.0 / self.focal_px;
        let x = (u as f64 + 0.5 - 0.5 * self.width as f64) * per_px;
        let y = (v as f64 + 0.5 - 0.5 * self.height as f64) * per_px;
        let d = [
            rot[0][0] * x + rot[0][1] * y + rot[0][2],
            rot[1][0] * x + rot[1][1] * y + rot[1][2],
            rot[2][0] * x + rot[2][1] * y + rot[2][2],
        ];
        // The norm in f32 (4× cheaper in lanes): unit to 1e-7, far below what a pixel resolves.
        let inv_n = f64::from(1.0 / ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) as f32).sqrt());
        [d[0] * inv_n, d[1] * inv_n, d[2] * inv_n]
    }
}

/// The unit world rays of a run of pixels in one image row, one slice per axis (so that they are
/// built in lanes).
#[derive(Clone, Debug, Default)]
pub struct RayRow {
    /// Rays filled by the last [`RayRow::fill`].
    pub len: usize,
    /// World x components.
    pub x: Vec<f64>,
    /// World y components.
    pub y: Vec<f64>,
    /// World z components.
    pub z: Vec<f64>,
}

impl RayRow {
    /// Room for runs of up to `capacity` rays.
    pub fn new(capacity: usize) -> Self {
        Self { len: 0, x: vec![0.0; capacity], y: vec![0.0; capacity], z: vec![0.0; capacity] }
    }

    /// The rays of pixels `columns` (at most the capacity) of row `v` of `camera` under the camera →
    /// world rotation `rot`, each bit for bit [`Camera::ray_world`], in lanes (AVX2 when the CPU has
    /// it).
    pub fn fill(&mut self, camera: &Camera, rot: &[[f64; 3]; 3], v: usize, columns: Range<usize>) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.fill_avx2(camera, rot, v, columns) };
            return;
        }
        self.fill_generic(camera, rot, v, columns);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn fill_avx2(&mut self, camera: &Camera, rot: &[[f64; 3]; 3], v: usize, columns: Range<usize>) {
        self.fill_generic(camera, rot, v, columns);
    }

    #[inline(always)]
    fn fill_generic(&mut self, camera: &Camera, rot: &[[f64; 3]; 3], v: usize, columns: Range<usize>) {
        let n = columns.len().min(self.x.len()).min(self.y.len()).min(self.z.len());
        self.len = n;
        let (xs, ys, zs) = (&mut self.x[..n], &mut self.y[..n], &mut self.z[..n]);
        for i in 0..n {
            [xs[i], ys[i], zs[i]] = camera.ray_world(rot, columns.start + i, v);
        }
    }
}
