//! `evpilot dagger`: the DAgger baselines with online event rendering, on the `[online]` budget —
//! `--from scratch` ("DAgger", into `runs/<name>/dagger/`) or `--from offline` ("BC+DAgger", into
//! `runs/<name>/bc-dagger/`) — then the student flown on the 20 test forests with online rendering.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use evpilot_learn::dagger::{self, Start};
use evpilot_sim::EnvModel;
use evpilot_sim::render::frames_rendered;

use crate::online_cmd::OnlineTraining;
use crate::pipeline::{PipelineConfig, Stage, StageDeps, eval_student_to_dir, progress_bar};

/// Where the baseline starts (command-line form of [`Start`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DaggerStart {
    /// Fresh networks: "DAgger".
    Scratch,
    /// The offline student: "BC+DAgger".
    Offline,
}

impl DaggerStart {
    fn start(self) -> Start {
        match self {
            Self::Scratch => Start::Scratch,
            Self::Offline => Start::Offline,
        }
    }

    /// The stage directory name.
    pub fn stage(self) -> &'static str {
        match self {
            Self::Scratch => "dagger",
            Self::Offline => "bc-dagger",
        }
    }

    fn label(self) -> &'static str {
        match self {
            Self::Scratch => "DAgger (online rendering)",
            Self::Offline => "BC+DAgger (online rendering)",
        }
    }
}

/// Arguments of `evpilot dagger`.
#[derive(Debug, clap::Args)]
pub struct DaggerArgs {
    /// Run config (TOML), e.g. `configs/quick.toml`.
    #[arg(long)]
    pub config: PathBuf,
    /// Directory that holds run directories.
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// Start from fresh networks (DAgger) or from the offline student (BC+DAgger).
    #[arg(long, value_enum, default_value = "offline")]
    pub from: DaggerStart,
    /// Seed the rollouts, updates and fresh networks with this instead of the config's `seed`, into
    /// `<stage>-seed<N>/`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Continue from the last round checkpoint of an interrupted run instead of starting over.
    #[arg(long)]
    pub resume: bool,
    /// Train again even when the stage's output exists for the same config hash.
    #[arg(long)]
    pub force: bool,
}

/// Runs `evpilot dagger`.
pub fn run(args: &DaggerArgs) -> Result<()> {
    let cfg = PipelineConfig::load(&args.config)?;
    let run_dir = args.runs_dir.join(&cfg.name);
    let (dir, s) = dagger_stage(&cfg, &run_dir, args.from, args.seed, args.resume, args.force)?;
    print!("{}", s.lines());
    println!("student: {}", dagger::student_path(&dir).display());
    Ok(())
}

/// Trains and evaluates the baseline unless done for the config hash; `seed` replaces the config's;
/// with `resume`, an interrupted run of the same config continues from its last round.
pub fn dagger_stage(
    cfg: &PipelineConfig,
    run_dir: &Path,
    from: DaggerStart,
    seed: Option<u64>,
    resume: bool,
    force: bool,
) -> Result<(PathBuf, OnlineTraining)> {
    let name = &crate::online_cmd::seeded_name(from.stage().to_owned(), seed);
    let hash = cfg.stage_hash(StageDeps::DAGGER)?;
    let stage = Stage::new(run_dir, name, &hash);
    if !force && let Some(summary) = stage.finished_summary()? {
        tracing::info!("stage {name}: output exists for config {hash}, skipped");
        return Ok((stage.dir, summary));
    }
    let off = crate::offline_cmd::finished_offline(cfg, run_dir)?;
    let model = EnvModel::new(cfg.sim.clone())?;
    let teacher = crate::offline_cmd::run_teacher(run_dir)?;
    let bar = progress_bar(
        cfg.online.rounds,
        &format!("{name} {{bar:30}} {{pos}}/{{len}} rounds [{{elapsed}} < {{eta}}] {{msg}}"),
    );
    let frames_before = frames_rendered();
    let key = cfg.stage_hash_without(StageDeps::DAGGER, |c| c.online.rounds = 0)?;
    let resume = stage.start(resume, &key, cfg.online.rounds)?;
    let student = off.student;
    let out = dagger::train(
        &model,
        &teacher,
        &student,
        from.start(),
        &cfg.online,
        &cfg.dagger,
        seed.unwrap_or(cfg.seed),
        &stage.dir,
        resume,
        &mut |r| {
            bar.set_position(r.round as u64 + 1);
            bar.set_message(format!("share {:.2} action MSE {:.4} loss {:.4}", r.share, r.action_mse, r.online_loss));
        },
    )
    .with_context(|| format!("training {}", from.label()))?;
    bar.finish();
    let frames = frames_rendered() - frames_before;
    let (report, eval_wall_s) =
        eval_student_to_dir(&model, from.label(), &dagger::student_path(&stage.dir), &stage.dir.join("eval"))?;
    let summary = OnlineTraining {
        train_wall_s: out.wall_s,
        phases: out.phases,
        env_steps: out.env_steps,
        frames_rendered: frames,
        eval_wall_s,
        eval: report,
    };
    stage.finish(&summary)?;
    Ok((stage.dir, summary))
}
