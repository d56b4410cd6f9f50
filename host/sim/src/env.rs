//! One environment: model, scenario (forest + start + command), per-episode state, and the step logic
//! shared by the single-env API ([`Env`]) and the vectorised envs ([`crate::vec_env::VecEnv`]).
//!
//! A control step applies the action through the shared [`evpilot_core::ActionScaling`], advances the
//! dynamics, then [`EnvModel::finish_step`] checks collisions along the step's path, scans the distance
//! map (both from the env's cache of nearby trees, [`crate::nearby::NearbyTrees`]), computes the six
//! reward terms, updates episode statistics and writes the next observation.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::SimConfig;
use crate::distance_map::{DistanceSensor, FovObstacles};
use crate::dynamics::{Ctbr, QuadModel, QuadState};
use crate::error::{ConfigError, SimError};
use crate::forest::{self, Forest, Tree};
use crate::math::Vec3;
use crate::nearby::NearbyTrees;
use crate::observation;
use crate::policy::Policy;
use crate::reward::{self, RewardInput, RewardTerms};
use crate::trajectory::Sample;

/// How far (m) the box of cached trees reaches beyond what a step needs, so that the next steps' boxes
/// still lie inside it: a quadrotor at 10 m/s moves 0.2 m per control step.
const NEARBY_MARGIN_M: f64 = 1.0;

/// Immutable environment model: the configuration and the quadrotor model built from it.
#[derive(Clone, Debug)]
pub struct EnvModel {
    /// The validated configuration.
    pub cfg: SimConfig,
    /// Dynamics model.
    pub quad: QuadModel,
    /// Distance-map sensor built from `cfg.sensor`.
    pub sensor: DistanceSensor,
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DoneReason {
    /// The collision sphere touched a tree.
    Tree,
    /// It touched the ground.
    Ground,
    /// It touched the ceiling.
    Ceiling,
    /// It touched a wall of the box (left the world).
    Wall,
    /// It flew the success distance along the command (only with `end_on_success`).
    Success,
    /// The step limit was reached (a truncation, not a failure).
    TimeLimit,
}

impl DoneReason {
    /// Whether this is a crash or leaving the box (the `r_crash` cases).
    pub fn is_crash(self) -> bool {
        matches!(self, Self::Tree | Self::Ground | Self::Ceiling | Self::Wall)
    }
}

/// What one episode is flown in: the forest, the start pose and the commanded velocity.
#[derive(Clone, Debug)]
pub struct Scenario {
    /// The forest.
    pub forest: Forest,
    /// Start position, m, world.
    pub start_pos_world_m: [f64; 3],
    /// Commanded velocity (direction × target speed), m/s, world; horizontal.
    pub command_world_mps: [f64; 3],
}

impl Scenario {
    /// A training scenario: a fresh forest with δ ~ U(tree_density range), start at the centre of the
    /// left edge, command speed ~ U(speed range) with yaw ~ U(±command_yaw_range) around +x.
    pub fn sample_training(model: &EnvModel, rng: &mut ChaCha8Rng) -> Self {
        let mut scenario = Self {
            forest: Forest::from_trees(&model.cfg.world, Vec::new()),
            start_pos_world_m: [0.0; 3],
            command_world_mps: [0.0; 3],
        };
        scenario.resample_training(model, rng);
        scenario
    }

    /// [`Scenario::sample_training`] in place (same draws, same scenario), reusing the forest's buffers.
    pub fn resample_training(&mut self, model: &EnvModel, rng: &mut ChaCha8Rng) {
        let c = &model.cfg;
        let [d0, d1] = c.world.tree_density_per_m2;
        let density = if d1 > d0 { rng.random_range(d0..d1) } else { d0 };
        let [s0, s1] = c.task.speed_mps;
        let speed = if s1 > s0 { rng.random_range(s0..s1) } else { s0 };
        let yaw_max = c.task.command_yaw_range_deg.to_radians();
        let yaw = if yaw_max > 0.0 { rng.random_range(-yaw_max..yaw_max) } else { 0.0 };
        let start = model.start_position();
        self.forest.regenerate(&c.world, density, [start[0], start[1]], rng);
        self.start_pos_world_m = start;
        self.command_world_mps = [speed * yaw.cos(), speed * yaw.sin(), 0.0];
    }

    /// [`Scenario::sample_training`] from its own generator seeded with `seed`.
    pub fn training_from_seed(model: &EnvModel, seed: u64) -> Self {
        Self::sample_training(model, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    /// Unit direction of the command.
    pub fn command_dir(&self) -> [f64; 3] {
        let c = self.command_world_mps;
        let n = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
        [c[0] / n, c[1] / n, c[2] / n]
    }

    /// Yaw of the command, rad.
    pub fn command_yaw_rad(&self) -> f64 {
        self.command_world_mps[1].atan2(self.command_world_mps[0])
    }
}

/// Per-episode statistics; reward terms are episode sums.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeStats {
    /// Control steps taken.
    pub steps: u32,
    /// Sum of each weighted reward term.
    pub reward_terms: RewardTerms,
    /// Distance flown along the command direction, m.
    pub progress_m: f64,
    /// Sum of speeds over steps (mean speed = sum / steps), m/s.
    pub speed_sum_mps: f64,
    /// Why it ended (`None` while running).
    pub done: Option<DoneReason>,
}

impl EpisodeStats {
    /// Episode return (sum of all terms).
    pub fn episode_return(&self) -> f64 {
        self.reward_terms.total()
    }
    /// Mean speed over the episode, m/s.
    pub fn mean_speed_mps(&self) -> f64 {
        if self.steps == 0 { 0.0 } else { self.speed_sum_mps / f64::from(self.steps) }
    }
    /// How the episode ended, for logs and reports (`running` while it runs).
    pub fn end_label(&self) -> &'static str {
        match self.done {
            None => "running",
            Some(DoneReason::Tree) => "tree",
            Some(DoneReason::Ground) => "ground",
            Some(DoneReason::Ceiling) => "ceiling",
            Some(DoneReason::Wall) => "wall",
            Some(DoneReason::Success) => "success",
            Some(DoneReason::TimeLimit) => "time limit",
        }
    }

    /// The paper's success: the success distance reached without a crash or leaving the box.
    pub fn success(&self, success_distance_m: f64) -> bool {
        self.progress_m > success_distance_m && !self.done.is_some_and(DoneReason::is_crash)
    }
}

/// Mutable per-environment state besides the quadrotor state.
#[derive(Clone, Debug)]
pub struct EnvState {
    /// The current episode's scenario.
    pub scenario: Scenario,
    /// The previous action (part of the observation and of `r_act`).
    pub prev_action: [f32; 4],
    /// Statistics of the running episode.
    pub stats: EpisodeStats,
    /// Distance map of the last step, m.
    pub distance_map_m: Vec<f64>,
    /// The trees near the quadrotor, which the step's collision test and distance map read.
    nearby: NearbyTrees,
}

impl EnvState {
    /// The trees cached near the quadrotor (a superset of those the last step looked at).
    pub fn nearby_trees(&self) -> &[Tree] {
        self.nearby.trees()
    }

    /// How many times this env refilled its cache of nearby trees from the forest's grid (once per
    /// episode start, then whenever the quadrotor's surroundings leave the cached box).
    pub fn nearby_refills(&self) -> u64 {
        self.nearby.refills()
    }
}

/// Result of one step of one environment.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    /// Total reward of the step.
    pub reward: f64,
    /// The step's weighted reward terms.
    pub terms: RewardTerms,
    /// `Some` when the episode ended on this step.
    pub done: Option<DoneReason>,
}

impl EnvModel {
    /// Validates the configuration and builds the model.
    pub fn new(cfg: SimConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let quad = QuadModel::new(&cfg.quad, &cfg.dynamics)?;
        let sensor = DistanceSensor::new(&cfg.sensor)
            .map_err(|_| ConfigError::out_of_range("sim.sensor.n_bins", cfg.sensor.n_bins as f64, "1..=64"))?;
        Ok(Self { cfg, quad, sensor })
    }

    /// Length of the teacher observation.
    pub fn obs_dim(&self) -> usize {
        observation::obs_dim(self.cfg.sensor.n_bins)
    }

    /// The start position: centre of the left edge at the start height.
    pub fn start_position(&self) -> [f64; 3] {
        let c = &self.cfg;
        [c.task.start_x_m, 0.5 * c.world.size_m[1], c.task.start_height_m]
    }

    /// Hover state at the scenario's start, yawed along the command, and a fresh [`EnvState`].
    pub fn begin(&self, scenario: Scenario) -> (QuadState<f64>, EnvState) {
        let mut st = EnvState {
            scenario,
            prev_action: [0.0; 4],
            stats: EpisodeStats::default(),
            distance_map_m: vec![0.0; self.cfg.sensor.n_bins],
            nearby: NearbyTrees::default(),
        };
        let quad = self.restart(&mut st);
        (quad, st)
    }

    /// [`EnvModel::begin`] in place for the scenario already in `st` (e.g. after
    /// [`Scenario::resample_training`]): resets the episode state and returns the start state.
    pub fn restart(&self, st: &mut EnvState) -> QuadState<f64> {
        let quad = self.quad.hover_state(st.scenario.start_pos_world_m, st.scenario.command_yaw_rad());
        st.prev_action = self.hover_action();
        st.stats = EpisodeStats::default();
        st.distance_map_m.resize(self.cfg.sensor.n_bins, 0.0);
        st.nearby.clear();
        let p = [quad.pos_world_m.x, quad.pos_world_m.y, quad.pos_world_m.z];
        let heading_xy = quad.att_world_body.heading_xy();
        let trees = self.trees_near(&mut st.nearby, &st.scenario.forest, p, p, heading_xy);
        self.scan(trees, &quad, heading_xy, &mut st.distance_map_m);
        quad
    }

    /// The normalised action of hovering (thrust = g, zero rates).
    pub fn hover_action(&self) -> [f32; 4] {
        let cmd = evpilot_core::CtbrCommand { thrust_mps2: self.quad.gravity_mps2 as f32, rate_rad_s: [0.0; 3] };
        self.quad.scaling.action(&cmd).unwrap_or([0.0; 4])
    }

    /// The dynamics command of a normalised action (shared scaling from `evpilot-core`).
    pub fn command(&self, action: [f32; 4], env: usize) -> Result<Ctbr<f64>, SimError> {
        let c = self.quad.scaling.command(action).map_err(|source| SimError::NonFiniteAction { env, source })?;
        Ok(Ctbr { thrust_mps2: f64::from(c.thrust_mps2), rate_body_rad_s: Vec3::splat(c.rate_rad_s.map(f64::from)) })
    }

    /// The env's cached trees for a step on `p0 → p1` (world, m) ending with heading `heading_xy`:
    /// a superset of the trees its collision test and its distance map at `p1` can touch.
    fn trees_near<'n>(
        &self,
        nearby: &'n mut NearbyTrees,
        forest: &Forest,
        p0: [f64; 3],
        p1: [f64; 3],
        heading_xy: [f64; 2],
    ) -> &'n [Tree] {
        let max_tree_radius_m = forest.max_tree_radius_m();
        let path = forest::sweep_box(p0, p1, self.quad.collision_radius_m + max_tree_radius_m);
        let view = self.sensor.tree_centre_box(p1[0], p1[1], heading_xy, max_tree_radius_m);
        nearby.covering(forest, path.union(view), NEARBY_MARGIN_M)
    }

    /// Scans the distance map of `quad` from `trees` (the env's [`NearbyTrees`]) into `distance_map_m`;
    /// the buffer always has `n_bins` bins (made by [`EnvModel::begin`]), so the scan cannot fail and a
    /// failure would be a bug here.
    fn scan(
        &self,
        trees: &[Tree],
        quad: &QuadState<f64>,
        heading_xy: [f64; 2],
        distance_map_m: &mut [f64],
    ) -> FovObstacles {
        let p = quad.pos_world_m;
        match self.sensor.scan_trees_towards(trees, p.x, p.y, heading_xy, distance_map_m) {
            Ok(o) => o,
            Err(e) => unreachable!("distance-map buffer sized by EnvModel::begin: {e}"),
        }
    }

    /// Writes the observation of `quad` in the episode `st` into `out` (layout in [`crate::observation`]).
    pub fn write_observation(&self, quad: &QuadState<f64>, st: &EnvState, out: &mut [f32]) {
        observation::write(quad, self.command_now_world_mps(st), st.prev_action, &st.distance_map_m, out);
    }

    /// The commanded velocity of the control step after the `st.stats.steps` done, m/s, world: the
    /// scenario's command, scaled by `t / command_ramp_s` while the ramp lasts, with `t` the time at
    /// the end of that step (so that the first step already has a command to head for).
    pub fn command_now_world_mps(&self, st: &EnvState) -> [f64; 3] {
        let c = st.scenario.command_world_mps;
        let ramp_s = self.cfg.task.command_ramp_s;
        let t_s = f64::from(st.stats.steps + 1) * self.quad.control_dt_s;
        if ramp_s > 0.0 && t_s < ramp_s { c.map(|v| v * (t_s / ramp_s)) } else { c }
    }

    /// Everything after the dynamics of a step: termination, distance map, reward, statistics, and the
    /// next observation into `obs_out`. `prev_pos` is the position before the step (swept collision).
    pub fn finish_step(
        &self,
        quad: &QuadState<f64>,
        prev_pos_world_m: Vec3<f64>,
        action: [f32; 4],
        st: &mut EnvState,
        obs_out: &mut [f32],
    ) -> StepOutcome {
        let c = &self.cfg;
        let p = quad.pos_world_m;
        let r = self.quad.collision_radius_m;
        let [sx, sy] = c.world.size_m;
        let (p0, p1) = ([prev_pos_world_m.x, prev_pos_world_m.y, prev_pos_world_m.z], [p.x, p.y, p.z]);
        let heading_xy = quad.att_world_body.heading_xy();
        let trees = self.trees_near(&mut st.nearby, &st.scenario.forest, p0, p1, heading_xy);
        let crash = if p.z < r {
            Some(DoneReason::Ground)
        } else if p.z > c.world.ceiling_m - r {
            Some(DoneReason::Ceiling)
        } else if p.x < r || p.y < r || p.x > sx - r || p.y > sy - r {
            Some(DoneReason::Wall)
        } else if forest::sweep_hits(trees, p0, p1, r) {
            Some(DoneReason::Tree)
        } else {
            None
        };
        let obstacles = self.scan(trees, quad, heading_xy, &mut st.distance_map_m);

        let v = quad.vel_world_mps;
        let terms = reward::compute(
            &c.reward,
            &RewardInput {
                vel_world_mps: [v.x, v.y, v.z],
                command_world_mps: self.command_now_world_mps(st),
                heading_xy,
                action,
                prev_action: st.prev_action,
                obstacles,
                crashed: crash.is_some(),
            },
        );

        let dir = st.scenario.command_dir();
        let s0 = st.scenario.start_pos_world_m;
        let stats = &mut st.stats;
        stats.steps += 1;
        stats.reward_terms.accumulate(&terms);
        stats.progress_m = (p.x - s0[0]) * dir[0] + (p.y - s0[1]) * dir[1] + (p.z - s0[2]) * dir[2];
        stats.speed_sum_mps += v.dot(v).sqrt();
        let done = crash
            .or_else(|| {
                (c.task.end_on_success && stats.progress_m > c.task.success_distance_m).then_some(DoneReason::Success)
            })
            .or_else(|| (stats.steps >= c.task.max_steps).then_some(DoneReason::TimeLimit));
        stats.done = done;
        st.prev_action = action;
        self.write_observation(quad, st, obs_out);
        StepOutcome { reward: terms.total(), terms, done }
    }
}

/// A single environment for evaluation and SIL: same dynamics and step logic as the vectorised envs.
#[derive(Clone, Debug)]
pub struct Env {
    model: EnvModel,
    quad: QuadState<f64>,
    state: EnvState,
    obs: Vec<f32>,
}

impl Env {
    /// An environment flying `scenario`; call [`Env::observation`] for the first observation.
    pub fn new(model: EnvModel, scenario: Scenario) -> Self {
        let (quad, state) = model.begin(scenario);
        let mut obs = vec![0.0; model.obs_dim()];
        model.write_observation(&quad, &state, &mut obs);
        Self { model, quad, state, obs }
    }

    /// Starts a new episode in `scenario`.
    pub fn reset(&mut self, scenario: Scenario) -> &[f32] {
        *self = Self::new(self.model.clone(), scenario);
        &self.obs
    }

    /// Applies `action` for one control period.
    pub fn step(&mut self, action: [f32; 4]) -> Result<StepOutcome, SimError> {
        self.advance(action, None)
    }

    fn advance(
        &mut self,
        action: [f32; 4],
        substeps: Option<&mut Vec<QuadState<f64>>>,
    ) -> Result<StepOutcome, SimError> {
        let cmd = self.model.command(action, 0)?;
        let prev = self.quad.pos_world_m;
        match substeps {
            Some(out) => self.model.quad.step_recording(&mut self.quad, &cmd, out),
            None => self.model.quad.step(&mut self.quad, &cmd),
        }
        Ok(self.model.finish_step(&self.quad, prev, action, &mut self.state, &mut self.obs))
    }

    /// [`Env::step`] that also appends the state after every dynamics substep to `substeps`.
    pub fn step_recording(
        &mut self,
        action: [f32; 4],
        substeps: &mut Vec<QuadState<f64>>,
    ) -> Result<StepOutcome, SimError> {
        let cmd = self.model.command(action, 0)?;
        let prev = self.quad.pos_world_m;
        self.model.quad.step_recording(&mut self.quad, &cmd, substeps);
        Ok(self.model.finish_step(&self.quad, prev, action, &mut self.state, &mut self.obs))
    }

    /// Applies one control period whose rotor speed setpoints come from outside, substep by substep
    /// (an external flight controller's mixer, e.g. Betaflight SITL): `rotors(state)` gives the
    /// setpoints, rad/s, for the substep that starts in `state`. `action` is what the policy commanded
    /// (for the reward and the next observation's previous action).
    pub fn step_rotors<E>(
        &mut self,
        action: [f32; 4],
        mut rotors: impl FnMut(&QuadState<f64>) -> Result<[f64; 4], E>,
    ) -> Result<StepOutcome, E> {
        let prev = self.quad.pos_world_m;
        for _ in 0..self.model.quad.n_substeps {
            let omega_des = rotors(&self.quad)?;
            self.model.quad.substep_rotors(&mut self.quad, omega_des);
        }
        Ok(self.model.finish_step(&self.quad, prev, action, &mut self.state, &mut self.obs))
    }

    /// The current observation (layout in [`crate::observation`]).
    pub fn observation(&self) -> &[f32] {
        &self.obs
    }
    /// The quadrotor state.
    pub fn quad(&self) -> &QuadState<f64> {
        &self.quad
    }
    /// Episode state: scenario, statistics, last distance map.
    pub fn state(&self) -> &EnvState {
        &self.state
    }
    /// The model.
    pub fn model(&self) -> &EnvModel {
        &self.model
    }

    /// Time since the episode start, s.
    pub fn time_s(&self) -> f64 {
        f64::from(self.state.stats.steps) * self.model.quad.control_dt_s
    }

    /// Resets `policy` and flies the episode to its end with it, returning one sample per step (the
    /// start included).
    pub fn fly(&mut self, policy: &mut dyn Policy) -> Result<Vec<Sample>, SimError> {
        let mut samples = vec![Sample::of(0.0, &self.quad, self.state.prev_action, 0.0)];
        policy.reset();
        loop {
            let action = policy.act(self);
            let out = self.step(action)?;
            samples.push(Sample::of(self.time_s(), &self.quad, action, out.reward));
            if out.done.is_some() {
                return Ok(samples);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::forest::Tree;

    fn model() -> EnvModel {
        EnvModel::new(SimConfig::default()).unwrap()
    }

    fn empty(model: &EnvModel, start: [f64; 3], trees: Vec<Tree>) -> Scenario {
        Scenario {
            forest: Forest::from_trees(&model.cfg.world, trees),
            start_pos_world_m: start,
            command_world_mps: [5.0, 0.0, 0.0],
        }
    }

    /// Runs `action` until the episode ends; returns the reason and the step's reward terms.
    fn run(env: &mut Env, action: [f32; 4]) -> (DoneReason, RewardTerms) {
        for _ in 0..2000 {
            let out = env.step(action).unwrap();
            if let Some(d) = out.done {
                return (d, out.terms);
            }
        }
        panic!("episode did not end");
    }

    #[test]
    fn ground_ceiling_wall_and_tree_end_the_episode_with_the_crash_penalty() {
        let m = model();
        let hover = m.hover_action();
        let mut down = hover;
        down[0] = -1.0;
        let mut up = hover;
        up[0] = 0.2;
        // Falls to the ground.
        let mut env = Env::new(m.clone(), empty(&m, [50.0, 50.0, 2.0], vec![]));
        let (d, t) = run(&mut env, down);
        assert_eq!(d, DoneReason::Ground);
        assert!(t.crash < 0.0 && env.quad().pos_world_m.z < m.quad.collision_radius_m);
        // Climbs into the ceiling.
        let mut env = Env::new(m.clone(), empty(&m, [50.0, 50.0, 2.0], vec![]));
        assert_eq!(run(&mut env, up).0, DoneReason::Ceiling);
        // Drifts through the left wall: start right at it, pitched backwards by a rate command.
        let mut env = Env::new(m.clone(), empty(&m, [0.5, 50.0, 5.0], vec![]));
        let mut back = hover;
        back[2] = -0.05;
        assert_eq!(run(&mut env, back).0, DoneReason::Wall);
        // Hovering next to a tree is safe; drifting into it is a crash.
        let tree = Tree { x_m: 50.0, y_m: 51.0, radius_m: 0.5 };
        let mut env = Env::new(m.clone(), empty(&m, [50.0, 50.0, 2.0], vec![tree]));
        for _ in 0..100 {
            assert_eq!(env.step(hover).unwrap().done, None);
        }
        let mut roll_left = hover;
        roll_left[1] = -0.05;
        let (d, t) = run(&mut env, roll_left);
        assert_eq!(d, DoneReason::Tree);
        assert!(t.crash < 0.0);
        let p = env.quad().pos_world_m;
        let gap = ((p.x - tree.x_m).powi(2) + (p.y - tree.y_m).powi(2)).sqrt() - tree.radius_m;
        assert!(gap < m.quad.collision_radius_m + 0.2, "ended {gap} m from the tree surface");
    }

    #[test]
    fn success_time_limit_and_statistics() {
        let mut cfg = SimConfig::default();
        cfg.task.max_steps = 50;
        let m = EnvModel::new(cfg).unwrap();
        let mut env = Env::new(m.clone(), empty(&m, [50.0, 50.0, 2.0], vec![]));
        let (d, t) = run(&mut env, m.hover_action());
        assert_eq!(d, DoneReason::TimeLimit);
        assert_eq!(t.crash, 0.0);
        let s = env.state().stats;
        assert_eq!(s.steps, 50);
        assert!(!s.success(40.0) && s.progress_m.abs() < 1e-3);
        let sum: f64 = [
            s.reward_terms.progress,
            s.reward_terms.action_change,
            s.reward_terms.body_rate,
            s.reward_terms.perception,
            s.reward_terms.obstacle,
            s.reward_terms.crash,
        ]
        .iter()
        .sum();
        assert!((sum - s.episode_return()).abs() < 1e-12);
        // Hovering earns the perception term every step (heading along the command) and nothing for progress.
        assert!((s.reward_terms.perception - 50.0 * m.cfg.reward.perception).abs() < 1e-9);
    }

    #[test]
    fn training_scenarios_sample_configured_ranges() {
        let m = model();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            let s = Scenario::sample_training(&m, &mut rng);
            let speed = s.command_world_mps[0].hypot(s.command_world_mps[1]);
            assert!((3.0..7.0).contains(&speed), "{speed}");
            assert_eq!(s.command_world_mps[2], 0.0);
            assert_eq!(s.start_pos_world_m, m.start_position());
        }
    }

    #[test]
    fn the_command_ramps_up_linearly_over_command_ramp_s_then_holds() {
        let mut cfg = SimConfig::default();
        cfg.task.command_ramp_s = 1.0;
        let m = EnvModel::new(cfg).unwrap();
        let mut env = Env::new(m.clone(), empty(&m, [10.0, 50.0, 2.0], Vec::new()));
        let hover = m.hover_action();
        // The observation's command (body frame; level and heading +x at the start) after k steps of
        // 20 ms: 5 m/s × min(1, (k + 1) · 0.02 s / 1 s), the command of the next step.
        let cmd_x = |env: &Env| env.observation()[crate::observation::CMD_BODY];
        assert!((cmd_x(&env) - 0.1).abs() < 1e-6, "2 % of the command at the first step: {}", cmd_x(&env));
        for k in 1..=60_u32 {
            let reward = env.step(hover).unwrap().terms;
            let expected = 5.0 * (f64::from(k + 1) * 0.02).min(1.0);
            assert!((f64::from(cmd_x(&env)) - expected).abs() < 0.02, "step {k}: {} vs {expected}", cmd_x(&env));
            assert!(reward.total().is_finite());
        }
        let full = env.model.command_now_world_mps(&env.state);
        assert_eq!(full, [5.0, 0.0, 0.0], "the scenario's command once the ramp is over");
        // The reward tracks the ramped command: a hover's first step scores differently against
        // 0.1 m/s than against the full 5 m/s.
        let unramped = Env::new(model(), empty(&model(), [10.0, 50.0, 2.0], Vec::new())).step(hover).unwrap().terms;
        let ramped = Env::new(m.clone(), empty(&m, [10.0, 50.0, 2.0], Vec::new())).step(hover).unwrap().terms;
        assert_ne!(ramped, unramped);
        let mut bad = SimConfig::default();
        bad.task.command_ramp_s = -1.0;
        assert!(EnvModel::new(bad).unwrap_err().to_string().contains("sim.task.command_ramp_s"));
    }
}
