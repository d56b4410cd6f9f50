//! Simulator configuration: the `[sim.*]` tables of a run config, with paper defaults and validation.
//!
//! Every struct denies unknown fields and [`SimConfig::validate`] names the offending field and the
//! allowed range, so a typo or a nonsensical value fails before anything runs.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// All simulator parameters (the `[sim]` table and its sub-tables).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Quadrotor platform.
    pub quad: QuadConfig,
    /// Integration settings.
    pub dynamics: DynamicsConfig,
    /// Forest world.
    pub world: WorldConfig,
    /// Teacher distance-map sensor.
    pub sensor: SensorConfig,
    /// Episode and command sampling.
    pub task: TaskConfig,
    /// The simulated event camera (renderer + band generator) used for datasets and event policies.
    pub camera: crate::events::camera_rig::EventCameraConfig,
    /// Teacher reward weights.
    pub reward: RewardWeights,
}

/// Quadrotor platform parameters; defaults are the UZH "agilicious"/Kingfisher platform of Flightmare
/// `dev/version_22` (see `REFERENCE.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuadConfig {
    /// Mass, kg.
    pub mass_kg: f64,
    /// Diagonal of the body inertia tensor, kg·m².
    pub inertia_kg_m2: [f64; 3],
    /// Rotor positions `[x, y]` in the body frame (FLU), m.
    pub rotor_xy_m: [[f64; 2]; 4],
    /// Yaw reaction-torque sign of each rotor (+1: the rotor's drag torque points along body +z).
    pub rotor_yaw_sign: [f64; 4],
    /// Rotor drag torque per unit thrust, N·m/N.
    pub kappa_nm_per_n: f64,
    /// Thrust map `f = t0·ω² + t1·ω + t2` (N, ω in rad/s), as `[t0, t1, t2]`.
    pub thrust_map: [f64; 3],
    /// Minimum rotor speed, rad/s.
    pub motor_omega_min_rad_s: f64,
    /// Maximum rotor speed, rad/s (default ≈ √(8.5 N / t0): 8.5 N per motor).
    pub motor_omega_max_rad_s: f64,
    /// First-order motor time constant, s.
    pub motor_tau_s: f64,
    /// Body-rate P gains of the low-level controller, 1/s (`dev/version_22`: diag(20, 20, 40)).
    pub rate_gain_per_s: [f64; 3],
    /// Body-rate limits of the policy's action scaling `[roll, pitch, yaw]`, rad/s.
    pub rate_max_rad_s: [f64; 3],
    /// Linear body drag coefficients `cd1`, N·s/m per axis (Flightmare default 0).
    pub drag_linear_n_s_per_m: [f64; 3],
    /// Cubic body drag coefficients `cd3`, N·s³/m³ per axis (Flightmare default 0).
    pub drag_cubic_n_s3_per_m3: [f64; 3],
    /// Induced-lift coefficient `cdz_h` on horizontal body speed², N·s²/m² (Flightmare default 0).
    pub drag_lift_n_s2_per_m2: f64,
    /// Radius of the collision sphere around the centre of mass, m.
    pub collision_radius_m: f64,
}

impl Default for QuadConfig {
    fn default() -> Self {
        Self {
            mass_kg: 0.752,
            inertia_kg_m2: [0.0025, 0.0021, 0.0043],
            rotor_xy_m: [[0.075, -0.10], [-0.075, 0.10], [0.075, 0.10], [-0.075, -0.10]],
            rotor_yaw_sign: [-1.0, -1.0, 1.0, 1.0],
            kappa_nm_per_n: 0.022,
            thrust_map: [1.562522e-6, 0.0, 0.0],
            motor_omega_min_rad_s: 150.0,
            motor_omega_max_rad_s: 2332.4,
            motor_tau_s: 0.033,
            rate_gain_per_s: [20.0, 20.0, 40.0],
            rate_max_rad_s: [6.0, 6.0, 2.0],
            drag_linear_n_s_per_m: [0.0; 3],
            drag_cubic_n_s3_per_m3: [0.0; 3],
            drag_lift_n_s2_per_m2: 0.0,
            collision_radius_m: 0.2,
        }
    }
}

/// Time stepping.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynamicsConfig {
    /// Control period, s (paper: 50 Hz).
    pub control_dt_s: f64,
    /// Largest RK4 substep, s (Flightmare: 2.5 ms).
    pub max_substep_s: f64,
    /// Gravitational acceleration, m/s².
    pub gravity_mps2: f64,
}

impl Default for DynamicsConfig {
    fn default() -> Self {
        Self { control_dt_s: 0.02, max_substep_s: 0.0025, gravity_mps2: 9.81 }
    }
}

/// The forest: a box `[0, size_x] × [0, size_y] × [0, ceiling]` with Poisson-placed vertical cylinders.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Box extent `[x, y]`, m (paper: 100 × 100).
    pub size_m: [f64; 2],
    /// Ceiling height above the ground, m.
    pub ceiling_m: f64,
    /// Range of tree densities δ sampled uniformly per training forest, trees/m².
    pub tree_density_per_m2: [f64; 2],
    /// Range of tree radii, m (paper: U(0.2, 0.5)).
    pub tree_radius_m: [f64; 2],
    /// Radius of the tree-free disc around the start position, m.
    pub keep_out_radius_m: f64,
    /// Side of the spatial-grid cells used for neighbour queries, m.
    pub grid_cell_m: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            size_m: [100.0, 100.0],
            ceiling_m: 10.0,
            tree_density_per_m2: [0.04, 0.05],
            tree_radius_m: [0.2, 0.5],
            keep_out_radius_m: 3.0,
            grid_cell_m: 4.0,
        }
    }
}

/// The teacher's gravity-aligned angular distance map.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Number of angular bins (paper: 10).
    pub n_bins: usize,
    /// Width of each bin, degrees (paper: 11.25).
    pub bin_width_deg: f64,
    /// Range reported when no tree surface lies within a bin, m.
    pub max_range_m: f64,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self { n_bins: 10, bin_width_deg: 11.25, max_range_m: 10.0 }
    }
}

/// Episodes: start pose, command sampling, termination.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// Range of the commanded speed sampled per training episode, m/s.
    pub speed_mps: [f64; 2],
    /// Half-range of the commanded direction's yaw around world +x, sampled per training episode, degrees.
    pub command_yaw_range_deg: f64,
    /// Distance of the start position from the left wall (x = 0), m.
    pub start_x_m: f64,
    /// Start height above the ground, m.
    pub start_height_m: f64,
    /// Episode length limit, control steps.
    pub max_steps: u32,
    /// Distance along the command that counts as success, m (paper: 40).
    pub success_distance_m: f64,
    /// End the episode (not a crash) once the success distance is reached.
    pub end_on_success: bool,
    /// Commanded speed on the paper's test forests, m/s.
    pub eval_speed_mps: f64,
    /// Time over which the commanded velocity ramps up linearly from zero at the start of every
    /// episode (training and evaluation), s; 0: the full command from the first step.
    pub command_ramp_s: f64,
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self {
            speed_mps: [3.0, 7.0],
            command_yaw_range_deg: 0.0,
            start_x_m: 2.0,
            start_height_m: 2.0,
            max_steps: 1000,
            success_distance_m: 40.0,
            end_on_success: true,
            eval_speed_mps: 5.0,
            command_ramp_s: 0.0,
        }
    }
}

/// Weights λ of the six reward terms of the paper's Eq. (reward_quad). The paper omits their values;
/// the defaults make progress dominate, with the shaping terms an order of magnitude smaller.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardWeights {
    /// λ_prog, progress along the command.
    pub progress: f64,
    /// λ_act, action smoothness.
    pub action_change: f64,
    /// λ_br, body-rate magnitude.
    pub body_rate: f64,
    /// λ_perc, heading aligned with the command. The heading is free in the dynamics, so this term
    /// alone keeps the camera looking where the quadrotor flies: at 0.05 the quick teacher flew with
    /// its heading 62° off the command, the direction of flight out of the camera's view in half its
    /// steps; at 0.5 hovering earns more than progress and the teacher learns to fly slowly.
    pub perception: f64,
    /// λ_obs_dist, proximity of trees in the field of view.
    pub obstacle: f64,
    /// λ_crash, crash / leaving the box.
    pub crash: f64,
}

impl Default for RewardWeights {
    fn default() -> Self {
        Self { progress: 1.0, action_change: 0.02, body_rate: 0.01, perception: 0.15, obstacle: 0.1, crash: 2.0 }
    }
}

impl SimConfig {
    /// Parses a `[sim]` table given as TOML text and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every value against its allowed range; the error names the field (`sim.<table>.<field>`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.camera.validate()?;
        let q = &self.quad;
        positive("sim.quad.mass_kg", q.mass_kg)?;
        for v in q.inertia_kg_m2 {
            positive("sim.quad.inertia_kg_m2", v)?;
        }
        for s in q.rotor_yaw_sign {
            if s != 1.0 && s != -1.0 {
                return Err(ConfigError::out_of_range("sim.quad.rotor_yaw_sign", s, "each of -1 or 1"));
            }
        }
        if q.rotor_yaw_sign.iter().sum::<f64>() != 0.0 {
            return Err(ConfigError::out_of_range(
                "sim.quad.rotor_yaw_sign",
                q.rotor_yaw_sign.iter().sum::<f64>(),
                "two +1 and two -1 (sum 0)",
            ));
        }
        non_negative("sim.quad.kappa_nm_per_n", q.kappa_nm_per_n)?;
        positive("sim.quad.thrust_map[0]", q.thrust_map[0])?;
        non_negative("sim.quad.motor_omega_min_rad_s", q.motor_omega_min_rad_s)?;
        if q.motor_omega_max_rad_s.partial_cmp(&q.motor_omega_min_rad_s) != Some(std::cmp::Ordering::Greater) {
            return Err(ConfigError::out_of_range(
                "sim.quad.motor_omega_max_rad_s",
                q.motor_omega_max_rad_s,
                "> motor_omega_min_rad_s",
            ));
        }
        positive("sim.quad.motor_tau_s", q.motor_tau_s)?;
        for v in q.rate_gain_per_s {
            positive("sim.quad.rate_gain_per_s", v)?;
        }
        for v in q.rate_max_rad_s {
            positive("sim.quad.rate_max_rad_s", v)?;
        }
        for v in q.drag_linear_n_s_per_m {
            non_negative("sim.quad.drag_linear_n_s_per_m", v)?;
        }
        for v in q.drag_cubic_n_s3_per_m3 {
            non_negative("sim.quad.drag_cubic_n_s3_per_m3", v)?;
        }
        non_negative("sim.quad.drag_lift_n_s2_per_m2", q.drag_lift_n_s2_per_m2)?;
        in_range("sim.quad.collision_radius_m", q.collision_radius_m, 0.01, 2.0)?;
        let hover_total_n = q.mass_kg * self.dynamics.gravity_mps2;
        let max_total_n = 4.0 * crate::dynamics::thrust_of_omega(&q.thrust_map, q.motor_omega_max_rad_s);
        if max_total_n.partial_cmp(&hover_total_n) != Some(std::cmp::Ordering::Greater) {
            return Err(ConfigError::out_of_range(
                "sim.quad.motor_omega_max_rad_s",
                q.motor_omega_max_rad_s,
                "high enough that 4 motors lift mass_kg · gravity_mps2",
            ));
        }

        let d = &self.dynamics;
        in_range("sim.dynamics.control_dt_s", d.control_dt_s, 1e-4, 1.0)?;
        in_range("sim.dynamics.max_substep_s", d.max_substep_s, 1e-5, 0.0025)?;
        in_range("sim.dynamics.gravity_mps2", d.gravity_mps2, 0.0, 30.0)?;

        let w = &self.world;
        for v in w.size_m {
            in_range("sim.world.size_m", v, 10.0, 10_000.0)?;
        }
        in_range("sim.world.ceiling_m", w.ceiling_m, 1.0, 1000.0)?;
        ordered_pair("sim.world.tree_density_per_m2", w.tree_density_per_m2, 0.0, 1.0)?;
        ordered_pair("sim.world.tree_radius_m", w.tree_radius_m, 0.01, 10.0)?;
        if w.tree_radius_m[0] <= 0.0 {
            return Err(ConfigError::out_of_range("sim.world.tree_radius_m", w.tree_radius_m[0], "> 0"));
        }
        in_range("sim.world.keep_out_radius_m", w.keep_out_radius_m, 0.0, w.size_m[0].min(w.size_m[1]) / 2.0)?;
        in_range("sim.world.grid_cell_m", w.grid_cell_m, 0.5, 100.0)?;

        let s = &self.sensor;
        if !(1..=64).contains(&s.n_bins) {
            return Err(ConfigError::out_of_range("sim.sensor.n_bins", s.n_bins as f64, "1..=64"));
        }
        in_range("sim.sensor.bin_width_deg", s.bin_width_deg, 0.1, 360.0 / s.n_bins as f64)?;
        in_range("sim.sensor.max_range_m", s.max_range_m, 0.5, 100.0)?;

        let t = &self.task;
        ordered_pair("sim.task.speed_mps", t.speed_mps, 0.1, 30.0)?;
        in_range("sim.task.command_yaw_range_deg", t.command_yaw_range_deg, 0.0, 180.0)?;
        in_range("sim.task.start_x_m", t.start_x_m, q.collision_radius_m, w.size_m[0] / 2.0)?;
        in_range(
            "sim.task.start_height_m",
            t.start_height_m,
            q.collision_radius_m,
            w.ceiling_m - q.collision_radius_m,
        )?;
        if t.max_steps == 0 {
            return Err(ConfigError::out_of_range("sim.task.max_steps", 0.0, ">= 1"));
        }
        in_range("sim.task.success_distance_m", t.success_distance_m, 0.1, w.size_m[0])?;
        in_range("sim.task.eval_speed_mps", t.eval_speed_mps, 0.1, 30.0)?;
        in_range("sim.task.command_ramp_s", t.command_ramp_s, 0.0, 60.0)?;

        let r = &self.reward;
        for (field, v) in [
            ("sim.reward.progress", r.progress),
            ("sim.reward.action_change", r.action_change),
            ("sim.reward.body_rate", r.body_rate),
            ("sim.reward.perception", r.perception),
            ("sim.reward.obstacle", r.obstacle),
            ("sim.reward.crash", r.crash),
        ] {
            in_range(field, v, 0.0, 1000.0)?;
        }
        Ok(())
    }
}

fn in_range(field: &'static str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(ConfigError::out_of_range(field, v, format!("[{lo}, {hi}]")))
    }
}

fn positive(field: &'static str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 { Ok(()) } else { Err(ConfigError::out_of_range(field, v, "> 0")) }
}

fn non_negative(field: &'static str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 { Ok(()) } else { Err(ConfigError::out_of_range(field, v, ">= 0")) }
}

fn ordered_pair(field: &'static str, v: [f64; 2], lo: f64, hi: f64) -> Result<(), ConfigError> {
    in_range(field, v[0], lo, hi)?;
    in_range(field, v[1], lo, hi)?;
    if v[0] > v[1] {
        return Err(ConfigError::out_of_range(field, v[1], format!("[min, max] with min <= max (min = {})", v[0])));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        SimConfig::default().validate().unwrap();
    }

    #[test]
    fn bad_values_name_the_field_and_range() {
        let err = SimConfig::from_toml_str("[quad]\nmass_kg = -1.0\n").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("sim.quad.mass_kg") && msg.contains("> 0"), "{msg}");

        let err = SimConfig::from_toml_str("[world]\ntree_radius_m = [0.5, 0.2]\n").unwrap_err();
        assert!(err.to_string().contains("sim.world.tree_radius_m"), "{err}");

        let err = SimConfig::from_toml_str("[dynamics]\nmax_substep_s = 0.01\n").unwrap_err();
        assert!(err.to_string().contains("sim.dynamics.max_substep_s"), "{err}");

        let err = SimConfig::from_toml_str("[sensor]\nn_bins = 0\n").unwrap_err();
        assert!(err.to_string().contains("sim.sensor.n_bins"), "{err}");
    }

    #[test]
    fn unknown_fields_are_rejected() {
        let err = SimConfig::from_toml_str("[quad]\nmas_kg = 1.0\n").unwrap_err();
        assert!(err.to_string().contains("mas_kg"), "{err}");
    }

    #[test]
    fn too_weak_motors_are_rejected() {
        let err = SimConfig::from_toml_str("[quad]\nmotor_omega_max_rad_s = 500.0\n").unwrap_err();
        assert!(err.to_string().contains("motor_omega_max_rad_s"), "{err}");
    }
}
