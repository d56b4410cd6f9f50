//! `evpilot-companion --config companion.toml --blob model.evb`: flies an exported student at the
//! configured rate, sending MSP or MAVLink to the flight controller, and writes a flight log.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use clap::Parser;
use evpilot_companion::command::UdpCommand;
use evpilot_companion::config::{self, Clock, EventSourceKind, ProtocolConfig, StateSourceKind};
use evpilot_companion::control::{self, Companion, Io, quantile};
use evpilot_companion::events::EventSource;
use evpilot_companion::events::aedat4::Aedat4Replay;
use evpilot_companion::events::udp::UdpEvents;
use evpilot_companion::flight_log::{FlightLogWriter, expand_path};
use evpilot_companion::state::UdpState;
use evpilot_companion::transport::Transport;
use evpilot_core::blob::{Blob, crc32};
use evpilot_core::flight_log::{LogHeader, Protocol};

/// Fly an exported evpilot student on the companion computer.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// The companion configuration (`evpilot export` writes one beside the blob).
    #[arg(long)]
    config: PathBuf,
    /// The fixed-point weight blob (`model.evb`).
    #[arg(long)]
    blob: PathBuf,
    /// Log the commands without sending them to the flight controller.
    #[arg(long)]
    dry_run: bool,
    /// Stop after this many seconds (default: run until killed; the log is complete up to the last period).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Flight-log path (overrides `[log] path`).
    #[arg(long)]
    log: Option<PathBuf>,
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let cfg = config::load(&args.config)?;
    let bytes = std::fs::read(&args.blob).with_context(|| format!("reading {}", args.blob.display()))?;
    let blob = Blob::parse(&bytes).map_err(|e| anyhow::anyhow!("{}: not a valid blob ({e:?})", args.blob.display()))?;
    let mut arena = vec![0i8; blob.arena_len];

    let events: Box<dyn EventSource> = match cfg.events.source {
        EventSourceKind::Aedat4 => {
            let path = cfg.events.path.clone().unwrap_or_default();
            Box::new(Aedat4Replay::open(&path, cfg.events.sensor_width, cfg.events.sensor_height, cfg.events.repeat)?)
        }
        EventSourceKind::Udp => Box::new(UdpEvents::bind(
            cfg.events.bind.as_deref().unwrap_or_default(),
            cfg.control.clock == Clock::Lockstep,
        )?),
        #[cfg(feature = "live-camera")]
        EventSourceKind::Live => {
            Box::new(evpilot_companion::events::live::LiveCamera::open(cfg.events.serial.as_deref())?)
        }
        #[cfg(not(feature = "live-camera"))]
        EventSourceKind::Live => anyhow::bail!(
            "events.source = \"live\" needs a companion built with the live-camera feature \
             (cargo build --release -p evpilot-companion --features live-camera)"
        ),
    };
    let udp_state = match cfg.state.source {
        StateSourceKind::Udp => Some(UdpState::bind(cfg.state.bind.as_deref().unwrap_or_default())?),
        StateSourceKind::Mavlink => None,
    };
    // A dry run still reads from the flight controller (MAVLink state) when it can.
    let link = match Transport::open(&cfg.fc) {
        Ok(link) => Some(link),
        Err(e) if args.dry_run => {
            tracing::warn!("dry run without a flight-controller link: {e}");
            None
        }
        Err(e) => return Err(e.into()),
    };
    let start_unix_s = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let protocol = match (args.dry_run, cfg.fc.protocol) {
        (true, _) => Protocol::None,
        (false, ProtocolConfig::Msp) => Protocol::Msp,
        (false, ProtocolConfig::Mavlink) => Protocol::Mavlink,
    };
    let header = LogHeader { blob_crc: crc32(&bytes), control_hz: cfg.control.rate_hz, protocol, start_unix_s };
    let log_path = expand_path(args.log.as_deref().unwrap_or(&cfg.log.path), start_unix_s);
    let log = FlightLogWriter::create(&log_path, &header)?;
    let command = cfg.control.command_bind.as_deref().map(UdpCommand::bind).transpose()?;
    let io = Io { events, udp_state, command, link, dry_run: args.dry_run, log };
    let rate_hz = cfg.control.rate_hz;
    let mut companion = Companion::new(cfg, blob, &mut arena, io)?;
    tracing::info!(
        rate_hz,
        log = %companion.log_path().display(),
        dry_run = args.dry_run,
        "flying {}",
        args.blob.display()
    );
    // SIGINT or SIGTERM ends the loop at the next period (the flight log holds every period flown,
    // and the flight controller's own link-loss failsafe takes over); a second one exits at once.
    let stop = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&stop);
    ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::Relaxed) {
            std::process::exit(130);
        }
    })
    .context("installing the SIGINT/SIGTERM handler")?;
    let duration = args.duration_s.map(Duration::from_secs_f64);
    let s = control::run(&mut companion, duration, &stop)?;
    if stop.load(Ordering::Relaxed) {
        tracing::info!("stopped by SIGINT/SIGTERM after {} periods", s.steps);
    }
    let pct =
        |v: &[u32]| format!("p50 {} µs, p99 {} µs, max {} µs", quantile(v, 0.5), quantile(v, 0.99), quantile(v, 1.0));
    println!(
        "{} periods, {} deadline misses, {} failsafe periods ({} transitions), {} send errors",
        s.steps, s.deadline_misses, s.failsafe_steps, s.transitions, s.send_errors
    );
    println!("work per period: {}", pct(&s.work_us));
    println!("policy step:     {}", pct(&s.policy_us));
    println!("flight log:      {}", companion.log_path().display());
    Ok(())
}
