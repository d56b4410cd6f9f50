//! The vectorised task interface PPO trains on, and its forest implementation over
//! [`evpilot_sim::VecEnv`]. Every rollout starts fresh episodes from a seed derived from the update
//! index, so training from a checkpoint continues exactly as an uninterrupted run would.

use evpilot_sim::{DoneReason, EnvModel, VecEnv};

use crate::error::LearnError;

/// How an env's step ended its episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum StepEnd {
    /// The episode goes on.
    #[default]
    Running,
    /// A terminal state (crash): no value after it.
    Terminated,
    /// Cut for another reason (time limit, success distance reached): the learner bootstraps from
    /// the final observation.
    Truncated,
}

/// Summary of an episode that ended.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Finished {
    /// Undiscounted return.
    pub episode_return: f64,
    /// Length, steps.
    pub steps: u32,
    /// Whether the task counts it a success.
    pub success: bool,
    /// Whether it ended in a crash.
    pub crash: bool,
    /// Mean speed over the episode, m/s (0 for tasks without one).
    pub mean_speed_mps: f64,
}

/// Outputs of one [`VecTask::step`], borrowed from the task.
#[derive(Clone, Copy, Debug)]
pub struct TaskStep<'a> {
    /// Next observations (`n_envs × obs_dim`; a new episode's first where one ended).
    pub obs: &'a [f32],
    /// Rewards.
    pub rewards: &'a [f32],
    /// How each env's step ended.
    pub ends: &'a [StepEnd],
    /// The last observation of each episode that ended (rows valid where `ends` is not `Running`).
    pub final_obs: &'a [f32],
    /// Episodes that ended on this step.
    pub finished: &'a [Finished],
}

/// N environments with continuous actions in [-1, 1].
pub trait VecTask {
    /// Number of environments.
    fn n_envs(&self) -> usize;
    /// Observation values per env.
    fn obs_dim(&self) -> usize;
    /// Action values per env.
    fn act_dim(&self) -> usize;
    /// Starts fresh episodes everywhere, all random choices drawn from `seed`.
    fn reset(&mut self, seed: u64) -> &[f32];
    /// Applies `actions` (`n_envs × act_dim`).
    fn step(&mut self, actions: &[f32]) -> Result<TaskStep<'_>, LearnError>;
}

/// The forest flight task: [`VecEnv`] with crashes as terminations, and the time limit and the
/// success distance as truncations.
#[derive(Debug)]
pub struct ForestTask {
    model: EnvModel,
    n_envs: usize,
    env: VecEnv,
    ends: Vec<StepEnd>,
    finished: Vec<Finished>,
}

impl ForestTask {
    /// `n_envs` forest environments.
    pub fn new(model: EnvModel, n_envs: usize) -> Self {
        let env = VecEnv::new(model.clone(), n_envs, 0);
        Self { model, n_envs, env, ends: vec![StepEnd::Running; n_envs], finished: Vec::new() }
    }
}

impl VecTask for ForestTask {
    fn n_envs(&self) -> usize {
        self.n_envs
    }
    fn obs_dim(&self) -> usize {
        self.model.obs_dim()
    }
    fn act_dim(&self) -> usize {
        4
    }
    fn reset(&mut self, seed: u64) -> &[f32] {
        self.env = VecEnv::new(self.model.clone(), self.n_envs, seed);
        self.env.observations()
    }
    fn step(&mut self, actions: &[f32]) -> Result<TaskStep<'_>, LearnError> {
        let out = self.env.step(actions)?;
        self.finished.clear();
        let success_m = self.model.cfg.task.success_distance_m;
        for (end, info) in self.ends.iter_mut().zip(out.infos) {
            *end = match info.done {
                None => StepEnd::Running,
                Some(d) if d.is_crash() => StepEnd::Terminated,
                Some(_) => StepEnd::Truncated,
            };
            if let Some(ep) = info.episode {
                self.finished.push(Finished {
                    episode_return: ep.episode_return(),
                    steps: ep.steps,
                    success: ep.success(success_m),
                    crash: ep.done.is_some_and(DoneReason::is_crash),
                    mean_speed_mps: ep.mean_speed_mps(),
                });
            }
        }
        Ok(TaskStep {
            obs: out.obs,
            rewards: out.rewards,
            ends: &self.ends,
            final_obs: out.final_obs,
            finished: &self.finished,
        })
    }
}
