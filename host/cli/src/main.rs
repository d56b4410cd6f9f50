//! `evpilot`: the one user-facing command line over the whole stack (simulate, train, export, fly,
//! check). Each subcommand is a thin layer over the library crates; nothing depends on this crate.

mod alloc_meter;
mod bench;
mod bench_events;
mod bench_infer;
mod bench_ops;
mod bench_ppo;
mod bench_render;
mod compare_cmd;
mod dagger_cmd;
mod dataset_cmd;
mod events_cmd;
mod experiment_cmd;
mod export_cmd;
mod heldout;
mod log_cmd;
mod offline_cmd;
mod online_cmd;
mod pipeline;
mod render_cmd;
mod run;
mod sil_cmd;
mod sil_faults;
mod sim;
mod teacher_cmd;

use std::path::PathBuf;

use anyhow::Result;

/// Counts heap bytes so benchmarks can report peak memory.
#[global_allocator]
static ALLOC: alloc_meter::Meter = alloc_meter::Meter;
use clap::{Parser, Subcommand};

/// evpilot: event-camera quadrotor policies, from simulation to flight.
#[derive(Debug, Parser)]
#[command(name = "evpilot", version, about)]
struct Cli {
    /// Log filter (tracing env-filter syntax), e.g. `info` or `evpilot=debug`.
    #[arg(long, global = true, default_value = "info")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run every available stage of the pipeline into `runs/<name>/` and write `report.md`.
    Run {
        /// Run config (TOML), e.g. `configs/quick.toml`.
        config: PathBuf,
        /// Directory that holds run directories.
        #[arg(long, default_value = "runs")]
        runs_dir: PathBuf,
        /// Re-run stages even when their output exists for the same config hash.
        #[arg(long)]
        force: bool,
    },
    /// Train the PPO state teacher of a run config into `runs/<name>/teacher/`.
    Teacher(teacher_cmd::TeacherArgs),
    /// Render the offline event dataset with the run's teacher into `runs/<name>/dataset/` (resumes).
    Dataset(dataset_cmd::DatasetArgs),
    /// Train the event student, approximate student and auxiliary decoders offline on the run's
    /// dataset (and real-world set) into `runs/<name>/offline/`, precompute h_S, evaluate the BC student.
    Offline(offline_cmd::OfflineArgs),
    /// Fine-tune the offline student's shared decoder online through the approximate student (no
    /// event rendering) into `runs/<name>/online/`; evaluate it with online rendering.
    Online(online_cmd::OnlineArgs),
    /// The DAgger (`--from scratch`) or BC+DAgger (`--from offline`) baseline with online event
    /// rendering, on the `[online]` budget; evaluated with online rendering.
    Dagger(dagger_cmd::DaggerArgs),
    /// The paper's tables and training-time figure in one run (`experiment paper --preset quick`):
    /// the main job plus the ablations, into `runs/<name>/experiment/`.
    Experiment(experiment_cmd::ExperimentArgs),
    /// Quantise a student checkpoint into the fixed-point weight blob of the flight computer,
    /// calibrated and checked on the run's dataset.
    Export(export_cmd::ExportArgs),
    /// Fly the exported blob in the software-in-the-loop harness (events rendered online, MSP to the
    /// simulated flight controller) on the 20 test forests, beside the float student it came from.
    Sil(sil_cmd::SilArgs),
    /// Read a flight log of the companion or of `sil`: `summary`, `plot` (trajectory, commands,
    /// latency histogram) or `csv`.
    Log(log_cmd::LogArgs),
    /// Fly a policy checkpoint on the paper's 20 test forests (or given seeds/densities); write
    /// eval.json, eval.md and top-down plots.
    Eval(teacher_cmd::EvalArgs),
    /// Two policies' evaluations side by side, each pooled over several `eval` outputs (e.g. one per
    /// training seed): success rates, their difference with a 95 % interval, and a paired test.
    Compare(compare_cmd::CompareArgs),
    /// Fly the scripted hover-and-go controller; write a trajectory CSV and a top-down SVG plot.
    Sim(sim::SimArgs),
    /// Render what the event camera sees after a short scripted flight: frame.png and events.png.
    Render(render_cmd::RenderArgs),
    /// Convert a high-frame-rate video (.npy or a folder of PNGs) into event stacks and sparse events.
    Events(events_cmd::EventsArgs),
    /// Benchmarks that print throughput with a reference measured in the same run.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

#[derive(Debug, Subcommand)]
enum BenchCommand {
    /// Environment steps per second (dynamics + distance map) for 1 and all threads, and the time split.
    Sim(bench::BenchSimArgs),
    /// Band event generator vs the ESIM-style reference: wall time and peak memory, same stacks.
    Events(bench_events::BenchEventsArgs),
    /// Frames per second of the 640×480 renderer for 1 and all threads.
    Render(bench_render::BenchRenderArgs),
    /// PPO env-steps/s with the learner, split sim / rollout inference / update, Rust vs LibTorch inference.
    Ppo(bench_ppo::BenchPpoArgs),
    /// Latency of one fixed-point policy step (quick and paper students) beside onnxruntime on one core.
    Infer(bench_infer::BenchInferArgs),
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // The cause chain, one line, without a backtrace (RUST_BACKTRACE is for developers).
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_new(&cli.log)?)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match cli.command {
        Command::Run { config, runs_dir, force } => run::main_job(&config, &runs_dir, force).map(|_| ()),
        Command::Sim(args) => sim::run(&args),
        Command::Teacher(args) => teacher_cmd::run(&args),
        Command::Dataset(args) => dataset_cmd::run(&args),
        Command::Offline(args) => offline_cmd::run(&args),
        Command::Online(args) => online_cmd::run(&args),
        Command::Dagger(args) => dagger_cmd::run(&args),
        Command::Eval(args) => teacher_cmd::eval_cmd(&args),
        Command::Compare(args) => compare_cmd::run(&args),
        Command::Export(args) => export_cmd::run(&args),
        Command::Experiment(args) => experiment_cmd::run(&args),
        Command::Sil(args) => sil_cmd::run(&args),
        Command::Log(args) => log_cmd::run(&args),
        Command::Events(args) => events_cmd::run(&args),
        Command::Render(args) => render_cmd::run(&args),
        Command::Bench { what: BenchCommand::Sim(args) } => bench::sim(&args),
        Command::Bench { what: BenchCommand::Events(args) } => bench_events::events(&args),
        Command::Bench { what: BenchCommand::Render(args) } => bench_render::render_fps(&args),
        Command::Bench { what: BenchCommand::Ppo(args) } => bench_ppo::ppo(&args),
        Command::Bench { what: BenchCommand::Infer(args) } => bench_infer::infer(&args),
    }
}
