//! `evpilot bench ppo`: PPO throughput on the forest task (environment steps per second including the
//! learner) and its split into simulation, rollout inference and update, for both rollout inference
//! backends (plain Rust over rayon vs one batched LibTorch forward per step) in the same run.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use evpilot_learn::ppo::{Ppo, RolloutInference, UpdateStats};
use evpilot_learn::task::ForestTask;
use evpilot_sim::EnvModel;

use crate::pipeline::PipelineConfig;

/// Arguments of `evpilot bench ppo`.
#[derive(Debug, Args)]
pub struct BenchPpoArgs {
    /// Run config (TOML) whose `[teacher.ppo]` sizes to use.
    #[arg(long, default_value = "configs/quick.toml")]
    pub config: PathBuf,
    /// Timed updates per backend (after one warm-up update).
    #[arg(long, default_value_t = 3)]
    pub updates: usize,
}

/// Runs `evpilot bench ppo`.
pub fn ppo(args: &BenchPpoArgs) -> Result<()> {
    anyhow::ensure!(args.updates >= 1, "--updates must be at least 1");
    let cfg = PipelineConfig::load(&args.config)?;
    let model = EnvModel::new(cfg.sim.clone())?;
    let p = &cfg.teacher.ppo;
    println!(
        "PPO on the forest task: {} envs × {} steps per update, MLP {:?}, {} epochs × {} minibatches, {} threads",
        p.n_envs,
        p.rollout_steps,
        p.hidden,
        p.epochs,
        p.minibatches,
        rayon::current_num_threads()
    );
    let mut infer = Vec::new();
    for backend in [RolloutInference::Rust, RolloutInference::Torch] {
        let ppo_cfg = evpilot_learn::ppo::PpoConfig { inference: backend, ..p.clone() };
        let mut ppo = Ppo::new(ppo_cfg, model.obs_dim(), &model.hover_action())?;
        let mut task = ForestTask::new(model.clone(), p.n_envs);
        ppo.iterate(&mut task)?;
        let t0 = Instant::now();
        let mut sum = UpdateStats::default();
        for _ in 0..args.updates {
            let s = ppo.iterate(&mut task)?;
            (sum.sim_s, sum.infer_s, sum.learn_s) =
                (sum.sim_s + s.sim_s, sum.infer_s + s.infer_s, sum.learn_s + s.learn_s);
        }
        let wall = t0.elapsed().as_secs_f64();
        let steps = (args.updates * p.n_envs * p.rollout_steps) as f64;
        println!(
            "{backend:?} rollout inference: {:.0} env-steps/s with the learner; per update sim {:.3} s, inference {:.3} s, \
             update {:.3} s ({:.0} % / {:.0} % / {:.0} %)",
            steps / wall,
            sum.sim_s / args.updates as f64,
            sum.infer_s / args.updates as f64,
            sum.learn_s / args.updates as f64,
            100.0 * sum.sim_s / wall,
            100.0 * sum.infer_s / wall,
            100.0 * sum.learn_s / wall
        );
        infer.push(sum.infer_s);
    }
    println!("rollout inference, Torch / Rust time: {:.2}×", infer[1] / infer[0]);
    Ok(())
}
