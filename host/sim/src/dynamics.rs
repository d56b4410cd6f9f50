//! Quadrotor rigid-body dynamics with rotor lag and a body-rate controller, as Flightmare does it.
//!
//! Per control step of `control_dt_s` the model runs `n_substeps` substeps of `h ≤ max_substep_s`; each
//! substep (Flightmare `Quadrotor::run` order):
//! 1. the body-rate P controller turns the CTBR command into desired rotor thrusts:
//!    `τ_des = J·K·(ω_cmd − ω) + ω × Jω`, `[F; τ] → f = B⁻¹ [m·c; τ_des]`, clamped to the motor range;
//! 2. rotor speeds follow the desired speeds with a first-order lag, exact over `h`:
//!    `w ← e^{−h/τ}·w + (1 − e^{−h/τ})·w_des`, clamped to `[w_min, w_max]`;
//! 3. RK4 integrates position, attitude quaternion (renormalised), velocity and body rates over `h`
//!    with the rotor thrusts held constant; optional body drag `cd1·v_B + cd3·v_B³ − [0, 0, cdz_h·(vx²+vy²)]`.
//!
//! Frames: world ENU-like (x, y horizontal, z up, gravity along −z); body FLU (x forward, z up along
//! the thrust). All functions are generic over [`Real`] so the same code runs on `f64` and on lanes.

use crate::config::{DynamicsConfig, QuadConfig};
use crate::error::ConfigError;
use crate::math::{F64x4, Quat, Real, Vec3};
use evpilot_core::ActionScaling;

/// Thrust of one rotor at speed `omega_rad_s` for the thrust map `[t0, t1, t2]`, N.
pub fn thrust_of_omega(map: &[f64; 3], omega_rad_s: f64) -> f64 {
    map[0] * omega_rad_s * omega_rad_s + map[1] * omega_rad_s + map[2]
}

/// Kinematic and rotor state of one quadrotor (or of one lane vector of quadrotors).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct QuadState<T> {
    /// Position of the centre of mass in the world frame, m.
    pub pos_world_m: Vec3<T>,
    /// Attitude: rotation body → world.
    pub att_world_body: Quat<T>,
    /// Velocity in the world frame, m/s.
    pub vel_world_mps: Vec3<T>,
    /// Angular velocity in the body frame, rad/s.
    pub omega_body_rad_s: Vec3<T>,
    /// Rotor speeds, rad/s.
    pub motor_omega_rad_s: [T; 4],
}

impl QuadState<F64x4> {
    /// Lane `i` as a scalar state.
    pub fn lane(&self, i: usize) -> QuadState<f64> {
        let v = |v: &Vec3<F64x4>| Vec3::new(v.x.0[i], v.y.0[i], v.z.0[i]);
        let q = &self.att_world_body;
        QuadState {
            pos_world_m: v(&self.pos_world_m),
            att_world_body: Quat::new(q.w.0[i], q.x.0[i], q.y.0[i], q.z.0[i]),
            vel_world_mps: v(&self.vel_world_mps),
            omega_body_rad_s: v(&self.omega_body_rad_s),
            motor_omega_rad_s: self.motor_omega_rad_s.map(|w| w.0[i]),
        }
    }

    /// Overwrites lane `i` with the scalar state `x`.
    pub fn set_lane(&mut self, i: usize, x: &QuadState<f64>) {
        let set = |d: &mut Vec3<F64x4>, v: &Vec3<f64>| {
            d.x.0[i] = v.x;
            d.y.0[i] = v.y;
            d.z.0[i] = v.z;
        };
        set(&mut self.pos_world_m, &x.pos_world_m);
        set(&mut self.vel_world_mps, &x.vel_world_mps);
        set(&mut self.omega_body_rad_s, &x.omega_body_rad_s);
        let (q, p) = (&mut self.att_world_body, &x.att_world_body);
        q.w.0[i] = p.w;
        q.x.0[i] = p.x;
        q.y.0[i] = p.y;
        q.z.0[i] = p.z;
        for (m, w) in self.motor_omega_rad_s.iter_mut().zip(x.motor_omega_rad_s) {
            m.0[i] = w;
        }
    }
}

/// A collective-thrust + body-rate command in the dynamics' scalar type.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Ctbr<T> {
    /// Mass-normalised collective thrust, m/s².
    pub thrust_mps2: T,
    /// Commanded body rates, rad/s.
    pub rate_body_rad_s: Vec3<T>,
}

/// Time derivative of the rigid-body part of [`QuadState`].
#[derive(Clone, Copy, Debug)]
struct Deriv<T> {
    pos: Vec3<T>,
    att: Quat<T>,
    vel: Vec3<T>,
    omega: Vec3<T>,
}

/// Immutable quadrotor model: parameters and the constants derived from them.
#[derive(Clone, Debug, PartialEq)]
pub struct QuadModel {
    /// Mass, kg.
    pub mass_kg: f64,
    /// Diagonal inertia, kg·m².
    pub inertia_kg_m2: [f64; 3],
    /// Gravity, m/s² (acts along world −z).
    pub gravity_mps2: f64,
    /// Collision sphere radius, m.
    pub collision_radius_m: f64,
    /// The shared action scaling (from `evpilot-core`) of this platform.
    pub scaling: ActionScaling,
    /// Substeps per control step.
    pub n_substeps: usize,
    /// Substep length, s.
    pub substep_s: f64,
    /// Control period, s.
    pub control_dt_s: f64,
    inv_inertia: [f64; 3],
    /// `[(J_z − J_y)/J_x, (J_x − J_z)/J_y, (J_y − J_x)/J_z]`: the gyroscopic term per axis.
    gyro_coeff: [f64; 3],
    /// Rows of B: `[F, τx, τy, τz] = B · f` for rotor thrusts `f`.
    allocation: [[f64; 4]; 4],
    allocation_inv: [[f64; 4]; 4],
    thrust_map: [f64; 3],
    omega_min_rad_s: f64,
    omega_max_rad_s: f64,
    thrust_min_n: f64,
    thrust_max_n: f64,
    motor_keep: f64,
    rate_gain_per_s: [f64; 3],
    drag_linear: [f64; 3],
    drag_cubic: [f64; 3],
    drag_lift: f64,
    has_drag: bool,
}

impl QuadModel {
    /// Builds the model; fails if the rotor layout gives a singular allocation matrix.
    pub fn new(q: &QuadConfig, d: &DynamicsConfig) -> Result<Self, ConfigError> {
        let mut allocation = [[0.0; 4]; 4];
        for (i, ([x, y], sign)) in q.rotor_xy_m.into_iter().zip(q.rotor_yaw_sign).enumerate() {
            allocation[0][i] = 1.0;
            allocation[1][i] = y;
            allocation[2][i] = -x;
            allocation[3][i] = sign * q.kappa_nm_per_n;
        }
        let allocation_inv = invert4(&allocation).ok_or_else(|| {
            ConfigError::out_of_range(
                "sim.quad.rotor_xy_m",
                0.0,
                "a rotor layout (with rotor_yaw_sign, kappa_nm_per_n > 0) that can produce any torque",
            )
        })?;
        let n_substeps = (d.control_dt_s / d.max_substep_s - 1e-9).ceil().max(1.0) as usize;
        let substep_s = d.control_dt_s / n_substeps as f64;
        let thrust_max_n = thrust_of_omega(&q.thrust_map, q.motor_omega_max_rad_s);
        let scaling = ActionScaling::for_platform(
            q.mass_kg as f32,
            (4.0 * thrust_max_n) as f32,
            q.rate_max_rad_s.map(|r| r as f32),
        );
        Ok(Self {
            mass_kg: q.mass_kg,
            inertia_kg_m2: q.inertia_kg_m2,
            gravity_mps2: d.gravity_mps2,
            collision_radius_m: q.collision_radius_m,
            scaling,
            n_substeps,
            substep_s,
            control_dt_s: d.control_dt_s,
            inv_inertia: q.inertia_kg_m2.map(|j| 1.0 / j),
            gyro_coeff: {
                let [jx, jy, jz] = q.inertia_kg_m2;
                [(jz - jy) / jx, (jx - jz) / jy, (jy - jx) / jz]
            },
            allocation,
            allocation_inv,
            thrust_map: q.thrust_map,
            omega_min_rad_s: q.motor_omega_min_rad_s,
            omega_max_rad_s: q.motor_omega_max_rad_s,
            thrust_min_n: thrust_of_omega(&q.thrust_map, q.motor_omega_min_rad_s),
            thrust_max_n,
            motor_keep: (-substep_s / q.motor_tau_s).exp(),
            rate_gain_per_s: q.rate_gain_per_s,
            drag_linear: q.drag_linear_n_s_per_m,
            drag_cubic: q.drag_cubic_n_s3_per_m3,
            drag_lift: q.drag_lift_n_s2_per_m2,
            has_drag: q.drag_linear_n_s_per_m.iter().chain(&q.drag_cubic_n_s3_per_m3).any(|&c| c != 0.0)
                || q.drag_lift_n_s2_per_m2 != 0.0,
        })
    }

    /// Maximum thrust of one rotor, N.
    pub fn thrust_max_n(&self) -> f64 {
        self.thrust_max_n
    }

    /// Rotor speed that produces thrust `thrust_n` (inverse of the thrust map), rad/s.
    pub fn omega_of_thrust(&self, thrust_n: f64) -> f64 {
        self.omega_of_thrust_t(thrust_n)
    }

    /// A state at rest at `pos_world_m` with yaw `yaw_rad` and rotors at hover speed.
    pub fn hover_state(&self, pos_world_m: [f64; 3], yaw_rad: f64) -> QuadState<f64> {
        let w = self.omega_of_thrust(self.mass_kg * self.gravity_mps2 / 4.0);
        QuadState {
            pos_world_m: Vec3::splat(pos_world_m),
            att_world_body: Quat::from_yaw(yaw_rad),
            vel_world_mps: Vec3::default(),
            omega_body_rad_s: Vec3::default(),
            motor_omega_rad_s: [w; 4],
        }
    }

    /// [`QuadModel::step`] on lane vectors, compiled for AVX2 when the CPU has it. Results are bit
    /// for bit those of the scalar step: the same IEEE operations in the same order, no FMA contraction.
    pub fn step_lanes(&self, state: &mut QuadState<F64x4>, cmd: &Ctbr<F64x4>) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { self.step_lanes_avx2(state, cmd) };
            return;
        }
        self.step(state, cmd);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn step_lanes_avx2(&self, state: &mut QuadState<F64x4>, cmd: &Ctbr<F64x4>) {
        self.step(state, cmd);
    }

    /// Advances `state` by one control period under the command `cmd`.
    #[inline(always)]
    pub fn step<T: Real>(&self, state: &mut QuadState<T>, cmd: &Ctbr<T>) {
        for _ in 0..self.n_substeps {
            self.substep(state, cmd);
        }
    }

    /// [`QuadModel::step`] that also appends the state after every substep to `substeps` (for
    /// rendering camera frames along the trajectory inside the control period).
    pub fn step_recording(&self, state: &mut QuadState<f64>, cmd: &Ctbr<f64>, substeps: &mut Vec<QuadState<f64>>) {
        for _ in 0..self.n_substeps {
            self.substep(state, cmd);
            substeps.push(*state);
        }
    }

    /// One substep: rate controller, rotor lag, RK4 (see the module docs).
    #[inline(always)]
    pub fn substep<T: Real>(&self, state: &mut QuadState<T>, cmd: &Ctbr<T>) {
        let omega_des = self.rotor_setpoints_rad_s(state, cmd);
        self.substep_rotors(state, omega_des);
    }

    /// The rotor speeds the low-level controller (body-rate P controller and mixer) commands for `cmd`
    /// in `state`, within the motor range, rad/s.
    #[inline(always)]
    pub fn rotor_setpoints_rad_s<T: Real>(&self, state: &QuadState<T>, cmd: &Ctbr<T>) -> [T; 4] {
        let k = Vec3::splat(self.rate_gain_per_s);
        let alpha = k.hadamard(cmd.rate_body_rad_s - state.omega_body_rad_s);
        self.mix_rad_s(state, cmd.thrust_mps2, alpha)
    }

    /// The mixer and motor map: the rotor speeds, rad/s, that give the collective thrust acceleration
    /// `thrust_mps2` and the body angular acceleration `alpha_body_rad_s2` in `state` (its gyroscopic
    /// torque compensated), each rotor's thrust clamped to the motor range.
    #[inline(always)]
    pub fn mix_rad_s<T: Real>(&self, state: &QuadState<T>, thrust_mps2: T, alpha_body_rad_s2: Vec3<T>) -> [T; 4] {
        // A loop rather than `array::map`, which the compiler may leave out of line (and then without
        // the caller's AVX2).
        let mut omega = self.rotor_thrusts_n(state, thrust_mps2, alpha_body_rad_s2);
        for w in &mut omega {
            *w = self.omega_of_thrust_t(*w);
        }
        omega
    }

    /// One substep driven by rotor speed setpoints (an ESC's, e.g. from an external flight
    /// controller's mixer): first-order lag towards `omega_des_rad_s`, clamped to the motor range, then
    /// RK4 with the resulting thrusts.
    #[inline(always)]
    pub fn substep_rotors<T: Real>(&self, state: &mut QuadState<T>, omega_des_rad_s: [T; 4]) {
        let keep = T::splat(self.motor_keep);
        let follow = T::splat(1.0 - self.motor_keep);
        let (lo, hi) = (T::splat(self.omega_min_rad_s), T::splat(self.omega_max_rad_s));
        let mut thrust_n = [T::splat(0.0); 4];
        for i in 0..4 {
            let w = (keep * state.motor_omega_rad_s[i] + follow * omega_des_rad_s[i]).max(lo).min(hi);
            state.motor_omega_rad_s[i] = w;
            thrust_n[i] = self.thrust_of_omega_t(w);
        }
        self.integrate(state, thrust_n, self.substep_s);
    }

    /// The gain of the low-level body-rate P controller per axis, 1/s.
    pub fn rate_gain_per_s(&self) -> [f64; 3] {
        self.rate_gain_per_s
    }

    /// The rotors' speed range `(min, max)`, rad/s.
    pub fn omega_range_rad_s(&self) -> (f64, f64) {
        (self.omega_min_rad_s, self.omega_max_rad_s)
    }

    /// Rotor positions in the body frame (x forward, y left), m, and yaw reaction-torque signs (+1:
    /// the rotor spins clockwise seen from above), in rotor order.
    pub fn rotor_layout(&self) -> ([[f64; 2]; 4], [f64; 4]) {
        let xy = std::array::from_fn(|i| [-self.allocation[2][i], self.allocation[1][i]]);
        let sign = std::array::from_fn(|i| self.allocation[3][i].signum());
        (xy, sign)
    }

    /// Rotor thrusts for a collective thrust acceleration and a body angular acceleration, clamped to
    /// the motor range, N.
    #[inline(always)]
    fn rotor_thrusts_n<T: Real>(&self, s: &QuadState<T>, thrust_mps2: T, alpha_body_rad_s2: Vec3<T>) -> [T; 4] {
        let j = Vec3::splat(self.inertia_kg_m2);
        let w = s.omega_body_rad_s;
        let torque = j.hadamard(alpha_body_rad_s2) + w.cross(j.hadamard(w));
        let wrench = [thrust_mps2 * T::splat(self.mass_kg), torque.x, torque.y, torque.z];
        let (lo, hi) = (T::splat(self.thrust_min_n), T::splat(self.thrust_max_n));
        let mut f = [T::splat(0.0); 4];
        for (i, fi) in f.iter_mut().enumerate() {
            let row = self.allocation_inv[i];
            let v = T::splat(row[0]) * wrench[0]
                + T::splat(row[1]) * wrench[1]
                + T::splat(row[2]) * wrench[2]
                + T::splat(row[3]) * wrench[3];
            *fi = v.max(lo).min(hi);
        }
        f
    }

    /// One classical RK4 step of length `h_s` of the rigid body with rotor thrusts `thrust_n` held
    /// constant; the attitude quaternion is renormalised at the end. Rotor speeds are not changed.
    #[inline(always)]
    pub fn integrate<T: Real>(&self, s: &mut QuadState<T>, thrust_n: [T; 4], h_s: f64) {
        let b = &self.allocation;
        let mut wrench = [T::splat(0.0); 4];
        for (r, wr) in wrench.iter_mut().enumerate() {
            *wr = T::splat(b[r][0]) * thrust_n[0]
                + T::splat(b[r][1]) * thrust_n[1]
                + T::splat(b[r][2]) * thrust_n[2]
                + T::splat(b[r][3]) * thrust_n[3];
        }
        // Constant over the substep: thrust acceleration along body z, and J⁻¹τ.
        let thrust_acc = wrench[0] * T::splat(1.0 / self.mass_kg);
        let alpha = Vec3::new(wrench[1], wrench[2], wrench[3]).hadamard(Vec3::splat(self.inv_inertia));

        let h = T::splat(h_s);
        let half = T::splat(0.5 * h_s);
        let sixth = T::splat(h_s / 6.0);
        let two = T::splat(2.0);
        let k1 = self.derivative(s, thrust_acc, alpha);
        let s2 = advance(s, &k1, half);
        let k2 = self.derivative(&s2, thrust_acc, alpha);
        let s3 = advance(s, &k2, half);
        let k3 = self.derivative(&s3, thrust_acc, alpha);
        let s4 = advance(s, &k3, h);
        let k4 = self.derivative(&s4, thrust_acc, alpha);
        let sum = Deriv {
            pos: k1.pos + (k2.pos + k3.pos).scale(two) + k4.pos,
            att: k1.att.add_scaled(k2.att, two).add_scaled(k3.att, two).add_scaled(k4.att, T::splat(1.0)),
            vel: k1.vel + (k2.vel + k3.vel).scale(two) + k4.vel,
            omega: k1.omega + (k2.omega + k3.omega).scale(two) + k4.omega,
        };
        let mut next = advance(s, &sum, sixth);
        next.att_world_body = next.att_world_body.normalized();
        s.pos_world_m = next.pos_world_m;
        s.att_world_body = next.att_world_body;
        s.vel_world_mps = next.vel_world_mps;
        s.omega_body_rad_s = next.omega_body_rad_s;
    }

    /// State derivative for thrust acceleration `thrust_acc` (m/s², body z) and torque acceleration
    /// `alpha` = J⁻¹τ (rad/s², body), both held constant over the substep.
    #[inline(always)]
    fn derivative<T: Real>(&self, s: &QuadState<T>, thrust_acc: T, alpha: Vec3<T>) -> Deriv<T> {
        let q = s.att_world_body;
        let w = s.omega_body_rad_s;
        let zero = T::splat(0.0);
        let acc_world = if self.has_drag {
            let v_b = q.rotate_inv(s.vel_world_mps);
            let lin = Vec3::splat(self.drag_linear).hadamard(v_b);
            let cub = Vec3::splat(self.drag_cubic).hadamard(v_b.hadamard(v_b.hadamard(v_b)));
            let lift = T::splat(self.drag_lift) * (v_b.x * v_b.x + v_b.y * v_b.y);
            let drag_acc = (lin + cub - Vec3::new(zero, zero, lift)).scale(T::splat(1.0 / self.mass_kg));
            q.rotate(Vec3::new(zero, zero, thrust_acc) - drag_acc)
        } else {
            q.body_z().scale(thrust_acc)
        };
        let acc = acc_world + Vec3::new(zero, zero, T::splat(-self.gravity_mps2));
        // J⁻¹(ω × Jω) for diagonal J: e.g. x = (J_z − J_y)/J_x · ω_y ω_z.
        let g = Vec3::<T>::splat(self.gyro_coeff);
        let omega_dot = alpha - Vec3::new(g.x * w.y * w.z, g.y * w.z * w.x, g.z * w.x * w.y);
        // q̇ = q ⊗ (0, ω/2).
        let half = T::splat(0.5);
        let (hx, hy, hz) = (w.x * half, w.y * half, w.z * half);
        let att = Quat::new(
            -(q.x * hx) - q.y * hy - q.z * hz,
            q.w * hx + q.y * hz - q.z * hy,
            q.w * hy - q.x * hz + q.z * hx,
            q.w * hz + q.x * hy - q.y * hx,
        );
        Deriv { pos: s.vel_world_mps, att, vel: acc, omega: omega_dot }
    }

    #[inline(always)]
    fn thrust_of_omega_t<T: Real>(&self, w: T) -> T {
        let m = &self.thrust_map;
        T::splat(m[0]) * w * w + T::splat(m[1]) * w + T::splat(m[2])
    }

    #[inline(always)]
    fn omega_of_thrust_t<T: Real>(&self, f: T) -> T {
        let [t0, t1, t2] = self.thrust_map;
        let disc = (T::splat(t1 * t1) - T::splat(4.0 * t0) * (T::splat(t2) - f)).max(T::splat(0.0));
        (disc.sqrt() - T::splat(t1)) * T::splat(0.5 / t0)
    }
}

#[inline(always)]
fn advance<T: Real>(s: &QuadState<T>, d: &Deriv<T>, h: T) -> QuadState<T> {
    QuadState {
        pos_world_m: s.pos_world_m + d.pos.scale(h),
        att_world_body: s.att_world_body.add_scaled(d.att, h),
        vel_world_mps: s.vel_world_mps + d.vel.scale(h),
        omega_body_rad_s: s.omega_body_rad_s + d.omega.scale(h),
        motor_omega_rad_s: s.motor_omega_rad_s,
    }
}

/// Inverse of a 4×4 matrix by Gauss–Jordan elimination with partial pivoting; `None` if singular.
fn invert4(m: &[[f64; 4]; 4]) -> Option<[[f64; 4]; 4]> {
    let mut a = *m;
    let mut inv = [[0.0; 4]; 4];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for col in 0..4 {
        let pivot = (col..4).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, pivot);
        inv.swap(col, pivot);
        let p = a[col][col];
        for k in 0..4 {
            a[col][k] /= p;
            inv[col][k] /= p;
        }
        for r in 0..4 {
            if r != col {
                let f = a[r][col];
                for k in 0..4 {
                    a[r][k] -= f * a[col][k];
                    inv[r][k] -= f * inv[col][k];
                }
            }
        }
    }
    Some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::LANES;

    fn model() -> QuadModel {
        QuadModel::new(&QuadConfig::default(), &DynamicsConfig::default()).unwrap()
    }

    fn hover_cmd(m: &QuadModel) -> Ctbr<f64> {
        Ctbr { thrust_mps2: m.gravity_mps2, rate_body_rad_s: Vec3::default() }
    }

    fn spinning_state() -> QuadState<f64> {
        QuadState {
            pos_world_m: Vec3::new(1.0, 2.0, 3.0),
            att_world_body: Quat::new(0.9, 0.2, -0.3, 0.1).normalized(),
            vel_world_mps: Vec3::new(1.0, -0.5, 2.0),
            omega_body_rad_s: Vec3::new(3.0, -2.0, 5.0),
            motor_omega_rad_s: [0.0; 4],
        }
    }

    #[test]
    fn substeps_respect_the_limit() {
        let m = model();
        assert_eq!(m.n_substeps, 8);
        assert!((m.substep_s - 0.0025).abs() < 1e-15);
    }

    #[test]
    fn hover_equilibrium_holds_with_thrust_mg_and_zero_rates() {
        let m = model();
        let mut s = m.hover_state([10.0, 20.0, 2.0], 0.7);
        let total_n: f64 = s.motor_omega_rad_s.iter().map(|&w| thrust_of_omega(&m.thrust_map, w)).sum();
        assert!((total_n - m.mass_kg * m.gravity_mps2).abs() < 1e-9);
        for _ in 0..500 {
            m.step(&mut s, &hover_cmd(&m));
        }
        let d = s.pos_world_m - Vec3::new(10.0, 20.0, 2.0);
        assert!(d.dot(d).sqrt() < 1e-6, "drifted {d:?}");
        assert!(s.vel_world_mps.dot(s.vel_world_mps).sqrt() < 1e-7);
        assert!(s.omega_body_rad_s.dot(s.omega_body_rad_s).sqrt() < 1e-7);
    }

    #[test]
    fn free_fall_matches_half_g_t_squared() {
        let m = model();
        let mut s = m.hover_state([0.0, 0.0, 100.0], 0.0);
        let h = 0.0025;
        let n = 800; // 2 s
        for _ in 0..n {
            m.integrate(&mut s, [0.0; 4], h);
        }
        let t = h * n as f64;
        let expected_z = 100.0 - 0.5 * m.gravity_mps2 * t * t;
        assert!((s.pos_world_m.z - expected_z).abs() < 1e-9, "{} vs {expected_z}", s.pos_world_m.z);
        assert!((s.vel_world_mps.z + m.gravity_mps2 * t).abs() < 1e-9);
    }

    /// Linearised closed loop around hover: `J ω̇ = τ`, torque lags the P-controller demand with the
    /// motor time constant. Integrated finely and independently of the model's code.
    fn linear_rate_response(k: f64, tau_s: f64, cmd: f64, t_end: f64) -> f64 {
        let dt = 1e-5;
        let (mut omega, mut acc) = (0.0_f64, 0.0_f64); // acc = τ/J
        let mut t = 0.0;
        while t < t_end {
            let demand = k * (cmd - omega);
            acc += (demand - acc) * dt / tau_s;
            omega += acc * dt;
            t += dt;
        }
        omega
    }

    #[test]
    fn rate_step_settles_with_the_motor_time_constant() {
        let cfg = QuadConfig::default();
        let m = model();
        for axis in 0..3 {
            let mut s = m.hover_state([0.0, 0.0, 50.0], 0.0);
            let cmd_rad_s = [0.4, 0.4, 0.2][axis];
            let mut rate = [0.0; 3];
            rate[axis] = cmd_rad_s;
            let cmd = Ctbr { thrust_mps2: m.gravity_mps2, rate_body_rad_s: Vec3::splat(rate) };
            let mut max_dev: f64 = 0.0;
            for step in 1..=25 {
                m.step(&mut s, &cmd);
                let w = [s.omega_body_rad_s.x, s.omega_body_rad_s.y, s.omega_body_rad_s.z][axis];
                let t = step as f64 * m.control_dt_s;
                let lin = linear_rate_response(cfg.rate_gain_per_s[axis], cfg.motor_tau_s, cmd_rad_s, t);
                max_dev = max_dev.max((w - lin).abs());
            }
            let w = [s.omega_body_rad_s.x, s.omega_body_rad_s.y, s.omega_body_rad_s.z][axis];
            assert!((w - cmd_rad_s).abs() < 0.02 * cmd_rad_s, "axis {axis}: settled at {w}");
            assert!(max_dev < 0.05 * cmd_rad_s, "axis {axis}: deviates from first-order-lag loop by {max_dev}");
        }
    }

    #[test]
    fn torque_free_rotation_conserves_energy_and_angular_momentum() {
        let m = model();
        let j = Vec3::splat(m.inertia_kg_m2);
        let mut s = spinning_state();
        let energy = |s: &QuadState<f64>| {
            let w = s.omega_body_rad_s;
            0.5 * w.dot(j.hadamard(w))
                + 0.5 * m.mass_kg * s.vel_world_mps.dot(s.vel_world_mps)
                + m.mass_kg * m.gravity_mps2 * s.pos_world_m.z
        };
        let momentum = |s: &QuadState<f64>| s.att_world_body.rotate(j.hadamard(s.omega_body_rad_s));
        let (e0, l0) = (energy(&s), momentum(&s));
        for _ in 0..4000 {
            m.integrate(&mut s, [0.0; 4], 0.0025);
        }
        let (e1, l1) = (energy(&s), momentum(&s));
        assert!(((e1 - e0) / e0).abs() < 1e-6, "energy {e0} -> {e1}");
        let dl = l1 - l0;
        assert!(dl.dot(dl).sqrt() < 1e-6 * l0.dot(l0).sqrt(), "momentum {l0:?} -> {l1:?}");
    }

    #[test]
    fn quaternion_stays_unit_under_aggressive_commands() {
        let m = model();
        let mut s = m.hover_state([0.0, 0.0, 50.0], 0.0);
        for step in 0..2000 {
            let phase = step as f64 * 0.05;
            let cmd = Ctbr {
                thrust_mps2: 12.0,
                rate_body_rad_s: Vec3::new(6.0 * phase.sin(), 6.0 * (1.3 * phase).cos(), 2.0 * (0.7 * phase).sin()),
            };
            m.step(&mut s, &cmd);
            assert!((s.att_world_body.norm_sq().sqrt() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn rk4_converges_at_fourth_order() {
        let m = model();
        let thrust = [2.0, 1.5, 2.5, 1.8];
        let run = |h: f64| {
            let mut s = spinning_state();
            let n = (0.5 / h).round() as usize;
            for _ in 0..n {
                m.integrate(&mut s, thrust, h);
            }
            s
        };
        let reference = run(0.5 / 4096.0);
        let err = |h: f64| {
            let s = run(h);
            let dp = s.pos_world_m - reference.pos_world_m;
            let dw = s.omega_body_rad_s - reference.omega_body_rad_s;
            (dp.dot(dp) + dw.dot(dw)).sqrt()
        };
        let (e1, e2) = (err(0.5 / 32.0), err(0.5 / 64.0));
        let order = (e1 / e2).log2();
        assert!((3.6..4.4).contains(&order), "observed order {order} (errors {e1}, {e2})");
    }

    #[test]
    fn lanes_are_bitwise_equal_to_scalar_steps() {
        let cfg = QuadConfig {
            drag_linear_n_s_per_m: [0.26, 0.26, 0.3],
            drag_cubic_n_s3_per_m3: [0.015; 3],
            ..QuadConfig::default()
        };
        let m = QuadModel::new(&cfg, &DynamicsConfig::default()).unwrap();
        let mut scalar: Vec<QuadState<f64>> = (0..LANES)
            .map(|i| {
                let mut s = m.hover_state([i as f64, 2.0, 3.0], 0.3 * i as f64);
                s.vel_world_mps = Vec3::new(2.0 + i as f64, -1.0, 0.5);
                s
            })
            .collect();
        let cmds: Vec<Ctbr<f64>> = (0..LANES)
            .map(|i| Ctbr { thrust_mps2: 8.0 + i as f64, rate_body_rad_s: Vec3::new(0.5, -(i as f64), 0.3) })
            .collect();
        let mut lanes = QuadState::<F64x4>::default();
        for (i, s) in scalar.iter().enumerate() {
            lanes.set_lane(i, s);
        }
        let lane = |f: &dyn Fn(usize) -> f64| F64x4(core::array::from_fn(f));
        let lane_cmd = Ctbr {
            thrust_mps2: lane(&|i| cmds[i].thrust_mps2),
            rate_body_rad_s: Vec3::new(
                lane(&|i| cmds[i].rate_body_rad_s.x),
                lane(&|i| cmds[i].rate_body_rad_s.y),
                lane(&|i| cmds[i].rate_body_rad_s.z),
            ),
        };
        for _ in 0..50 {
            m.step(&mut lanes, &lane_cmd);
            for (s, c) in scalar.iter_mut().zip(&cmds) {
                m.step(s, c);
            }
        }
        for (i, s) in scalar.iter().enumerate() {
            assert_eq!(lanes.lane(i), *s);
        }
    }

    #[test]
    fn recording_a_step_gives_the_same_state_and_every_substep() {
        let m = model();
        let cmd = Ctbr { thrust_mps2: 11.0, rate_body_rad_s: Vec3::new(0.4, -0.2, 0.1) };
        let (mut a, mut b) = (m.hover_state([1.0, 2.0, 3.0], 0.2), m.hover_state([1.0, 2.0, 3.0], 0.2));
        let mut subs = Vec::new();
        m.step(&mut a, &cmd);
        m.step_recording(&mut b, &cmd, &mut subs);
        assert_eq!(a, b);
        assert_eq!(subs.len(), m.n_substeps);
        assert_eq!(subs[m.n_substeps - 1], b);
    }

    #[test]
    fn singular_rotor_layout_is_rejected() {
        let cfg = QuadConfig { rotor_xy_m: [[0.1, 0.0]; 4], ..QuadConfig::default() };
        assert!(QuadModel::new(&cfg, &DynamicsConfig::default()).is_err());
    }
}
