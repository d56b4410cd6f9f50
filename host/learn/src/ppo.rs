//! Proximal Policy Optimisation (Schulman et al. 2017) for the state teacher, in the style of CleanRL's
//! `ppo_continuous_action.py`, readable top to bottom: rollout → GAE(λ) → epochs of clipped-objective
//! minibatch updates.
//!
//! Policy: a tanh-output MLP gives the mean of a diagonal Gaussian with a learned, state-independent
//! log-std; actions are sampled from it and clipped to [-1, 1] by the environment step. A separate MLP
//! estimates the value. Observations are normalised by running statistics, rewards scaled by the running
//! standard deviation of the discounted return (as Stable-Baselines3's `VecNormalize`). Crashes end the
//! return; time-limit and success truncations bootstrap from the value of the final observation.
//!
//! Every random draw (action noise, minibatch order, the rollout's environments) comes from
//! `(seed, update index)`, so a run resumed from a checkpoint continues bit-for-bit.

use std::time::Instant;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint::Checkpoint;
use crate::error::LearnError;
use crate::mlp::{Mlp, MlpSpec, MlpWeights, OutputActivation, tensor_to_vec};
use crate::normalize::RunningNorm;
use crate::sgdr::Schedule;
use crate::task::{StepEnd, VecTask};

/// Where rollout actions and values are computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutInference {
    /// Plain-Rust MLP forward over `rayon`, weights copied from the learner once per update.
    Rust,
    /// One batched LibTorch forward per step.
    Torch,
}

/// Where the learner's tensors live.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LearnDevice {
    /// The CPU (bit-reproducible for a given thread count).
    Cpu,
    /// The first CUDA GPU if LibTorch finds one (build with `--features cuda`), else the CPU.
    CudaIfAvailable,
}

impl LearnDevice {
    /// The tch device.
    pub fn tch(self) -> Device {
        match self {
            Self::Cpu => Device::Cpu,
            Self::CudaIfAvailable => Device::cuda_if_available(),
        }
    }
}

/// PPO hyperparameters. Defaults follow the paper (250-step rollouts, 3-layer MLPs) and the public
/// settings of UZH's Flightmare/agile-flight PPO (γ 0.99, λ 0.95, clip 0.2, lr 3e-4, 0.5 gradient-norm
/// clip, value coefficient 0.5); widths, env count and update count are scaled per preset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Parallel environments (paper: 100).
    pub n_envs: usize,
    /// Steps per environment per rollout (paper: 250).
    pub rollout_steps: usize,
    /// Number of updates (paper: 8000).
    pub updates: usize,
    /// Discount γ.
    pub gamma: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// Clipping ε of the probability ratio.
    pub clip: f64,
    /// Learning-rate schedule over updates.
    pub lr: Schedule,
    /// Passes over each rollout.
    pub epochs: usize,
    /// Minibatches per pass.
    pub minibatches: usize,
    /// Value-loss coefficient.
    pub value_coef: f64,
    /// Entropy-bonus coefficient.
    pub entropy_coef: f64,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// Stop an update's epochs early once the approximate KL exceeds this (0 = never).
    pub target_kl: f64,
    /// Hidden widths of the policy and value MLPs (3 layers = 2 hidden + output).
    pub hidden: Vec<usize>,
    /// Initial log standard deviation of the action noise (−1.6: σ ≈ 0.2; with σ ≈ 0.6 the random
    /// body rates tumble the quadrotor within a second and PPO first learns to crash early).
    pub init_log_std: f64,
    /// Scale rewards by the running standard deviation of the discounted return.
    pub scale_rewards: bool,
    /// Rollout inference backend. Plain Rust by default: over 899 updates of the quick preset the two
    /// backends took the same time per update (0.776 s Rust, 0.781 s LibTorch: the batched forward is
    /// faster, but LibTorch's OpenMP threads then slow the rayon simulator and the learner), and the
    /// Rust path keeps LibTorch out of the environment loop (docs/benchmarks.md).
    pub inference: RolloutInference,
    /// Learner device.
    pub device: LearnDevice,
    /// Seed of every random choice of training.
    pub seed: u64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            n_envs: 100,
            rollout_steps: 250,
            updates: 8000,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            lr: Schedule::Constant { lr: 3e-4 },
            epochs: 5,
            minibatches: 4,
            value_coef: 0.5,
            entropy_coef: 0.0,
            max_grad_norm: 0.5,
            target_kl: 0.0,
            hidden: vec![256, 256],
            init_log_std: -1.6,
            scale_rewards: true,
            inference: RolloutInference::Rust,
            device: LearnDevice::Cpu,
            seed: 1,
        }
    }
}

impl PpoConfig {
    /// Checks ranges; the error names the field (`teacher.ppo.<field>`).
    pub fn validate(&self) -> Result<(), LearnError> {
        let bad = |field, value: String, allowed| Err(LearnError::Hyper { field, value, allowed });
        if self.n_envs == 0 {
            return bad("teacher.ppo.n_envs", self.n_envs.to_string(), "≥ 1");
        }
        if self.rollout_steps == 0 {
            return bad("teacher.ppo.rollout_steps", self.rollout_steps.to_string(), "≥ 1");
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("teacher.ppo.gamma", self.gamma.to_string(), "[0, 1]");
        }
        if !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("teacher.ppo.gae_lambda", self.gae_lambda.to_string(), "[0, 1]");
        }
        if !(self.clip > 0.0 && self.clip < 1.0) {
            return bad("teacher.ppo.clip", self.clip.to_string(), "(0, 1)");
        }
        if self.epochs == 0 {
            return bad("teacher.ppo.epochs", self.epochs.to_string(), "≥ 1");
        }
        let batch = self.n_envs * self.rollout_steps;
        if self.minibatches == 0 || self.minibatches > batch {
            return bad("teacher.ppo.minibatches", self.minibatches.to_string(), "1 ..= n_envs × rollout_steps");
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad("teacher.ppo.hidden", format!("{:?}", self.hidden), "one or more widths ≥ 1");
        }
        if self.max_grad_norm.is_nan() || self.max_grad_norm <= 0.0 {
            return bad("teacher.ppo.max_grad_norm", self.max_grad_norm.to_string(), "> 0");
        }
        Ok(())
    }
}

/// Advantages and returns by GAE(λ). Arrays are `[t][env]` flattened (`t * n_envs + env`): `values`
/// holds V(s_t), `next_values` V(s_{t+1}) as seen by the learner, `cont` is 0 where the episode ended at
/// step t (its `next_values` are then ignored) and 1 elsewhere. Returns `(advantages, returns)`.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    cont: &[f32],
    n_envs: usize,
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let n = rewards.len();
    let steps = n / n_envs;
    let mut adv = vec![0.0f32; n];
    let (g, gl) = (gamma as f32, (gamma * lambda) as f32);
    for e in 0..n_envs {
        let mut running = 0.0f32;
        for t in (0..steps).rev() {
            let i = t * n_envs + e;
            let delta = rewards[i] + g * next_values[i] * cont[i] - values[i];
            running = delta + gl * cont[i] * running;
            adv[i] = running;
        }
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

/// Log-density of `a` under the diagonal Gaussian `N(mean, exp(log_std)²)`, summed over dimensions.
fn gaussian_log_prob(a: &[f32], mean: &[f32], log_std: &[f32]) -> f32 {
    const HALF_LN_2PI: f32 = 0.918_938_5;
    a.iter().zip(mean).zip(log_std).map(|((&a, &m), &ls)| -0.5 * ((a - m) / ls.exp()).powi(2) - ls - HALF_LN_2PI).sum()
}

/// The teacher's networks: policy mean, value, log-std, in one var store.
#[derive(Debug)]
pub struct ActorCritic {
    /// All trainable variables (`actor.l*`, `critic.l*`, `log_std`).
    pub vs: nn::VarStore,
    /// Policy-mean MLP (tanh output).
    pub actor: Mlp,
    /// Value MLP.
    pub critic: Mlp,
    /// Learned log standard deviation, `[act_dim]`.
    pub log_std: Tensor,
    /// Policy-mean spec.
    pub actor_spec: MlpSpec,
    /// Value spec.
    pub critic_spec: MlpSpec,
}

impl ActorCritic {
    /// Fresh networks, initialised from the LibTorch generator; the policy mean starts at
    /// `init_mean` (e.g. the hover action) through the output bias.
    pub fn new(obs_dim: usize, init_mean: &[f32], hidden: &[usize], init_log_std: f64, device: Device) -> Self {
        let act_dim = init_mean.len();
        let vs = nn::VarStore::new(device);
        let actor_spec =
            MlpSpec { input: obs_dim, hidden: hidden.to_vec(), output: act_dim, activation: OutputActivation::Tanh };
        let critic_spec =
            MlpSpec { input: obs_dim, hidden: hidden.to_vec(), output: 1, activation: OutputActivation::Identity };
        let root = vs.root();
        let actor = Mlp::new(&(&root / "actor"), &actor_spec, 0.01);
        let critic = Mlp::new(&(&root / "critic"), &critic_spec, 1.0);
        let log_std = root.var("log_std", &[act_dim as i64], nn::Init::Const(init_log_std));
        let bias: Vec<f32> = init_mean.iter().map(|m| m.clamp(-0.99, 0.99).atanh()).collect();
        if let Some(mut b) = vs.variables().get(&format!("actor.l{}.bias", hidden.len())).map(Tensor::shallow_clone) {
            tch::no_grad(|| b.copy_(&Tensor::from_slice(&bias)));
        }
        Self { vs, actor, critic, log_std, actor_spec, critic_spec }
    }
}

/// What one update did (a row of the training log).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Update index (from 0).
    pub update: usize,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Learning rate used.
    pub lr: f64,
    /// Episodes that ended in this rollout.
    pub episodes: usize,
    /// Their mean undiscounted return.
    pub mean_return: f64,
    /// Fraction of them that succeeded.
    pub success_rate: f64,
    /// Fraction that crashed.
    pub crash_rate: f64,
    /// Their mean speed, m/s.
    pub mean_speed_mps: f64,
    /// Mean reward per step of the rollout.
    pub mean_reward: f64,
    /// Clipped policy loss (last minibatch mean).
    pub policy_loss: f64,
    /// Value loss.
    pub value_loss: f64,
    /// Policy entropy.
    pub entropy: f64,
    /// Approximate KL(old ‖ new).
    pub approx_kl: f64,
    /// Fraction of samples whose ratio was clipped.
    pub clip_frac: f64,
    /// Mean action standard deviation.
    pub action_std: f64,
    /// Wall time stepping the simulator, s.
    pub sim_s: f64,
    /// Wall time of rollout inference, s.
    pub infer_s: f64,
    /// Wall time of the learner update, s.
    pub learn_s: f64,
}

/// The PPO learner and its state.
#[derive(Debug)]
pub struct Ppo {
    /// Hyperparameters.
    pub cfg: PpoConfig,
    /// Networks.
    pub net: ActorCritic,
    adam: Adam,
    /// Observation statistics.
    pub obs_norm: RunningNorm,
    /// Discounted-return statistics for reward scaling.
    pub ret_norm: RunningNorm,
    /// Updates completed.
    pub update: usize,
    /// Environment steps completed.
    pub env_steps: u64,
}

/// Where [`Ppo::act_and_value`] writes one step's samples.
struct Sampled<'a> {
    actions: &'a mut [f32],
    log_probs: &'a mut [f32],
    values: &'a mut [f32],
}

/// Rollout storage, `[t][env]` flattened.
struct Rollout {
    obs: Vec<f32>,
    raw_obs: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    values: Vec<f32>,
    next_values: Vec<f32>,
    rewards: Vec<f32>,
    cont: Vec<f32>,
}

impl Ppo {
    /// A fresh learner for observations of `obs_dim` values whose policy mean starts at `init_mean`
    /// (one value per action).
    pub fn new(cfg: PpoConfig, obs_dim: usize, init_mean: &[f32]) -> Result<Self, LearnError> {
        cfg.validate()?;
        let net = crate::with_torch_seed(cfg.seed, || {
            ActorCritic::new(obs_dim, init_mean, &cfg.hidden, cfg.init_log_std, cfg.device.tch())
        });
        let adam = Adam::new(net.vs.variables().into_iter().collect(), 1e-5);
        Ok(Self {
            cfg,
            net,
            adam,
            obs_norm: RunningNorm::new(obs_dim, 10.0),
            ret_norm: RunningNorm::new(1, f64::INFINITY),
            update: 0,
            env_steps: 0,
        })
    }

    fn obs_dim(&self) -> usize {
        self.net.actor_spec.input
    }
    fn act_dim(&self) -> usize {
        self.net.actor_spec.output
    }

    /// Runs one rollout on `task` and one update; returns its statistics.
    pub fn iterate(&mut self, task: &mut dyn VecTask) -> Result<UpdateStats, LearnError> {
        if task.obs_dim() != self.obs_dim() {
            return Err(LearnError::ObservationSize { policy: self.obs_dim(), env: task.obs_dim() });
        }
        let mut stats = UpdateStats { update: self.update, lr: self.cfg.lr.lr(self.update), ..Default::default() };
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        rng.set_stream(self.update as u64);
        let rollout = self.collect(task, &mut rng, &mut stats)?;
        let t0 = Instant::now();
        self.obs_norm.update(&rollout.raw_obs);
        self.learn(&rollout, &mut rng, &mut stats)?;
        stats.learn_s = t0.elapsed().as_secs_f64();
        self.update += 1;
        self.env_steps += (self.cfg.n_envs * self.cfg.rollout_steps) as u64;
        stats.env_steps = self.env_steps;
        Ok(stats)
    }

    /// Actions (sampled), log-probs and values for normalised observations `obs` (`n × obs_dim`).
    fn act_and_value(
        &self,
        obs: &[f32],
        weights: Option<&(MlpWeights, MlpWeights)>,
        log_std: &[f32],
        noise: &[f32],
        out: Sampled<'_>,
    ) {
        let Sampled { actions, log_probs, values } = out;
        let (d, a) = (self.obs_dim(), self.act_dim());
        let n = obs.len() / d;
        let mut means = vec![0.0f32; n * a];
        match weights {
            Some((actor, critic)) => {
                let w = actor.spec().max_width().max(critic.spec().max_width());
                means.par_chunks_mut(a).zip(values.par_chunks_mut(1)).zip(obs.par_chunks(d)).for_each_init(
                    || vec![0.0f32; 2 * w],
                    |scratch, ((m, v), o)| {
                        actor.forward(o, scratch, m);
                        critic.forward(o, scratch, v);
                    },
                );
            }
            None => tch::no_grad(|| {
                let x = Tensor::from_slice(obs).reshape([n as i64, d as i64]).to_device(self.net.vs.device());
                means.copy_from_slice(&tensor_to_vec(&self.net.actor.forward(&x)));
                values.copy_from_slice(&tensor_to_vec(&self.net.critic.forward(&x)));
            }),
        }
        for i in 0..n {
            let m = &means[i * a..][..a];
            let act = &mut actions[i * a..][..a];
            for k in 0..a {
                act[k] = m[k] + log_std[k].exp() * noise[i * a + k];
            }
            log_probs[i] = gaussian_log_prob(act, m, log_std);
        }
    }

    /// Values for normalised observations (`n × obs_dim`).
    fn values_of(&self, obs: &[f32], weights: Option<&(MlpWeights, MlpWeights)>) -> Vec<f32> {
        let d = self.obs_dim();
        match weights {
            Some((_, critic)) => obs
                .par_chunks(d)
                .map_init(
                    || vec![0.0f32; 2 * critic.spec().max_width()],
                    |s, o| {
                        let mut v = [0.0f32];
                        critic.forward(o, s, &mut v);
                        v[0]
                    },
                )
                .collect(),
            None => tch::no_grad(|| {
                let x =
                    Tensor::from_slice(obs).reshape([(obs.len() / d) as i64, d as i64]).to_device(self.net.vs.device());
                tensor_to_vec(&self.net.critic.forward(&x))
            }),
        }
    }

    fn collect(
        &mut self,
        task: &mut dyn VecTask,
        rng: &mut ChaCha8Rng,
        stats: &mut UpdateStats,
    ) -> Result<Rollout, LearnError> {
        let (n, d, a, steps) = (self.cfg.n_envs, self.obs_dim(), self.act_dim(), self.cfg.rollout_steps);
        let (gamma, scale) = (self.cfg.gamma, self.cfg.scale_rewards);
        let mut r = Rollout {
            obs: Vec::with_capacity(steps * n * d),
            raw_obs: Vec::with_capacity(steps * n * d),
            actions: vec![0.0; steps * n * a],
            log_probs: vec![0.0; steps * n],
            values: vec![0.0; steps * n],
            next_values: vec![0.0; steps * n],
            rewards: vec![0.0; steps * n],
            cont: vec![0.0; steps * n],
        };
        let weights = match self.cfg.inference {
            RolloutInference::Rust => Some((
                MlpWeights::from_var_store(&self.net.actor_spec, &self.net.vs, "actor")?,
                MlpWeights::from_var_store(&self.net.critic_spec, &self.net.vs, "critic")?,
            )),
            RolloutInference::Torch => None,
        };
        let log_std = tensor_to_vec(&self.net.log_std);
        stats.action_std = log_std.iter().map(|l| f64::from(l.exp())).sum::<f64>() / a as f64;
        let env_seed = self.cfg.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ self.update as u64;
        let mut obs = task.reset(env_seed).to_vec();
        let mut discounted = vec![0.0f64; n];
        let (mut finished, mut sum_ret, mut succ, mut crash, mut speed) = (0usize, 0.0, 0usize, 0usize, 0.0);
        let mut noise = vec![0.0f32; n * a];
        let mut reward_sum = 0.0f64;
        for t in 0..steps {
            let t_inf = Instant::now();
            r.raw_obs.extend_from_slice(&obs);
            let mut o = obs.clone();
            self.obs_norm.apply_rows(&mut o);
            noise.iter_mut().for_each(|z| *z = StandardNormal.sample(rng));
            let out = Sampled {
                actions: &mut r.actions[t * n * a..][..n * a],
                log_probs: &mut r.log_probs[t * n..][..n],
                values: &mut r.values[t * n..][..n],
            };
            self.act_and_value(&o, weights.as_ref(), &log_std, &noise, out);
            r.obs.extend_from_slice(&o);
            let clipped: Vec<f32> = r.actions[t * n * a..][..n * a].iter().map(|x| x.clamp(-1.0, 1.0)).collect();
            stats.infer_s += t_inf.elapsed().as_secs_f64();

            let t_sim = Instant::now();
            let out = task.step(&clipped)?;
            stats.sim_s += t_sim.elapsed().as_secs_f64();
            let t_inf = Instant::now();
            for f in out.finished {
                finished += 1;
                sum_ret += f.episode_return;
                succ += usize::from(f.success);
                crash += usize::from(f.crash);
                speed += f.mean_speed_mps;
            }
            // Truncated episodes bootstrap from their final observation.
            let truncated: Vec<usize> = (0..n).filter(|&i| out.ends[i] == StepEnd::Truncated).collect();
            let mut final_values = vec![0.0f32; n];
            if !truncated.is_empty() {
                let mut fo: Vec<f32> =
                    truncated.iter().flat_map(|&i| out.final_obs[i * d..][..d].iter().copied()).collect();
                self.obs_norm.apply_rows(&mut fo);
                for (&i, v) in truncated.iter().zip(self.values_of(&fo, weights.as_ref())) {
                    final_values[i] = v;
                }
            }
            for (acc, &raw) in discounted.iter_mut().zip(out.rewards) {
                reward_sum += f64::from(raw);
                *acc = *acc * gamma + f64::from(raw);
            }
            if scale {
                let d64: Vec<f32> = discounted.iter().map(|&x| x as f32).collect();
                self.ret_norm.update(&d64);
            }
            let sd = if scale { (self.ret_norm.var[0] + 1e-8).sqrt() as f32 } else { 1.0 };
            for i in 0..n {
                let k = t * n + i;
                let end = out.ends[i];
                r.rewards[k] = out.rewards[i] / sd;
                if end == StepEnd::Truncated {
                    r.rewards[k] += gamma as f32 * final_values[i];
                }
                r.cont[k] = if end == StepEnd::Running { 1.0 } else { 0.0 };
                if end != StepEnd::Running {
                    discounted[i] = 0.0;
                }
            }
            obs.clear();
            obs.extend_from_slice(out.obs);
            stats.infer_s += t_inf.elapsed().as_secs_f64();
        }
        // V(s_{t+1}): the next step's values, and for the last step the values of the final observations.
        let t_inf = Instant::now();
        let mut last = obs;
        self.obs_norm.apply_rows(&mut last);
        let last_values = self.values_of(&last, weights.as_ref());
        r.next_values[..(steps - 1) * n].copy_from_slice(&r.values[n..]);
        r.next_values[(steps - 1) * n..].copy_from_slice(&last_values);
        stats.infer_s += t_inf.elapsed().as_secs_f64();
        stats.episodes = finished;
        if finished > 0 {
            let f = finished as f64;
            (stats.mean_return, stats.success_rate, stats.crash_rate, stats.mean_speed_mps) =
                (sum_ret / f, succ as f64 / f, crash as f64 / f, speed / f);
        }
        stats.mean_reward = reward_sum / (n * steps) as f64;
        Ok(r)
    }

    fn learn(&mut self, r: &Rollout, rng: &mut ChaCha8Rng, stats: &mut UpdateStats) -> Result<(), LearnError> {
        let (n, d, a) = (self.cfg.n_envs, self.obs_dim(), self.act_dim());
        let (adv, ret) = gae(&r.rewards, &r.values, &r.next_values, &r.cont, n, self.cfg.gamma, self.cfg.gae_lambda);
        let batch = adv.len();
        let dev = self.net.vs.device();
        let obs = Tensor::from_slice(&r.obs).reshape([batch as i64, d as i64]).to_device(dev);
        let actions = Tensor::from_slice(&r.actions).reshape([batch as i64, a as i64]).to_device(dev);
        let old_logp = Tensor::from_slice(&r.log_probs).to_device(dev);
        let adv = Tensor::from_slice(&adv).to_device(dev);
        let ret = Tensor::from_slice(&ret).to_device(dev);
        let mb = batch / self.cfg.minibatches;
        let lr = stats.lr;
        let half_ln_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let mut order: Vec<i64> = (0..batch as i64).collect();
        'epochs: for _ in 0..self.cfg.epochs {
            order.shuffle(rng);
            for chunk in order.chunks_exact(mb) {
                let idx = Tensor::from_slice(chunk).to_device(dev);
                let (o, act, olp, ad, rt) = (
                    obs.index_select(0, &idx),
                    actions.index_select(0, &idx),
                    old_logp.index_select(0, &idx),
                    adv.index_select(0, &idx),
                    ret.index_select(0, &idx),
                );
                let ad = (&ad - ad.mean(Kind::Float)) / (ad.std(true) + 1e-8);
                let mean = self.net.actor.forward(&o);
                let log_std = &self.net.log_std;
                let logp =
                    ((&act - &mean) / log_std.exp()).pow_tensor_scalar(2).g_mul_scalar(-0.5) - log_std - half_ln_2pi;
                let logp = logp.sum_dim_intlist([1i64].as_slice(), false, Kind::Float);
                let log_ratio = &logp - &olp;
                let ratio = log_ratio.exp();
                let pg1 = -&ad * &ratio;
                let pg2 = -&ad * ratio.clamp(1.0 - self.cfg.clip, 1.0 + self.cfg.clip);
                let policy_loss = pg1.max_other(&pg2).mean(Kind::Float);
                let value = self.net.critic.forward(&o).squeeze_dim(1);
                let value_loss = (&value - &rt).pow_tensor_scalar(2).mean(Kind::Float) * 0.5;
                let entropy = (log_std + 0.5 + half_ln_2pi).sum(Kind::Float);
                let loss = &policy_loss + &value_loss * self.cfg.value_coef - &entropy * self.cfg.entropy_coef;
                let loss_value = loss.double_value(&[]);
                if !loss_value.is_finite() {
                    return Err(LearnError::Diverged { update: self.update, what: "the PPO loss" });
                }
                self.adam.zero_grad();
                loss.backward();
                self.adam.clip_grad_norm(self.cfg.max_grad_norm)?;
                self.adam.step(lr);
                tch::no_grad(|| {
                    stats.approx_kl = ((&ratio - 1.0) - &log_ratio).mean(Kind::Float).double_value(&[]);
                    stats.clip_frac =
                        (&ratio - 1.0).abs().gt(self.cfg.clip).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
                });
                stats.policy_loss = policy_loss.double_value(&[]);
                stats.value_loss = value_loss.double_value(&[]);
                stats.entropy = entropy.double_value(&[]);
                if self.cfg.target_kl > 0.0 && stats.approx_kl > self.cfg.target_kl {
                    break 'epochs;
                }
            }
        }
        Ok(())
    }

    /// The policy as plain-Rust weights with its observation statistics.
    pub fn policy(&self) -> Result<crate::teacher::TeacherPolicy, LearnError> {
        crate::teacher::TeacherPolicy::new(
            MlpWeights::from_var_store(&self.net.actor_spec, &self.net.vs, "actor")?,
            self.obs_norm.clone(),
        )
    }

    /// Everything needed to resume training or to fly the policy, as a checkpoint.
    pub fn checkpoint(&self) -> Result<Checkpoint, LearnError> {
        let mut c = Checkpoint::default();
        c.put_vars(&self.net.vs);
        for (name, t) in self.adam.state() {
            c.put_f32(name, t.size().iter().map(|&s| s as usize).collect(), tensor_to_vec(&t));
        }
        crate::teacher::put_norm(&mut c, "obs_norm", &self.obs_norm);
        crate::teacher::put_norm(&mut c, "ret_norm", &self.ret_norm);
        let m = &mut c.metadata;
        m.insert("format".into(), crate::teacher::FORMAT.into());
        m.insert("actor".into(), toml_line(&self.net.actor_spec));
        m.insert("ppo".into(), toml::to_string(&self.cfg).unwrap_or_default());
        m.insert("update".into(), self.update.to_string());
        m.insert("env_steps".into(), self.env_steps.to_string());
        m.insert("adam_steps".into(), self.adam.steps.to_string());
        Ok(c)
    }

    /// Restores a learner from [`Ppo::checkpoint`] output (`cfg` may change `updates`; the network
    /// shapes must match).
    pub fn resume(cfg: PpoConfig, c: &Checkpoint, path: &std::path::Path) -> Result<Self, LearnError> {
        let spec = crate::teacher::actor_spec(c, path)?;
        let mut ppo = Self::new(cfg, spec.input, &vec![0.0; spec.output])?;
        if ppo.net.actor_spec != spec {
            return Err(LearnError::Checkpoint {
                path: path.to_path_buf(),
                why: format!("network {spec:?} differs from the configured {:?}", ppo.net.actor_spec),
            });
        }
        c.load_vars(&ppo.net.vs)?;
        let parse = |key: &str| c.meta_parse::<u64>(path, key);
        ppo.adam.restore(parse("adam_steps")? as i64, |name| c.f32s(name))?;
        ppo.obs_norm = crate::teacher::get_norm(c, "obs_norm")?;
        ppo.ret_norm = crate::teacher::get_norm(c, "ret_norm")?;
        ppo.update = parse("update")? as usize;
        ppo.env_steps = parse("env_steps")?;
        Ok(ppo)
    }
}

fn toml_line(spec: &MlpSpec) -> String {
    toml::to_string(spec).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two envs, three steps; env 1's episode ends at t = 1. Hand-computed with γ = 0.5, λ = 0.5.
    #[test]
    fn gae_matches_a_hand_computed_example() {
        let rewards = [1.0, 2.0, 0.0, 1.0, 1.0, 0.0];
        let values = [0.5, 1.0, 1.0, 0.0, 2.0, 1.0];
        // next_values[t] = values[t + 1], last row bootstraps 4 and 2.
        let next_values = [1.0, 0.0, 2.0, 1.0, 4.0, 2.0];
        let cont = [1.0, 1.0, 1.0, 0.0, 1.0, 1.0];
        let (adv, ret) = gae(&rewards, &values, &next_values, &cont, 2, 0.5, 0.5);
        // env 0: δ2 = 1 + 2 − 2 = 1 → A2 = 1; δ1 = 0 + 1 − 1 = 0 → A1 = 0.25; δ0 = 1 + 0.5 − 0.5 = 1 → A0 = 1.0625.
        // env 1: δ2 = 0 + 1 − 1 = 0 → A2 = 0; δ1 = 1 − 0 = 1 (ends) → A1 = 1; δ0 = 2 + 0 − 1 = 1 → A0 = 1.25.
        let want = [1.0625, 1.25, 0.25, 1.0, 1.0, 0.0];
        for (a, w) in adv.iter().zip(want) {
            assert!((a - w).abs() < 1e-6, "{adv:?}");
        }
        for ((r, a), v) in ret.iter().zip(&adv).zip(values) {
            assert_eq!(*r, a + v);
        }
    }

    #[test]
    fn log_prob_matches_the_closed_form() {
        let lp = gaussian_log_prob(&[0.3, -1.0], &[0.0, -0.5], &[0.0, (0.5f32).ln()]);
        let want = -0.5 * 0.09 - 0.918_938_5 + (-0.5 * 1.0 - (0.5f32).ln() - 0.918_938_5);
        assert!((lp - want).abs() < 1e-6);
    }

    /// 1-D reaching: obs = [x, v], action = acceleration; reward −|x| − 0.1|v| per step, 40-step
    /// episodes from x₀ ~ U(−1, 1). Holding still scores about −20; reaching the origin about −5.
    struct Reach {
        x: Vec<f32>,
        v: Vec<f32>,
        t: Vec<u32>,
        ret: Vec<f64>,
        rng: ChaCha8Rng,
        obs: Vec<f32>,
        final_obs: Vec<f32>,
        rewards: Vec<f32>,
        ends: Vec<StepEnd>,
        finished: Vec<crate::task::Finished>,
    }

    impl Reach {
        fn new(n: usize) -> Self {
            Self {
                x: vec![0.0; n],
                v: vec![0.0; n],
                t: vec![0; n],
                ret: vec![0.0; n],
                rng: ChaCha8Rng::seed_from_u64(0),
                obs: vec![0.0; 2 * n],
                final_obs: vec![0.0; 2 * n],
                rewards: vec![0.0; n],
                ends: vec![StepEnd::Running; n],
                finished: Vec::new(),
            }
        }
        fn start(&mut self, i: usize) {
            use rand::Rng;
            self.x[i] = self.rng.random_range(-1.0..1.0);
            self.v[i] = 0.0;
            self.t[i] = 0;
            self.ret[i] = 0.0;
        }
        fn write_obs(&mut self, i: usize) {
            self.obs[2 * i] = self.x[i];
            self.obs[2 * i + 1] = self.v[i];
        }
    }

    impl VecTask for Reach {
        fn n_envs(&self) -> usize {
            self.x.len()
        }
        fn obs_dim(&self) -> usize {
            2
        }
        fn act_dim(&self) -> usize {
            1
        }
        fn reset(&mut self, seed: u64) -> &[f32] {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
            for i in 0..self.x.len() {
                self.start(i);
                self.write_obs(i);
            }
            &self.obs
        }
        fn step(&mut self, actions: &[f32]) -> Result<crate::task::TaskStep<'_>, LearnError> {
            self.finished.clear();
            for (i, &accel) in actions.iter().enumerate() {
                self.v[i] = (self.v[i] + 0.1 * accel).clamp(-1.0, 1.0);
                self.x[i] += 0.1 * self.v[i];
                self.t[i] += 1;
                let r = -self.x[i].abs() - 0.1 * self.v[i].abs();
                self.rewards[i] = r;
                self.ret[i] += f64::from(r);
                self.write_obs(i);
                self.ends[i] = StepEnd::Running;
                if self.t[i] == 40 {
                    self.ends[i] = StepEnd::Truncated;
                    self.final_obs[2 * i..2 * i + 2].copy_from_slice(&self.obs[2 * i..2 * i + 2]);
                    self.finished.push(crate::task::Finished {
                        episode_return: self.ret[i],
                        steps: 40,
                        ..Default::default()
                    });
                    self.start(i);
                    self.write_obs(i);
                }
            }
            Ok(crate::task::TaskStep {
                obs: &self.obs,
                rewards: &self.rewards,
                ends: &self.ends,
                final_obs: &self.final_obs,
                finished: &self.finished,
            })
        }
    }

    fn reach_cfg(inference: RolloutInference) -> PpoConfig {
        PpoConfig {
            n_envs: 16,
            rollout_steps: 80,
            updates: 25,
            hidden: vec![32, 32],
            lr: Schedule::Constant { lr: 3e-3 },
            epochs: 4,
            minibatches: 4,
            inference,
            seed: 7,
            ..Default::default()
        }
    }

    #[test]
    fn learns_the_reaching_task() {
        for inference in [RolloutInference::Rust, RolloutInference::Torch] {
            let cfg = reach_cfg(inference);
            let mut task = Reach::new(cfg.n_envs);
            let mut ppo = Ppo::new(cfg.clone(), 2, &[0.0]).unwrap();
            let first = ppo.iterate(&mut task).unwrap().mean_return;
            let mut last = Vec::new();
            for _ in 1..cfg.updates {
                last.push(ppo.iterate(&mut task).unwrap().mean_return);
            }
            let late = last[last.len() - 5..].iter().sum::<f64>() / 5.0;
            assert!(first < -12.0, "{inference:?}: an untrained policy scores about −20, got {first}");
            assert!(late > -8.0, "{inference:?}: mean return of the last 5 updates {late} (first {first})");
        }
    }

    #[test]
    fn resuming_from_a_checkpoint_is_exact() {
        let cfg = PpoConfig { updates: 4, ..reach_cfg(RolloutInference::Rust) };
        let dir = std::env::temp_dir().join(format!("evpilot-ppo-resume-{}", std::process::id()));
        let path = dir.join("ckpt.safetensors");
        let mut task = Reach::new(cfg.n_envs);
        let mut straight = Ppo::new(cfg.clone(), 2, &[0.0]).unwrap();
        for _ in 0..4 {
            straight.iterate(&mut task).unwrap();
        }
        let mut first = Ppo::new(cfg.clone(), 2, &[0.0]).unwrap();
        for _ in 0..2 {
            first.iterate(&mut task).unwrap();
        }
        first.checkpoint().unwrap().save(&path).unwrap();
        drop(first);
        let loaded = Checkpoint::load(&path).unwrap();
        let mut resumed = Ppo::resume(cfg, &loaded, &path).unwrap();
        assert_eq!(resumed.checkpoint().unwrap(), loaded, "load → save gives the same checkpoint");
        for _ in 0..2 {
            resumed.iterate(&mut task).unwrap();
        }
        assert_eq!(resumed.checkpoint().unwrap(), straight.checkpoint().unwrap());
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// The device path: on a machine without a GPU (or a build without the `cuda` feature) it falls
    /// back to the CPU; with one, the same update runs there.
    #[test]
    fn cuda_if_available_trains_on_whatever_device_there_is() {
        let dev = LearnDevice::CudaIfAvailable.tch();
        assert_eq!(dev.is_cuda(), tch::Cuda::is_available());
        let cfg = PpoConfig { device: LearnDevice::CudaIfAvailable, updates: 2, ..reach_cfg(RolloutInference::Torch) };
        let mut task = Reach::new(cfg.n_envs);
        let mut ppo = Ppo::new(cfg, 2, &[0.0]).unwrap();
        assert_eq!(ppo.net.vs.device(), dev);
        for _ in 0..2 {
            assert!(ppo.iterate(&mut task).unwrap().value_loss.is_finite());
        }
        assert!(ppo.checkpoint().unwrap().f32s("log_std").is_ok());
    }

    #[test]
    fn bad_hyperparameters_name_the_field() {
        let cfg = PpoConfig { gamma: 1.5, ..Default::default() };
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("teacher.ppo.gamma") && err.contains("[0, 1]"), "{err}");
    }
}
