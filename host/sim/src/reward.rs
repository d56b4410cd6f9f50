//! The teacher reward of the paper's Eq. (reward_quad): six terms, each weighted by a λ from
//! [`RewardWeights`] and reported separately.
//!
//! - `r_prog = tanh(v·ĉ + 1) · tanh(‖c‖ − ‖v − c‖ + 1) · ¼·min(‖v‖/‖c‖, 1) − |v_z|`
//!   (v: world velocity, c: commanded velocity, ĉ = c/‖c‖);
//! - `r_act = −‖a_t − a_{t−1}‖` (normalised actions);
//! - `r_br = −‖a_ω‖` (the three body-rate components of the normalised action);
//! - `r_perc = cos∠(c, d_heading)`, with `d_heading` the body x axis projected on the ground;
//! - `r_obs_dist = −(1/N) Σ exp(−d_i − (φ_heading − β_i)²)` over the N trees in the field of view and
//!   sensor range (0 when N = 0), from [`crate::distance_map::FovObstacles`];
//! - `r_crash = −‖v‖ − 1` on a crash (tree, ground, ceiling) or on leaving the box, else 0.

use crate::config::RewardWeights;
use crate::distance_map::FovObstacles;
use crate::fast_math::tanh;

/// The six weighted terms of one step (or their sums over an episode).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RewardTerms {
    /// λ_prog · r_prog.
    pub progress: f64,
    /// λ_act · r_act.
    pub action_change: f64,
    /// λ_br · r_br.
    pub body_rate: f64,
    /// λ_perc · r_perc.
    pub perception: f64,
    /// λ_obs_dist · r_obs_dist.
    pub obstacle: f64,
    /// λ_crash · r_crash.
    pub crash: f64,
}

impl RewardTerms {
    /// Sum of the six terms.
    pub fn total(&self) -> f64 {
        self.progress + self.action_change + self.body_rate + self.perception + self.obstacle + self.crash
    }

    /// Adds `other` term by term (episode sums).
    pub fn accumulate(&mut self, other: &Self) {
        self.progress += other.progress;
        self.action_change += other.action_change;
        self.body_rate += other.body_rate;
        self.perception += other.perception;
        self.obstacle += other.obstacle;
        self.crash += other.crash;
    }
}

/// What one step's reward depends on.
#[derive(Clone, Copy, Debug)]
pub struct RewardInput {
    /// World velocity after the step, m/s.
    pub vel_world_mps: [f64; 3],
    /// Commanded world velocity, m/s (non-zero).
    pub command_world_mps: [f64; 3],
    /// Horizontal heading (body x projected on the ground), unit `[x, y]`.
    pub heading_xy: [f64; 2],
    /// Action applied this step.
    pub action: [f32; 4],
    /// Action of the previous step.
    pub prev_action: [f32; 4],
    /// Trees in view, from the distance-map scan.
    pub obstacles: FovObstacles,
    /// Whether the step ended in a crash or left the box.
    pub crashed: bool,
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The weighted reward terms of one step.
pub fn compute(w: &RewardWeights, x: &RewardInput) -> RewardTerms {
    let v = x.vel_world_mps;
    let c = x.command_world_mps;
    let c_norm = norm(c);
    let v_norm = norm(v);
    let v_along = (v[0] * c[0] + v[1] * c[1] + v[2] * c[2]) / c_norm;
    let v_err = norm([v[0] - c[0], v[1] - c[1], v[2] - c[2]]);
    let r_prog = tanh(v_along + 1.0) * tanh(c_norm - v_err + 1.0) * 0.25 * (v_norm / c_norm).min(1.0) - v[2].abs();

    let da: f64 = x.action.iter().zip(&x.prev_action).map(|(a, b)| f64::from(a - b).powi(2)).sum();
    let r_act = -da.sqrt();
    let r_br = -x.action[1..].iter().map(|a| f64::from(*a).powi(2)).sum::<f64>().sqrt();

    let [hx, hy] = x.heading_xy;
    let h_norm = (hx * hx + hy * hy).sqrt();
    let r_perc = if h_norm > 0.0 { (c[0] * hx + c[1] * hy) / (c_norm * h_norm) } else { 0.0 };

    let r_obs = if x.obstacles.count > 0 { -x.obstacles.proximity_sum / f64::from(x.obstacles.count) } else { 0.0 };
    let r_crash = if x.crashed { -v_norm - 1.0 } else { 0.0 };

    RewardTerms {
        progress: w.progress * r_prog,
        action_change: w.action_change * r_act,
        body_rate: w.body_rate * r_br,
        perception: w.perception * r_perc,
        obstacle: w.obstacle * r_obs,
        crash: w.crash * r_crash,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit() -> RewardWeights {
        RewardWeights { progress: 1.0, action_change: 1.0, body_rate: 1.0, perception: 1.0, obstacle: 1.0, crash: 1.0 }
    }

    fn input() -> RewardInput {
        RewardInput {
            vel_world_mps: [5.0, 0.0, 0.0],
            command_world_mps: [5.0, 0.0, 0.0],
            heading_xy: [1.0, 0.0],
            action: [0.0; 4],
            prev_action: [0.0; 4],
            obstacles: FovObstacles::default(),
            crashed: false,
        }
    }

    #[test]
    fn perfect_tracking_gives_the_progress_maximum() {
        let r = compute(&unit(), &input());
        let expected = 6.0_f64.tanh() * 6.0_f64.tanh() * 0.25;
        assert!((r.progress - expected).abs() < 1e-12);
        assert_eq!(r.perception, 1.0);
        assert_eq!((r.action_change, r.body_rate, r.obstacle, r.crash), (0.0, 0.0, 0.0, 0.0));
    }

    #[test]
    fn each_term_responds_to_its_input() {
        let w = unit();
        let mut x = input();
        x.vel_world_mps = [5.0, 0.0, 1.0];
        assert!(compute(&w, &x).progress < compute(&w, &input()).progress - 0.99);
        let mut x = input();
        x.action = [0.0, 0.3, 0.4, 0.0];
        let r = compute(&w, &x);
        assert!((r.body_rate + 0.5).abs() < 1e-6 && (r.action_change + 0.5).abs() < 1e-6);
        let mut x = input();
        x.heading_xy = [0.0, 2.0];
        assert!(compute(&w, &x).perception.abs() < 1e-12);
        let mut x = input();
        x.obstacles = FovObstacles { count: 2, proximity_sum: 0.6 };
        assert!((compute(&w, &x).obstacle + 0.3).abs() < 1e-12);
        let mut x = input();
        x.crashed = true;
        assert!((compute(&w, &x).crash + 6.0).abs() < 1e-12);
    }

    #[test]
    fn weights_scale_terms() {
        let mut w = unit();
        w.progress = 3.0;
        let a = compute(&unit(), &input()).progress;
        let b = compute(&w, &input()).progress;
        assert!((b - 3.0 * a).abs() < 1e-12);
    }
}
