//! N environments stepped together: quadrotor states as lane vectors ([`F64x4`], a struct of arrays per
//! block of [`LANES`] envs), blocks spread over threads with `rayon`, auto-reset into a fresh seeded
//! training scenario when an episode ends.
//!
//! Determinism: env `i` draws every random choice from its own ChaCha8 stream (`seed`, stream `i`), and
//! a lane's arithmetic is bit-identical to the scalar [`crate::env::Env`], so the same seed gives the
//! same bytes whatever the thread count.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::dynamics::{Ctbr, QuadState};
use crate::env::{DoneReason, EnvModel, EnvState, EpisodeStats, Scenario};
use crate::error::SimError;
use crate::math::{F64x4, LANES, Vec3};
use crate::reward::RewardTerms;

/// Per-env result of a step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepInfo {
    /// The step's weighted reward terms.
    pub terms: RewardTerms,
    /// `Some` if the episode ended on this step (the returned observation is then the new episode's first).
    pub done: Option<DoneReason>,
    /// Statistics of the episode that ended on this step.
    pub episode: Option<EpisodeStats>,
}

/// Borrowed outputs of [`VecEnv::step`].
#[derive(Clone, Copy, Debug)]
pub struct StepView<'a> {
    /// Observations, `n_envs × obs_dim`, row-major.
    pub obs: &'a [f32],
    /// Rewards, one per env.
    pub rewards: &'a [f32],
    /// Episode-end flags, one per env.
    pub dones: &'a [bool],
    /// Per-env details.
    pub infos: &'a [StepInfo],
    /// Last observations of the episodes that ended on this step, `n_envs × obs_dim` (rows of envs
    /// whose `dones` is false hold stale values): what a learner bootstraps from on truncation.
    pub final_obs: &'a [f32],
}

#[derive(Clone, Debug)]
struct Slot {
    state: EnvState,
    rng: ChaCha8Rng,
}

#[derive(Clone, Debug)]
struct Block {
    quad: QuadState<F64x4>,
    slots: Vec<Slot>,
}

/// Vectorised environments (see the module docs).
#[derive(Clone, Debug)]
pub struct VecEnv {
    model: EnvModel,
    n_envs: usize,
    blocks: Vec<Block>,
    obs: Vec<f32>,
    final_obs: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    infos: Vec<StepInfo>,
    /// Commands of the current step (reused buffer).
    cmds: Vec<Ctbr<f64>>,
}

impl VecEnv {
    /// `n_envs` environments seeded from `seed`, each starting a training scenario.
    pub fn new(model: EnvModel, n_envs: usize, seed: u64) -> Self {
        let obs_dim = model.obs_dim();
        let n_blocks = n_envs.div_ceil(LANES);
        let mut obs = vec![0.0; n_blocks * LANES * obs_dim];
        let blocks = (0..n_blocks)
            .map(|b| {
                let mut block = Block { quad: QuadState::default(), slots: Vec::with_capacity(LANES) };
                for lane in 0..LANES {
                    let i = b * LANES + lane;
                    if i < n_envs {
                        let mut rng = ChaCha8Rng::seed_from_u64(seed);
                        rng.set_stream(i as u64);
                        let scenario = Scenario::sample_training(&model, &mut rng);
                        let (quad, state) = model.begin(scenario);
                        model.write_observation(&quad, &state, &mut obs[i * obs_dim..][..obs_dim]);
                        block.quad.set_lane(lane, &quad);
                        block.slots.push(Slot { state, rng });
                    } else {
                        // Padding lanes fly a copy of the block's first env; their results are ignored.
                        let first = block.quad.lane(0);
                        block.quad.set_lane(lane, &first);
                    }
                }
                block
            })
            .collect();
        Self {
            model,
            n_envs,
            blocks,
            final_obs: obs.clone(),
            obs,
            rewards: vec![0.0; n_blocks * LANES],
            dones: vec![false; n_blocks * LANES],
            infos: vec![StepInfo::default(); n_blocks * LANES],
            cmds: Vec::with_capacity(n_envs),
        }
    }

    /// Starts a new training episode in every env (continuing each env's random stream) and returns
    /// the observations.
    pub fn reset(&mut self) -> &[f32] {
        let obs_dim = self.model.obs_dim();
        for (b, block) in self.blocks.iter_mut().enumerate() {
            for lane in 0..block.slots.len() {
                let slot = &mut block.slots[lane];
                slot.state.scenario.resample_training(&self.model, &mut slot.rng);
                let o = &mut self.obs[(b * LANES + lane) * obs_dim..][..obs_dim];
                restart_lane(&self.model, block, lane, o);
            }
        }
        self.observations()
    }

    /// Replaces env `env`'s episode by `scenario` (e.g. a test forest) and returns its observation.
    pub fn start_scenario(&mut self, env: usize, scenario: Scenario) -> &[f32] {
        let obs_dim = self.model.obs_dim();
        let o = &mut self.obs[env * obs_dim..][..obs_dim];
        let block = &mut self.blocks[env / LANES];
        block.slots[env % LANES].state.scenario = scenario;
        restart_lane(&self.model, block, env % LANES, o);
        o
    }

    /// Steps every env by one control period with `actions` (`n_envs × 4`, row-major, normalised).
    pub fn step(&mut self, actions: &[f32]) -> Result<StepView<'_>, SimError> {
        if actions.len() != self.n_envs * 4 {
            return Err(SimError::ActionLength { expected: self.n_envs * 4, got: actions.len() });
        }
        self.cmds.clear();
        for (env, a) in actions.chunks_exact(4).enumerate() {
            self.cmds.push(self.model.command([a[0], a[1], a[2], a[3]], env)?);
        }
        let cmds = &self.cmds;
        let obs_dim = self.model.obs_dim();
        let model = &self.model;
        self.blocks
            .par_iter_mut()
            .zip(self.obs.par_chunks_mut(LANES * obs_dim))
            .zip(self.final_obs.par_chunks_mut(LANES * obs_dim))
            .zip(self.rewards.par_chunks_mut(LANES))
            .zip(self.dones.par_chunks_mut(LANES))
            .zip(self.infos.par_chunks_mut(LANES))
            .enumerate()
            .for_each(|(b, (((((block, obs), final_obs), rewards), dones), infos))| {
                let first = b * LANES;
                let n = block.slots.len();
                let lane_cmd = lanes_of(|lane| cmds[first + lane.min(n - 1)]);
                let prev = block.quad.pos_world_m;
                model.quad.step_lanes(&mut block.quad, &lane_cmd);
                for lane in 0..n {
                    let env = first + lane;
                    let a = &actions[env * 4..env * 4 + 4];
                    let quad = block.quad.lane(lane);
                    let prev_pos = Vec3::new(prev.x.0[lane], prev.y.0[lane], prev.z.0[lane]);
                    let slot = &mut block.slots[lane];
                    let o = &mut obs[lane * obs_dim..][..obs_dim];
                    let out = model.finish_step(&quad, prev_pos, [a[0], a[1], a[2], a[3]], &mut slot.state, o);
                    rewards[lane] = out.reward as f32;
                    dones[lane] = out.done.is_some();
                    infos[lane] =
                        StepInfo { terms: out.terms, done: out.done, episode: out.done.map(|_| slot.state.stats) };
                    if out.done.is_some() {
                        final_obs[lane * obs_dim..][..obs_dim].copy_from_slice(o);
                        slot.state.scenario.resample_training(model, &mut slot.rng);
                        restart_lane(model, block, lane, o);
                    }
                }
            });
        let n = self.n_envs;
        Ok(StepView {
            obs: &self.obs[..n * obs_dim],
            rewards: &self.rewards[..n],
            dones: &self.dones[..n],
            infos: &self.infos[..n],
            final_obs: &self.final_obs[..n * obs_dim],
        })
    }

    /// Current observations, `n_envs × obs_dim`.
    pub fn observations(&self) -> &[f32] {
        &self.obs[..self.n_envs * self.model.obs_dim()]
    }
    /// Number of environments.
    pub fn n_envs(&self) -> usize {
        self.n_envs
    }
    /// The shared model.
    pub fn model(&self) -> &EnvModel {
        &self.model
    }
    /// Quadrotor state of env `env`.
    pub fn quad(&self, env: usize) -> QuadState<f64> {
        self.blocks[env / LANES].quad.lane(env % LANES)
    }
    /// Episode state of env `env`.
    pub fn env_state(&self, env: usize) -> &EnvState {
        &self.blocks[env / LANES].slots[env % LANES].state
    }
}

/// Starts the episode of the scenario in `lane`'s slot of `block`: quadrotor state, episode state and
/// first observation.
fn restart_lane(model: &EnvModel, block: &mut Block, lane: usize, obs_out: &mut [f32]) {
    let state = &mut block.slots[lane].state;
    let quad = model.restart(state);
    model.write_observation(&quad, state, obs_out);
    block.quad.set_lane(lane, &quad);
}

fn lanes_of(cmd: impl Fn(usize) -> Ctbr<f64>) -> Ctbr<F64x4> {
    let c: [Ctbr<f64>; LANES] = core::array::from_fn(cmd);
    let l = |f: &dyn Fn(&Ctbr<f64>) -> f64| F64x4(core::array::from_fn(|i| f(&c[i])));
    Ctbr {
        thrust_mps2: l(&|c| c.thrust_mps2),
        rate_body_rad_s: Vec3::new(
            l(&|c| c.rate_body_rad_s.x),
            l(&|c| c.rate_body_rad_s.y),
            l(&|c| c.rate_body_rad_s.z),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::env::Env;

    fn model() -> EnvModel {
        let mut cfg = SimConfig::default();
        cfg.task.max_steps = 60;
        EnvModel::new(cfg).unwrap()
    }

    fn pattern(model: &EnvModel, n: usize, step: usize) -> Vec<f32> {
        let hover = model.hover_action();
        (0..n)
            .flat_map(|i| {
                let ph = 0.11 * step as f32 + 0.7 * i as f32;
                [hover[0] + 0.2 * ph.sin(), 0.3 * ph.cos(), 0.3 * (2.0 * ph).sin(), 0.2 * ph.sin()]
            })
            .collect()
    }

    fn trace(threads: usize, n: usize, steps: usize) -> Vec<u8> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let m = model();
            let mut env = VecEnv::new(m.clone(), n, 42);
            let mut bytes = Vec::new();
            for s in 0..steps {
                let out = env.step(&pattern(&m, n, s)).unwrap();
                bytes.extend(out.obs.iter().flat_map(|x| x.to_le_bytes()));
                bytes.extend(out.rewards.iter().flat_map(|x| x.to_le_bytes()));
                bytes.extend(out.dones.iter().map(|&d| u8::from(d)));
            }
            bytes
        })
    }

    #[test]
    fn same_seed_same_bytes_whatever_the_thread_count() {
        let (n, steps) = (11, 150);
        let one = trace(1, n, steps);
        assert_eq!(one, trace(2, n, steps));
        assert_eq!(one, trace(3, n, steps));
    }

    #[test]
    fn each_lane_equals_the_single_env_api() {
        let m = model();
        let n = 6;
        let mut venv = VecEnv::new(m.clone(), n, 9);
        let mut singles: Vec<Env> = (0..n).map(|i| Env::new(m.clone(), venv.env_state(i).scenario.clone())).collect();
        for (i, single) in singles.iter().enumerate() {
            assert_eq!(venv.observations()[i * m.obs_dim()..(i + 1) * m.obs_dim()], *single.observation());
        }
        let mut ended = vec![false; n];
        for s in 0..40 {
            let a = pattern(&m, n, s);
            let out = venv.step(&a).unwrap();
            for (i, env) in singles.iter_mut().enumerate() {
                if ended[i] {
                    continue;
                }
                let r = env.step([a[4 * i], a[4 * i + 1], a[4 * i + 2], a[4 * i + 3]]).unwrap();
                assert_eq!(out.rewards[i], r.reward as f32);
                assert_eq!(out.infos[i].done, r.done);
                if r.done.is_some() {
                    ended[i] = true;
                    assert_eq!(out.infos[i].episode, Some(env.state().stats));
                    assert_eq!(out.final_obs[i * m.obs_dim()..(i + 1) * m.obs_dim()], *env.observation());
                } else {
                    assert_eq!(out.obs[i * m.obs_dim()..(i + 1) * m.obs_dim()], *env.observation());
                }
            }
        }
    }

    #[test]
    fn episodes_auto_reset_into_fresh_forests() {
        let m = model();
        let mut env = VecEnv::new(m.clone(), 3, 5);
        let first: Vec<_> = (0..3).map(|i| env.env_state(i).scenario.forest.trees()[0]).collect();
        let hover = m.hover_action();
        let actions: Vec<f32> = (0..3).flat_map(|_| hover).collect();
        let mut seen_done = 0;
        for _ in 0..60 {
            let out = env.step(&actions).unwrap();
            seen_done += out.dones.iter().filter(|&&d| d).count();
            for info in out.infos.iter().filter(|i| i.done.is_some()) {
                assert_eq!(info.done, Some(DoneReason::TimeLimit));
                assert_eq!(info.episode.map(|e| e.steps), Some(60));
            }
        }
        assert_eq!(seen_done, 3, "hovering envs end exactly at the step limit");
        let after: Vec<_> = (0..3).map(|i| env.env_state(i).scenario.forest.trees()[0]).collect();
        assert_ne!(first, after);
        assert_eq!(env.env_state(0).stats.steps, 0);
    }

    #[test]
    fn bad_actions_are_errors() {
        let m = model();
        let mut env = VecEnv::new(m, 2, 1);
        assert!(matches!(env.step(&[0.0; 7]), Err(SimError::ActionLength { expected: 8, got: 7 })));
        let mut a = [0.0; 8];
        a[5] = f32::NAN;
        assert!(matches!(env.step(&a), Err(SimError::NonFiniteAction { env: 1, .. })));
    }
}
