//! A scripted "hover-and-go" controller for demos, tests and SIL checks: hover, then fly the command
//! with a geometric (SO(3)) attitude controller, steering toward the clearest distance-map bin when
//! trees block the way. It outputs normalised actions through the shared scaling, like a policy.

use crate::distance_map;
use crate::dynamics::QuadState;
use crate::env::{Env, EnvModel};
use crate::math::Vec3;
use crate::policy::Policy;
use evpilot_core::CtbrCommand;

/// Gains and timing of [`HoverAndGo`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HoverAndGo {
    /// Hover time before going, s.
    pub hover_s: f64,
    /// Time to ramp the speed from 0 to the commanded speed, s.
    pub ramp_s: f64,
    /// Velocity-error gain, 1/s.
    pub vel_gain_per_s: f64,
    /// Height-error gain, 1/s.
    pub height_gain_per_s: f64,
    /// Attitude-error gains (roll, pitch, yaw), 1/s.
    pub att_gain_per_s: [f64; 3],
    /// Largest tilt of the thrust axis, rad.
    pub max_tilt_rad: f64,
    /// Central bins with more clearance than this keep the course, m.
    pub clear_m: f64,
}

impl Default for HoverAndGo {
    fn default() -> Self {
        Self {
            hover_s: 0.5,
            ramp_s: 1.0,
            vel_gain_per_s: 2.0,
            height_gain_per_s: 1.5,
            att_gain_per_s: [10.0, 10.0, 4.0],
            max_tilt_rad: 0.6,
            clear_m: 6.0,
        }
    }
}

impl HoverAndGo {
    /// Yaw offset from the heading toward which to fly, given the distance map (0 when the way is clear).
    pub fn steering_offset_rad(&self, model: &EnvModel, distance_map_m: &[f64]) -> f64 {
        let cfg = &model.cfg.sensor;
        let n = distance_map_m.len();
        let centre = &distance_map_m[(n.saturating_sub(1)) / 2..=n / 2];
        if centre.iter().all(|&d| d > self.clear_m) {
            return 0.0;
        }
        // Prefer clearance, then small turns.
        let mut best = (f64::NEG_INFINITY, 0.0);
        for (k, &d) in distance_map_m.iter().enumerate() {
            let offset = distance_map::bin_center_offset_rad(cfg, k);
            let score = d - 2.0 * offset.abs();
            if score > best.0 {
                best = (score, offset);
            }
        }
        best.1
    }

    /// The action for `env`'s current state, holding the start height.
    pub fn command_action(&self, env: &Env) -> [f32; 4] {
        let st = env.state();
        let sc = &st.scenario;
        self.action(
            env.model(),
            env.quad(),
            sc.command_world_mps,
            &st.distance_map_m,
            sc.start_pos_world_m[2],
            env.time_s(),
        )
    }

    /// The normalised action at time `t_s` of the episode.
    pub fn action(
        &self,
        model: &EnvModel,
        quad: &QuadState<f64>,
        command_world_mps: [f64; 3],
        distance_map_m: &[f64],
        target_height_m: f64,
        t_s: f64,
    ) -> [f32; 4] {
        let g = model.quad.gravity_mps2;
        let speed_cmd = (command_world_mps[0].powi(2) + command_world_mps[1].powi(2)).sqrt();
        let ramp = ((t_s - self.hover_s) / self.ramp_s).clamp(0.0, 1.0);
        let heading = quad.att_world_body.heading_rad();
        let cmd_yaw = command_world_mps[1].atan2(command_world_mps[0]);
        let off = if ramp > 0.0 { self.steering_offset_rad(model, distance_map_m) } else { 0.0 };
        // Keep the command's course while the way is clear; otherwise steer relative to the heading,
        // but never more than 60° off the command.
        let course = if off == 0.0 { cmd_yaw } else { cmd_yaw + wrap(heading + off - cmd_yaw).clamp(-1.05, 1.05) };
        let speed = ramp * speed_cmd;
        let p = quad.pos_world_m;
        let v = quad.vel_world_mps;
        let v_des =
            Vec3::new(speed * course.cos(), speed * course.sin(), self.height_gain_per_s * (target_height_m - p.z));
        let mut acc = (v_des - v).scale(self.vel_gain_per_s);
        let horiz = (acc.x * acc.x + acc.y * acc.y).sqrt();
        let max_h = (acc.z + g).max(0.1 * g) * self.max_tilt_rad.tan();
        if horiz > max_h {
            acc.x *= max_h / horiz;
            acc.y *= max_h / horiz;
        }
        acc.z += g;
        let z_des = acc.scale(1.0 / acc.dot(acc).sqrt());
        let x_course = Vec3::new(course.cos(), course.sin(), 0.0);
        let y_des = z_des.cross(x_course);
        let y_des = y_des.scale(1.0 / y_des.dot(y_des).sqrt());
        let x_des = y_des.cross(z_des);

        let q = quad.att_world_body;
        let r = q.to_rotation_matrix();
        let col = |m: &[[f64; 3]; 3], j: usize| Vec3::new(m[0][j], m[1][j], m[2][j]);
        let (bx, by, bz) = (col(&r, 0), col(&r, 1), col(&r, 2));
        // e_R = ½ vee(R_desᵀ R − Rᵀ R_des), written with the columns of both matrices.
        let e = Vec3::new(
            0.5 * (z_des.dot(by) - y_des.dot(bz)),
            0.5 * (x_des.dot(bz) - z_des.dot(bx)),
            0.5 * (y_des.dot(bx) - x_des.dot(by)),
        );
        let k = self.att_gain_per_s;
        let thrust = acc.dot(bz).max(0.0);
        let cmd = CtbrCommand {
            thrust_mps2: thrust as f32,
            rate_rad_s: [(-k[0] * e.x) as f32, (-k[1] * e.y) as f32, (-k[2] * e.z) as f32],
        };
        model.quad.scaling.action(&cmd).unwrap_or_else(|_| model.hover_action())
    }
}

impl Policy for HoverAndGo {
    /// Stateless: the timing comes from the episode clock.
    fn reset(&mut self) {}
    fn act(&mut self, env: &Env) -> [f32; 4] {
        self.command_action(env)
    }
}

fn wrap(a: f64) -> f64 {
    let t = core::f64::consts::TAU;
    a - t * ((a + core::f64::consts::PI) / t).floor()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::env::Scenario;
    use crate::forest::Forest;
    use crate::math::Quat;

    #[test]
    fn flies_the_command_in_an_empty_forest() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let forest = Forest::from_trees(&model.cfg.world, Vec::new());
        let start = model.start_position();
        let scenario = Scenario { forest, start_pos_world_m: start, command_world_mps: [5.0, 0.0, 0.0] };
        let mut env = Env::new(model.clone(), scenario);
        let samples = env.fly(&mut HoverAndGo::default()).unwrap();
        let stats = env.state().stats;
        assert_eq!(stats.done, Some(crate::env::DoneReason::Success), "{stats:?}");
        assert_eq!(samples.len(), stats.steps as usize + 1);
        assert!(stats.success(40.0));
        let q = env.quad();
        assert!((q.pos_world_m.z - start[2]).abs() < 0.5, "height {}", q.pos_world_m.z);
        assert!((q.vel_world_mps.x - 5.0).abs() < 0.5, "speed {}", q.vel_world_mps.x);
        assert!(q.pos_world_m.y.abs() - 50.0 < 0.5);
    }

    #[test]
    fn attitude_error_vanishes_at_hover() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let q = model.quad.hover_state([5.0, 5.0, 2.0], 0.0);
        let a = HoverAndGo::default().action(&model, &q, [5.0, 0.0, 0.0], &[10.0; 10], 2.0, 0.0);
        let hover = model.hover_action();
        for (x, y) in a.iter().zip(hover) {
            assert!((x - y).abs() < 1e-6, "{a:?} vs {hover:?}");
        }
        assert_eq!(Quat::IDENTITY.heading_rad(), 0.0);
    }
}
