//! The vehicle state in evpilot's frames and the deployed policy's vector input built from it.
//!
//! Frames: the world frame is the trainer's (x forward along the forest, z up: north-west-up when
//! x points north), the body frame is FLU. MAVLink's NED/FRD values convert with `F = diag(1, −1, −1)`:
//! `p_world = F p_ned`, `R_world_body = F R_ned_frd F`.
//!
//! The vector input is the teacher observation's slice the student was trained on
//! (`evpilot_sim::observation`): command in the body frame, previous action, then for the configured
//! [`StateInputs`]: height, the row-major body → world rotation, the world velocity, the body rates.

use crate::config::StateInputs;

/// A 3×3 matrix, row-major.
pub type Mat3 = [[f32; 3]; 3];

/// Where the vehicle is and how it moves.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleState {
    /// Position, m, world frame.
    pub pos_world_m: [f32; 3],
    /// Velocity, m/s, world frame.
    pub vel_world_mps: [f32; 3],
    /// Rotation body (FLU) → world.
    pub r_world_body: Mat3,
    /// Angular velocity, rad/s, body frame (FLU).
    pub omega_body_rad_s: [f32; 3],
}

/// Rotation matrix of a unit quaternion `[w, x, y, z]` (normalised here).
pub fn rotation_of_quaternion(q: [f32; 4]) -> Mat3 {
    let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
    let [w, x, y, z] = if n > 0.0 { q.map(|v| v / n) } else { [1.0, 0.0, 0.0, 0.0] };
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Rotation matrix of roll, pitch, yaw (Z-Y-X intrinsic, as MAVLink's `ATTITUDE`).
pub fn rotation_of_euler(rpy_rad: [f32; 3]) -> Mat3 {
    let [(sr, cr), (sp, cp), (sy, cy)] = rpy_rad.map(f32::sin_cos);
    [
        [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
        [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
        [-sp, sr * cp, cr * cp],
    ]
}

/// Roll, pitch, yaw of a rotation matrix (Z-Y-X).
pub fn euler_of_rotation(r: &Mat3) -> [f32; 3] {
    [r[2][1].atan2(r[2][2]), (-r[2][0]).clamp(-1.0, 1.0).asin(), r[1][0].atan2(r[0][0])]
}

/// `F v` with `F = diag(1, −1, −1)`: NED ↔ world, FRD ↔ FLU.
pub fn flip(v: [f32; 3]) -> [f32; 3] {
    [v[0], -v[1], -v[2]]
}

/// `F R F`: a NED/FRD rotation as a world/FLU one, and back.
pub fn flip_rotation(r: &Mat3) -> Mat3 {
    let s = [1.0, -1.0, -1.0];
    std::array::from_fn(|i| std::array::from_fn(|j| s[i] * s[j] * r[i][j]))
}

/// `R v`.
pub fn rotate(r: &Mat3, v: [f32; 3]) -> [f32; 3] {
    std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

/// `Rᵀ v`.
pub fn rotate_inv(r: &Mat3, v: [f32; 3]) -> [f32; 3] {
    std::array::from_fn(|i| r[0][i] * v[0] + r[1][i] * v[1] + r[2][i] * v[2])
}

impl VehicleState {
    /// The commanded world velocity in the body frame, m/s.
    pub fn command_body_mps(&self, cmd_world_mps: [f32; 3]) -> [f32; 3] {
        rotate_inv(&self.r_world_body, cmd_world_mps)
    }

    /// Yaw in MAVLink's NED convention, rad (for the failsafe's level attitude).
    pub fn yaw_ned_rad(&self) -> f32 {
        -euler_of_rotation(&self.r_world_body)[2]
    }

    /// Writes the state values of `inputs` into `out` (length `inputs.len()`), in the trainer's order.
    pub fn write_state(&self, inputs: StateInputs, out: &mut [f32]) {
        // [height, rotation ×9, world velocity ×3, body rates ×3]; each level is a selection of it.
        let mut all = [0f32; 16];
        all[0] = self.pos_world_m[2];
        for (a, r) in all[1..10].iter_mut().zip(self.r_world_body.iter().flatten()) {
            *a = *r;
        }
        all[10..13].copy_from_slice(&self.vel_world_mps);
        all[13..16].copy_from_slice(&self.omega_body_rad_s);
        let (head, tail): (usize, &[f32]) = match inputs {
            StateInputs::None => (0, &[]),
            StateInputs::NoVelocities => (10, &[]),
            StateInputs::NoLinearVelocity => (10, &all[13..16]),
            StateInputs::NoAngularVelocity => (13, &[]),
            StateInputs::Full => (16, &[]),
        };
        for (o, v) in out.iter_mut().zip(all[..head].iter().chain(tail)) {
            *o = *v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_sim::dynamics::QuadState;
    use evpilot_sim::math::{Quat, Vec3};
    use evpilot_sim::observation;

    /// The companion's vector equals the simulator's observation at the trainer's indices.
    #[test]
    fn the_vector_matches_the_simulators_observation() {
        let q = Quat::new(0.9, 0.2, -0.3, 0.25).normalized();
        let quad = QuadState {
            pos_world_m: Vec3::new(4.0, 50.0, 2.5),
            att_world_body: q,
            vel_world_mps: Vec3::new(7.0, -0.5, 0.25),
            omega_body_rad_s: Vec3::new(0.4, -1.2, 0.3),
            motor_omega_rad_s: [0.0; 4],
        };
        let mut obs = vec![0f32; observation::obs_dim(10)];
        let cmd = [8.0, 0.0, 0.0];
        observation::write(&quad, cmd, [0.1, 0.2, 0.3, 0.4], &[5.0; 10], &mut obs);

        let quat = [q.w, q.x, q.y, q.z].map(|v| v as f32);
        let v = VehicleState {
            pos_world_m: [4.0, 50.0, 2.5],
            vel_world_mps: [7.0, -0.5, 0.25],
            r_world_body: rotation_of_quaternion(quat),
            omega_body_rad_s: [0.4, -1.2, 0.3],
        };
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(close(&v.command_body_mps([8.0, 0.0, 0.0]), &obs[observation::CMD_BODY..][..3]));
        let mut state = [0f32; 16];
        v.write_state(StateInputs::Full, &mut state);
        let expect: Vec<f32> = std::iter::once(observation::HEIGHT)
            .chain(observation::ROTATION..observation::ROTATION + 9)
            .chain(observation::VEL_WORLD..observation::VEL_WORLD + 3)
            .chain(observation::OMEGA_BODY..observation::OMEGA_BODY + 3)
            .map(|i| obs[i])
            .collect();
        assert!(close(&state, &expect), "{state:?} vs {expect:?}");
        let mut short = [0f32; 13];
        v.write_state(StateInputs::NoLinearVelocity, &mut short);
        assert!(close(&short[10..], &expect[13..]));
    }

    #[test]
    fn euler_and_ned_conversions_agree() {
        let rpy = [0.2f32, -0.4, 1.1];
        let r = rotation_of_euler(rpy);
        let back = euler_of_rotation(&r);
        assert!(rpy.iter().zip(back).all(|(a, b)| (a - b).abs() < 1e-5));
        // A vehicle yawed +30° in NED (towards east) is yawed −30° in the z-up world.
        let world = flip_rotation(&rotation_of_euler([0.0, 0.0, 30f32.to_radians()]));
        assert!((euler_of_rotation(&world)[2] + 30f32.to_radians()).abs() < 1e-5);
        let v = VehicleState {
            pos_world_m: [0.0; 3],
            vel_world_mps: [0.0; 3],
            r_world_body: world,
            omega_body_rad_s: [0.0; 3],
        };
        assert!((v.yaw_ned_rad() - 30f32.to_radians()).abs() < 1e-5);
        assert_eq!(flip([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0]);
    }
}
