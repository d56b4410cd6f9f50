//! `evpilot sim`: fly the scripted hover-and-go controller in one forest and write the trajectory
//! (CSV) and a top-down plot (SVG).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use evpilot_sim::controller::HoverAndGo;
use evpilot_sim::plot::{Flight, top_down_svg};
use evpilot_sim::{Env, EnvModel, trajectory};

use crate::pipeline::{PipelineConfig, pick_scenario};

/// Arguments of `evpilot sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    /// Run config (TOML).
    #[arg(long, default_value = "configs/quick.toml")]
    pub config: PathBuf,
    /// Seed of the training forest and command (ignored with `--test-forest`).
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Control steps to fly at most (50 Hz).
    #[arg(long, default_value_t = 500)]
    pub steps: u32,
    /// Fly test forest 0..20 of the paper's test set instead of a seeded training forest.
    #[arg(long)]
    pub test_forest: Option<usize>,
    /// Output directory (default `runs/<name>/sim-seed<seed>` or `.../sim-test<k>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs `evpilot sim`.
pub fn run(args: &SimArgs) -> Result<()> {
    let mut cfg = PipelineConfig::load(&args.config)?;
    anyhow::ensure!(args.steps >= 1, "--steps must be at least 1");
    cfg.sim.task.max_steps = args.steps;
    cfg.sim.task.end_on_success = false;
    let model = EnvModel::new(cfg.sim.clone())?;
    let (scenario, label) = pick_scenario(&model, args.test_forest, args.seed)?;
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(&cfg.name).join(format!("sim-{label}")));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;

    let mut env = Env::new(model, scenario);
    let ctl = HoverAndGo::default();
    let samples = env.fly(&mut ctl.clone())?;
    let stats = env.state().stats;

    let csv = out.join("trajectory.csv");
    trajectory::write_csv(&csv, &samples).with_context(|| format!("writing {}", csv.display()))?;
    let svg = out.join("topdown.svg");
    let crashed = stats.done.is_some_and(|d| d.is_crash());
    let title = format!("{label}: {} trees, hover-and-go at {:.1} m/s", env.state().scenario.forest.trees().len(), {
        let c = env.state().scenario.command_world_mps;
        c[0].hypot(c[1])
    });
    top_down_svg(&svg, &title, &env.state().scenario.forest, &[Flight { samples: &samples, crashed }])?;
    println!(
        "{label}: {} steps, end {}, progress {:.1} m, mean speed {:.2} m/s, return {:.2}",
        stats.steps,
        stats.end_label(),
        stats.progress_m,
        stats.mean_speed_mps(),
        stats.episode_return()
    );
    println!("wrote {} and {}", csv.display(), svg.display());
    Ok(())
}
