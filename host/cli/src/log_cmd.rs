//! `evpilot log {summary,plot,csv} FILE`: a flight log (`evpilot_core::flight_log`, written by the
//! companion and by `evpilot sil`) as a text summary, the plots people look at after a flight
//! (trajectory, commands with the failsafe periods, latency histogram), or a CSV.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use evpilot_core::failsafe::FailsafeState;
use evpilot_core::flight_log::{self, FLAG_DEADLINE_MISSED, LogHeader, LogRecord, SetpointKind};
use plotters::prelude::*;

/// `evpilot log`.
#[derive(Debug, Args)]
pub struct LogArgs {
    #[command(subcommand)]
    what: LogCommand,
}

#[derive(Debug, Subcommand)]
enum LogCommand {
    /// Duration, control rate, deadline misses, failsafe transitions and timing percentiles.
    Summary {
        /// The flight log (`.evlog`).
        file: PathBuf,
    },
    /// `FILE.svg` and `FILE.png`: top-down trajectory, altitude and speed, commands with the failsafe
    /// periods shaded, and the histogram of the per-period work and policy-step times.
    Plot {
        /// The flight log (`.evlog`).
        file: PathBuf,
        /// Output SVG (default: the log's name with `.svg`).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Every record as a CSV row (to stdout, or `--out`).
    Csv {
        /// The flight log (`.evlog`).
        file: PathBuf,
        /// Output file.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

/// A parsed log.
#[derive(Debug)]
struct Flight {
    header: LogHeader,
    records: Vec<LogRecord>,
}

fn read(path: &Path) -> Result<Flight> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let header = LogHeader::decode(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let records = flight_log::records(&bytes)
        .enumerate()
        .map(|(i, r)| r.map_err(|e| anyhow::anyhow!("{}: record {i}: {e}", path.display())))
        .collect::<Result<Vec<_>>>()?;
    if records.is_empty() {
        bail!("{}: no records (the flight ended before its first control period)", path.display());
    }
    Ok(Flight { header, records })
}

/// Runs `evpilot log`.
pub fn run(args: &LogArgs) -> Result<()> {
    match &args.what {
        LogCommand::Summary { file } => {
            print!("{}", summary(&read(file)?));
            Ok(())
        }
        LogCommand::Plot { file, out } => {
            let out = out.clone().unwrap_or_else(|| file.with_extension("svg"));
            plot(&read(file)?, &out)?;
            println!("wrote {} and {}", out.display(), out.with_extension("png").display());
            Ok(())
        }
        LogCommand::Csv { file, out } => {
            let text = csv(&read(file)?);
            match out {
                Some(p) => std::fs::write(p, text).with_context(|| format!("writing {}", p.display())),
                None => {
                    print!("{text}");
                    Ok(())
                }
            }
        }
    }
}

fn quantile(v: &[u32], q: f64) -> u32 {
    let mut s = v.to_vec();
    s.sort_unstable();
    s.get(((s.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(0)
}

fn summary(f: &Flight) -> String {
    let r = &f.records;
    let mut s = String::new();
    let duration_s = f64::from(r.last().map_or(0, |x| x.t_ms) - r[0].t_ms) / 1000.0;
    let misses = r.iter().filter(|x| x.flags & FLAG_DEADLINE_MISSED != 0).count();
    let failsafe = r.iter().filter(|x| x.setpoint != SetpointKind::Policy).count();
    let _ = writeln!(
        s,
        "{} periods over {duration_s:.2} s at {} Hz ({:?}), blob CRC {:08x}",
        r.len(),
        f.header.control_hz,
        f.header.protocol,
        f.header.blob_crc
    );
    let _ = writeln!(s, "deadline misses: {misses}; periods under the failsafe: {failsafe}");
    for w in r.windows(2).filter(|w| w[0].failsafe != w[1].failsafe) {
        let _ = writeln!(s, "  {:>8} ms  {:?} → {:?} ({:?})", w[1].t_ms, w[0].failsafe, w[1].failsafe, w[1].fault);
    }
    let pct = |v: Vec<u32>| {
        format!("p50 {} µs, p99 {} µs, max {} µs", quantile(&v, 0.5), quantile(&v, 0.99), quantile(&v, 1.0))
    };
    let _ = writeln!(s, "work per period: {}", pct(r.iter().map(|x| x.work_us).collect()));
    let _ = writeln!(s, "policy step:     {}", pct(r.iter().map(|x| x.policy_us).collect()));
    let _ = writeln!(s, "start lateness:  {}", pct(r.iter().map(|x| x.late_us).collect()));
    let events: Vec<u32> = r.iter().map(|x| x.events).collect();
    let _ = writeln!(s, "events per period: p50 {}, max {}", quantile(&events, 0.5), quantile(&events, 1.0));
    s
}

const CSV_HEADER: &str = "t_ms,step,events,events_rejected,events_age_ms,state_age_ms,failsafe,fault,setpoint,flags,\
x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,roll_rad,pitch_rad,yaw_rad,cmd_x_mps,cmd_y_mps,cmd_z_mps,\
a_thrust,a_roll,a_pitch,a_yaw,thrust_mps2,rate_x_rad_s,rate_y_rad_s,rate_z_rad_s,\
rc1_us,rc2_us,rc3_us,rc4_us,rc5_us,rc6_us,rc7_us,rc8_us,policy_us,work_us,late_us";

fn csv(f: &Flight) -> String {
    let mut s = String::from(CSV_HEADER);
    s.push('\n');
    for r in &f.records {
        let floats = r
            .pos_world_m
            .iter()
            .chain(&r.vel_world_mps)
            .chain(&r.rpy_rad)
            .chain(&r.cmd_world_mps)
            .chain(&r.action)
            .chain(std::iter::once(&r.thrust_mps2))
            .chain(&r.rate_rad_s)
            .map(|v| v.to_string())
            .collect::<Vec<_>>()
            .join(",");
        let rc = r.rc_us.map(|u| u.to_string()).join(",");
        let fault = r.fault.map_or(String::new(), |f| format!("{f:?}"));
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{:?},{fault},{:?},{},{floats},{rc},{},{},{}",
            r.t_ms,
            r.step,
            r.events,
            r.events_rejected,
            r.events_age_ms,
            r.state_age_ms,
            r.failsafe,
            r.setpoint,
            r.flags,
            r.policy_us,
            r.work_us,
            r.late_us
        );
    }
    s
}

/// A plotted command: name, colour and the value of a record.
type CommandSeries = (&'static str, RGBColor, fn(&LogRecord) -> f32);

/// Bounds of `values` with a margin, or `fallback` when there are none.
fn bounds(values: impl Iterator<Item = f32>, fallback: (f64, f64)) -> (f64, f64) {
    let (lo, hi) =
        values.filter(|v| v.is_finite()).fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v.into()), b.max(v.into())));
    if lo > hi {
        return fallback;
    }
    let pad = ((hi - lo) * 0.05).max(0.5);
    (lo - pad, hi + pad)
}

fn plot(f: &Flight, out: &Path) -> Result<()> {
    draw(f, out).map_err(|e| anyhow::anyhow!("drawing {}: {e}", out.display()))?;
    let png = out.with_extension("png");
    evpilot_learn::curve::svg_to_png(out, &png).map_err(|e| anyhow::anyhow!("rasterising {}: {e}", png.display()))
}

fn draw(f: &Flight, out: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let r = &f.records;
    let t_s = |x: &LogRecord| f64::from(x.t_ms) / 1000.0;
    let t_end = r.last().map_or(1.0, t_s).max(t_s(&r[0]) + 1e-3);
    let root = SVGBackend::new(out, (1200, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let root =
        root.titled(&format!("flight log ({} periods at {} Hz)", r.len(), f.header.control_hz), ("sans-serif", 22))?;
    let (top, bottom) = root.split_vertically(500);
    let (traj, alt) = top.split_horizontally(600);
    let (cmds, hist) = bottom.split_horizontally(600);

    // Top-down trajectory, coloured by failsafe state.
    let xy = |x: &LogRecord| (f64::from(x.pos_world_m[0]), f64::from(x.pos_world_m[1]));
    let valid: Vec<&LogRecord> = r.iter().filter(|x| x.pos_world_m.iter().all(|v| v.is_finite())).collect();
    let (x0, x1) = bounds(valid.iter().map(|x| x.pos_world_m[0]), (0.0, 1.0));
    let (y0, y1) = bounds(valid.iter().map(|x| x.pos_world_m[1]), (0.0, 1.0));
    let mut c = ChartBuilder::on(&traj)
        .caption("trajectory (top-down, world frame)", ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    c.configure_mesh().x_desc("x (m)").y_desc("y (m)").draw()?;
    c.draw_series(LineSeries::new(valid.iter().map(|x| xy(x)), BLUE.stroke_width(2)))?.label("flight");
    c.draw_series(
        valid.iter().filter(|x| x.failsafe != FailsafeState::Nominal).map(|x| Circle::new(xy(x), 3, RED.filled())),
    )?
    .label("failsafe")
    .legend(|(x, y)| Circle::new((x + 10, y), 3, RED.filled()));

    // Altitude and speed against time.
    let speed = |x: &LogRecord| x.vel_world_mps.iter().map(|v| v * v).sum::<f32>().sqrt();
    let (v0, v1) = bounds(valid.iter().map(|x| x.pos_world_m[2]).chain(valid.iter().map(|x| speed(x))), (0.0, 1.0));
    let mut c = ChartBuilder::on(&alt)
        .caption("altitude and speed", ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(t_s(&r[0])..t_end, v0..v1)?;
    c.configure_mesh().x_desc("t (s)").y_desc("m, m/s").draw()?;
    c.draw_series(LineSeries::new(valid.iter().map(|x| (t_s(x), f64::from(x.pos_world_m[2]))), BLUE.stroke_width(2)))?
        .label("z (m)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    c.draw_series(LineSeries::new(valid.iter().map(|x| (t_s(x), f64::from(speed(x)))), GREEN.stroke_width(2)))?
        .label("speed (m/s)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN));
    c.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;

    // Commands, with the failsafe periods shaded.
    let (c0, c1) = bounds(r.iter().flat_map(|x| std::iter::once(x.thrust_mps2 / 4.0).chain(x.rate_rad_s)), (-1.0, 1.0));
    let mut c = ChartBuilder::on(&cmds)
        .caption("commands (failsafe shaded)", ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(t_s(&r[0])..t_end, c0..c1)?;
    c.configure_mesh().x_desc("t (s)").y_desc("rad/s, m/s² / 4").draw()?;
    let period_s = 1.0 / f64::from(f.header.control_hz.max(1));
    c.draw_series(
        r.iter()
            .filter(|x| x.setpoint != SetpointKind::Policy)
            .map(|x| Rectangle::new([(t_s(x) - period_s, c0), (t_s(x), c1)], RGBColor(255, 200, 200).filled())),
    )?;
    let series: [CommandSeries; 4] = [
        ("thrust / 4 (m/s²)", BLACK, |x| x.thrust_mps2 / 4.0),
        ("roll rate", RED, |x| x.rate_rad_s[0]),
        ("pitch rate", GREEN, |x| x.rate_rad_s[1]),
        ("yaw rate", BLUE, |x| x.rate_rad_s[2]),
    ];
    for (name, colour, value) in series {
        c.draw_series(LineSeries::new(r.iter().map(|x| (t_s(x), f64::from(value(x)))), colour.stroke_width(2)))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
    }
    c.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;

    // Latency histogram against the control period.
    let period_us = 1e6 * period_s;
    let max_us = r.iter().map(|x| x.work_us.max(x.policy_us)).max().unwrap_or(1) as f64;
    let top_us = max_us.max(period_us) * 1.05;
    let bins = 60usize;
    let width = top_us / bins as f64;
    let histogram = |v: fn(&LogRecord) -> u32| {
        let mut h = vec![0u32; bins];
        for x in r {
            h[((f64::from(v(x)) / width) as usize).min(bins - 1)] += 1;
        }
        h
    };
    let (work, policy) = (histogram(|x| x.work_us), histogram(|x| x.policy_us));
    let count_max = work.iter().chain(&policy).copied().max().unwrap_or(1) as f64 * 1.1;
    let mut c = ChartBuilder::on(&hist)
        .caption("latency per period", ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..top_us / 1000.0, 0.0..count_max)?;
    c.configure_mesh().x_desc("ms").y_desc("periods").draw()?;
    for (name, h, colour) in [("work", &work, BLUE.mix(0.5)), ("policy step", &policy, RED.mix(0.5))] {
        c.draw_series(h.iter().enumerate().map(|(i, &n)| {
            let x = i as f64 * width / 1000.0;
            Rectangle::new([(x, 0.0), (x + width / 1000.0, f64::from(n))], colour.filled())
        }))?
        .label(name)
        .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], colour.filled()));
    }
    c.draw_series(LineSeries::new(
        [(period_us / 1000.0, 0.0), (period_us / 1000.0, count_max)],
        BLACK.stroke_width(2),
    ))?
    .label("control period")
    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
    c.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_core::failsafe::Fault;
    use evpilot_core::flight_log::{FLAG_LINK_UP, Protocol};

    fn flight() -> Vec<u8> {
        let header = LogHeader { blob_crc: 7, control_hz: 50, protocol: Protocol::Msp, start_unix_s: 0 };
        let mut bytes = header.encode().to_vec();
        for i in 0..100u32 {
            let level = (60..70).contains(&i);
            let r = LogRecord {
                t_ms: 20 * (i + 1),
                step: i,
                events: 1000 + i,
                events_rejected: 0,
                events_age_ms: 0,
                state_age_ms: if level { 80 } else { 5 },
                failsafe: if level { FailsafeState::Level } else { FailsafeState::Nominal },
                fault: level.then_some(Fault::StaleState),
                setpoint: if level { SetpointKind::Level } else { SetpointKind::Policy },
                flags: FLAG_LINK_UP | if i == 30 { FLAG_DEADLINE_MISSED } else { 0 },
                pos_world_m: [2.0 + 0.1 * i as f32, 50.0, 2.0],
                vel_world_mps: [5.0, 0.0, 0.0],
                rpy_rad: [0.0; 3],
                cmd_world_mps: [8.0, 0.0, 0.0],
                action: [0.1; 4],
                thrust_mps2: 9.81,
                rate_rad_s: [0.1, -0.2, 0.05],
                rc_us: [1500; 8],
                policy_us: 1500 + i,
                work_us: 1800 + 2 * i,
                late_us: 50,
            };
            bytes.extend_from_slice(&r.encode());
        }
        bytes
    }

    #[test]
    fn summary_plot_and_csv_of_a_log() {
        let dir = std::env::temp_dir().join(format!("evpilot-log-cmd-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("f.evlog");
        std::fs::write(&path, flight()).unwrap();
        let f = read(&path).unwrap();
        let s = summary(&f);
        assert!(s.starts_with("100 periods over 1.98 s at 50 Hz (Msp)"), "{s}");
        assert!(s.contains("deadline misses: 1; periods under the failsafe: 10"), "{s}");
        assert!(s.contains("1220 ms  Nominal → Level (Some(StaleState))"), "{s}");
        assert!(s.contains("1420 ms  Level → Nominal (None)"), "{s}");
        let text = csv(&f);
        assert_eq!(text.lines().count(), 101);
        let header_cols = CSV_HEADER.split(',').count();
        assert!(text.lines().all(|l| l.split(',').count() == header_cols));
        plot(&f, &dir.join("f.svg")).unwrap();
        assert!(std::fs::metadata(dir.join("f.png")).unwrap().len() > 10_000);
        std::fs::write(&path, &flight()[..40]).unwrap();
        assert!(read(&path).unwrap_err().to_string().contains("no records"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
