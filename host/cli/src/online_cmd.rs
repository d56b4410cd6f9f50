//! `evpilot online`: online approximate imitation learning from the run's offline student, in the
//! state-only simulator (no event rendered: checked with the renderer's frame counter), then the
//! fine-tuned event student flown on the 20 test forests with online rendering. Output in
//! `runs/<name>/online/` (`online-no-align/` with `--no-offline-align`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use evpilot_learn::dataset::Dataset;
use evpilot_learn::eval::EvalReport;
use evpilot_learn::online::{self, AlignSet, OnlineFiles, Trainable};
use evpilot_learn::phases::Phases;
use evpilot_sim::EnvModel;
use evpilot_sim::render::frames_rendered;
use serde::{Deserialize, Serialize};

use crate::pipeline::{PipelineConfig, Stage, StageDeps, eval_student_to_dir, progress_bar};

/// Arguments of `evpilot online`.
#[derive(Debug, clap::Args)]
pub struct OnlineArgs {
    /// Run config (TOML), e.g. `configs/quick.toml`.
    #[arg(long)]
    pub config: PathBuf,
    /// Directory that holds run directories.
    #[arg(long, default_value = "runs")]
    pub runs_dir: PathBuf,
    /// Without the offline alignment update (the paper's ablation), into `online-no-align/`.
    #[arg(long)]
    pub no_offline_align: bool,
    /// Train this part of the shared decoder instead of `[online] trainable` (the paper's Table 2):
    /// vector_fusion, decoder, biases or last_layer; into `online-<part>/`.
    #[arg(long, value_parser = parse_trainable)]
    pub trainable: Option<Trainable>,
    /// Seed the rollouts and updates with this instead of the config's `seed`, into
    /// `online-seed<N>/` (several seeds of one method on the same offline student).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Continue from the last checkpoint of an interrupted run instead of starting over.
    #[arg(long)]
    pub resume: bool,
    /// Train again even when a student exists for the same config hash.
    #[arg(long)]
    pub force: bool,
}

/// What an online training stage produced, approximate IL or a DAgger baseline.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OnlineTraining {
    /// Online training, s.
    pub train_wall_s: f64,
    /// Where this process's share of that time went, per phase (after a resume, only the last
    /// process's; empty in summaries written before phases were timed).
    #[serde(default)]
    pub phases: Phases,
    /// Environment steps flown online.
    pub env_steps: u64,
    /// Frames the renderer produced during online training (0 for approximate IL).
    pub frames_rendered: u64,
    /// Closed-loop evaluation, s.
    pub eval_wall_s: f64,
    /// The trained event student on the test forests (events rendered online).
    pub eval: EvalReport,
}

impl OnlineTraining {
    /// A few lines for the terminal.
    pub fn lines(&self) -> String {
        format!(
            "{}: {} env steps in {:.1} s{}, {} frames rendered\n{}",
            self.eval.policy,
            self.env_steps,
            self.train_wall_s,
            if self.phases.0.is_empty() { String::new() } else { format!(" ({})", self.phases.line()) },
            self.frames_rendered,
            crate::teacher_cmd::summary_lines(&self.eval)
        )
    }
}

/// What the approximate-IL stage produced (`summary.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OnlineSummary {
    /// Whether the offline alignment update ran.
    pub offline_align: bool,
    /// The trained part of the shared decoder.
    pub trainable: Trainable,
    /// Times, steps, frames and the evaluation.
    #[serde(flatten)]
    pub training: OnlineTraining,
}

/// Runs `evpilot online`.
pub fn run(args: &OnlineArgs) -> Result<()> {
    let cfg = PipelineConfig::load(&args.config)?;
    let run_dir = args.runs_dir.join(&cfg.name);
    let align = cfg.online.offline_align && !args.no_offline_align;
    let variant = Variant { align, trainable: args.trainable.unwrap_or(cfg.online.trainable), seed: args.seed };
    let (dir, s) = online_stage(&cfg, &run_dir, variant, args.resume, args.force)?;
    print!("{}", s.training.lines());
    println!("student: {}", OnlineFiles::in_dir(&dir).student.display());
    Ok(())
}

fn parse_trainable(s: &str) -> Result<Trainable, String> {
    toml::Value::String(s.to_owned())
        .try_into()
        .map_err(|_| format!("`{s}`: one of vector_fusion, decoder, biases, last_layer"))
}

/// Which online run: with or without the offline alignment, the trained part of A, and the seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Variant {
    /// The offline alignment update.
    pub align: bool,
    /// The trained part of the shared decoder.
    pub trainable: Trainable,
    /// The rollouts' and updates' seed instead of the config's.
    pub seed: Option<u64>,
}

impl Variant {
    /// The config's own run.
    pub fn of(cfg: &PipelineConfig) -> Self {
        Self { align: cfg.online.offline_align, trainable: cfg.online.trainable, seed: None }
    }

    /// The stage directory name: `online`, `online-no-align`, with `-<part>` when `trainable` is not
    /// the config's and `-seed<N>` with a seed of its own.
    fn stage_name(self, cfg: &PipelineConfig) -> String {
        let mut name = (if self.align { "online" } else { "online-no-align" }).to_owned();
        if self.trainable != cfg.online.trainable {
            let part = toml::Value::try_from(self.trainable).map(|v| v.as_str().unwrap_or_default().to_owned());
            name = format!("{name}-{}", part.unwrap_or_default());
        }
        seeded_name(name, self.seed)
    }
}

/// `name`, with `-seed<N>` for a seed other than the config's.
pub fn seeded_name(name: String, seed: Option<u64>) -> String {
    match seed {
        Some(s) => format!("{name}-seed{s}"),
        None => name,
    }
}

/// Fine-tunes and evaluates unless done for the config hash; returns the stage directory and summary.
pub fn online_stage(
    cfg: &PipelineConfig,
    run_dir: &Path,
    variant: Variant,
    resume: bool,
    force: bool,
) -> Result<(PathBuf, OnlineSummary)> {
    let align = variant.align;
    let name = &variant.stage_name(cfg);
    let hash = cfg.stage_hash(StageDeps::ONLINE)?;
    let stage = Stage::new(run_dir, name, &hash);
    if !force && let Some(summary) = stage.finished_summary()? {
        tracing::info!("stage {name}: output exists for config {hash}, skipped");
        return Ok((stage.dir, summary));
    }
    let off = crate::offline_cmd::finished_offline(cfg, run_dir)?;
    let model = EnvModel::new(cfg.sim.clone())?;
    let teacher = crate::offline_cmd::run_teacher(run_dir)?;
    let align_set = if align {
        let ds = Dataset::open(&run_dir.join("dataset"))?;
        Some(AlignSet::load(&ds, &off.features).context("loading the offline rows and their h_S")?)
    } else {
        None
    };
    let mut online = cfg.online.clone();
    online.offline_align = align;
    online.trainable = variant.trainable;
    let bar = progress_bar(
        online.rounds,
        &format!("{name} {{bar:30}} {{pos}}/{{len}} rounds [{{elapsed}} < {{eta}}] {{msg}}"),
    );
    let frames_before = frames_rendered();
    let key = cfg.stage_hash_without(StageDeps::ONLINE, |c| c.online.rounds = 0)?;
    let resume = stage.start(resume, &key, online.rounds)?;
    let out = online::train(
        &model,
        &teacher,
        &off.student,
        align_set.as_ref(),
        &online,
        variant.seed.unwrap_or(cfg.seed),
        &stage.dir,
        resume,
        &mut |r| {
            bar.set_position(r.round as u64 + 1);
            bar.set_message(format!(
                "share {:.2} action MSE {:.4} success {:.2}",
                r.share, r.action_mse, r.success_rate
            ));
        },
    )
    .context("online training")?;
    bar.finish();
    let frames = frames_rendered() - frames_before;
    if frames != 0 {
        anyhow::bail!("the online stage rendered {frames} frames; it must render none");
    }
    let label = match (align, variant.trainable == cfg.online.trainable && variant.seed.is_none()) {
        (true, true) => "Approx IL (offline + online through F̂_S, no rendering)".to_owned(),
        (false, true) => "Approx IL w/o offline alignment".to_owned(),
        (_, false) => format!("Approx IL ({name})"),
    };
    let student = OnlineFiles::in_dir(&stage.dir).student;
    let (report, eval_wall_s) = eval_student_to_dir(&model, &label, &student, &stage.dir.join("eval"))?;
    let summary = OnlineSummary {
        offline_align: align,
        trainable: variant.trainable,
        training: OnlineTraining {
            train_wall_s: out.wall_s,
            phases: out.phases,
            env_steps: out.env_steps,
            frames_rendered: frames,
            eval_wall_s,
            eval: report,
        },
    };
    stage.finish(&summary)?;
    Ok((stage.dir, summary))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trainable_parts_parse_and_name_their_stage() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/quick.toml");
        let cfg = PipelineConfig::load(&path).unwrap();
        assert_eq!(parse_trainable("biases"), Ok(Trainable::Biases));
        assert!(parse_trainable("bias").unwrap_err().contains("last_layer"));
        let name = |align, trainable| Variant { align, trainable, seed: None }.stage_name(&cfg);
        assert_eq!(name(true, cfg.online.trainable), "online");
        assert_eq!(name(false, cfg.online.trainable), "online-no-align");
        assert_eq!(name(true, Trainable::LastLayer), "online-last_layer");
        let seeded = Variant { seed: Some(7), ..Variant::of(&cfg) };
        assert_eq!(seeded.stage_name(&cfg), "online-seed7");
        assert_eq!(Variant { trainable: Trainable::Biases, ..seeded }.stage_name(&cfg), "online-biases-seed7");
    }
}
