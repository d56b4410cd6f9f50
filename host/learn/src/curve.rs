//! The training log (one CSV row per update) and its training-curve plot (SVG, and a PNG rasterised
//! from it): mean episode return, and training / validation-forest success rates, against environment
//! steps.

use std::io::Write as _;
use std::path::Path;

use plotters::prelude::*;

use crate::error::LearnError;
use crate::ppo::UpdateStats;

/// Header of `log.csv`.
pub const CSV_HEADER: &str = "update,env_steps,lr,episodes,mean_return,success_rate,crash_rate,mean_speed_mps,\
mean_reward,policy_loss,value_loss,entropy,approx_kl,clip_frac,action_std,sim_s,infer_s,learn_s,wall_s,\
val_success_d004,val_success_d005,val_velocity_mps";

/// One log row: an update and, every few updates, the test-forest evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct LogRow {
    /// PPO statistics of the update.
    pub stats: UpdateStats,
    /// Wall time since training started (over resumes), s.
    pub wall_s: f64,
    /// Validation-forest success at δ = 0.04 and 0.05 and mean velocity, when evaluated.
    pub eval: Option<[f64; 3]>,
}

impl LogRow {
    /// The CSV line (no newline).
    pub fn csv(&self) -> String {
        let s = &self.stats;
        let eval = self.eval.map_or(",,".to_owned(), |e| format!("{:.3},{:.3},{:.3}", e[0], e[1], e[2]));
        format!(
            "{},{},{:e},{},{:.4},{:.4},{:.4},{:.3},{:.5},{:.5},{:.5},{:.4},{:.5},{:.4},{:.4},{:.3},{:.3},{:.3},{:.1},{eval}",
            s.update,
            s.env_steps,
            s.lr,
            s.episodes,
            s.mean_return,
            s.success_rate,
            s.crash_rate,
            s.mean_speed_mps,
            s.mean_reward,
            s.policy_loss,
            s.value_loss,
            s.entropy,
            s.approx_kl,
            s.clip_frac,
            s.action_std,
            s.sim_s,
            s.infer_s,
            s.learn_s,
            self.wall_s
        )
    }
}

/// Appends rows to a CSV log, creating it with its header.
pub fn append(path: &Path, rows: &[LogRow]) -> Result<(), LearnError> {
    let mut f = open_log(path, CSV_HEADER)?;
    rows.iter().try_for_each(|r| log_line(&mut f, path, &r.csv()))
}

/// Opens a CSV log for appending, writing `header` first when the file is new or empty.
pub fn open_log(path: &Path, header: &str) -> Result<std::fs::File, LearnError> {
    let io = |source| LearnError::Io { path: path.to_path_buf(), source };
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(io)?;
    if f.metadata().map_err(io)?.len() == 0 {
        writeln!(f, "{header}").map_err(io)?;
    }
    Ok(f)
}

/// Appends one line to a log opened with [`open_log`] (`path` names it in errors).
pub fn log_line(f: &mut std::fs::File, path: &Path, line: &str) -> Result<(), LearnError> {
    writeln!(f, "{line}").map_err(|source| LearnError::Io { path: path.to_path_buf(), source })
}

/// Keeps the header and the rows with `update < keep_below` (for resuming from an older checkpoint).
pub fn truncate(path: &Path, keep_below: usize) -> Result<(), LearnError> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let kept: Vec<&str> = text
        .lines()
        .enumerate()
        .filter(|(i, l)| {
            *i == 0 || l.split(',').next().and_then(|u| u.parse::<usize>().ok()).is_some_and(|u| u < keep_below)
        })
        .map(|(_, l)| l)
        .collect();
    std::fs::write(path, kept.join("\n") + "\n").map_err(|source| LearnError::Io { path: path.to_path_buf(), source })
}

/// Series read back from `log.csv`: (env steps, mean return, train success, eval successes).
struct Series {
    ret: Vec<(f64, f64)>,
    train_success: Vec<(f64, f64)>,
    eval: [Vec<(f64, f64)>; 2],
}

fn read(path: &Path) -> Result<Series, LearnError> {
    let text = std::fs::read_to_string(path).map_err(|source| LearnError::Io { path: path.to_path_buf(), source })?;
    let mut s = Series { ret: Vec::new(), train_success: Vec::new(), eval: [Vec::new(), Vec::new()] };
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let num = |k: usize| f.get(k).and_then(|v| v.parse::<f64>().ok());
        let (Some(x), Some(episodes)) = (num(1), num(3)) else { continue };
        let x = x / 1e6;
        if episodes > 0.0 {
            s.ret.extend(num(4).map(|v| (x, v)));
            s.train_success.extend(num(5).map(|v| (x, v)));
        }
        for (k, e) in s.eval.iter_mut().enumerate() {
            e.extend(num(19 + k).map(|v| (x, v)));
        }
    }
    Ok(s)
}

/// Draws the training curve of `log_csv` into `out_svg` and, rasterised, into the same name with
/// `.png`.
pub fn plot(log_csv: &Path, out_svg: &Path, title: &str) -> Result<(), LearnError> {
    let s = read(log_csv)?;
    let fail = |path: &Path, e: String| LearnError::Io { path: path.to_path_buf(), source: std::io::Error::other(e) };
    draw(&s, out_svg, title).map_err(|e| fail(out_svg, e.to_string()))?;
    let png = out_svg.with_extension("png");
    svg_to_png(out_svg, &png).map_err(|e| fail(&png, e))
}

/// Rasterises an SVG file to PNG with resvg (text in the system's sans-serif font).
pub fn svg_to_png(svg: &Path, png: &Path) -> Result<(), String> {
    use resvg::{tiny_skia, usvg};
    let data = std::fs::read(svg).map_err(|e| e.to_string())?;
    let mut opt = usvg::Options::default();
    let db = opt.fontdb_mut();
    db.load_system_fonts();
    // fontdb maps `sans-serif` to Arial; use a sans face this system has (DejaVu on Debian).
    let families: Vec<String> = db.faces().filter_map(|f| f.families.first().map(|(n, _)| n.clone())).collect();
    let sans = ["DejaVu Sans", "Liberation Sans", "Arial", "Helvetica"]
        .into_iter()
        .find(|want| families.iter().any(|f| f == want))
        .map(str::to_owned)
        .or_else(|| families.first().cloned());
    if let Some(family) = sans {
        db.set_sans_serif_family(family);
    }
    let tree = usvg::Tree::from_data(&data, &opt).map_err(|e| e.to_string())?;
    let size = tree.size().to_int_size();
    let mut pixmap = tiny_skia::Pixmap::new(size.width(), size.height()).ok_or("empty image")?;
    pixmap.fill(tiny_skia::Color::WHITE);
    resvg::render(&tree, tiny_skia::Transform::default(), &mut pixmap.as_mut());
    let bytes = pixmap.encode_png().map_err(|e| e.to_string())?;
    std::fs::write(png, bytes).map_err(|e| e.to_string())
}

fn draw(s: &Series, out: &Path, title: &str) -> Result<(), Box<dyn std::error::Error>> {
    let x_max = s.ret.iter().map(|p| p.0).fold(1e-3, f64::max);
    let root = SVGBackend::new(out, (900, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", 22))?;
    let (top, bottom) = root.split_vertically(330);
    let (lo, hi) = s.ret.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let (lo, hi) = if lo > hi { (0.0, 1.0) } else { (lo, hi + 1e-6) };
    let mut c = ChartBuilder::on(&top)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..x_max, lo..hi)?;
    c.configure_mesh().x_desc("environment steps [M]").y_desc("mean episode return").draw()?;
    c.draw_series(LineSeries::new(s.ret.iter().copied(), BLUE.stroke_width(2)))?;
    let mut c = ChartBuilder::on(&bottom)
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..x_max, 0.0..1.05)?;
    c.configure_mesh().x_desc("environment steps [M]").y_desc("success rate").draw()?;
    c.draw_series(LineSeries::new(s.train_success.iter().copied(), BLUE.mix(0.6).stroke_width(1)))?
        .label("training episodes")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    for (e, (colour, label)) in
        s.eval.iter().zip([(GREEN, "validation forests δ = 0.04"), (RED, "validation forests δ = 0.05")])
    {
        c.draw_series(LineSeries::new(e.iter().copied(), colour.stroke_width(2)))?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        c.draw_series(e.iter().map(|&p| Circle::new(p, 3, colour.filled())))?;
    }
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    root.present()?;
    Ok(())
}

/// Draws named columns of a CSV log against its first column, one panel per `(y label, columns)`
/// with a logarithmic y axis (loss curves), into `out_svg` and the same name with `.png`. Empty
/// cells and columns that are absent or never positive are skipped.
pub fn plot_columns(csv: &Path, out_svg: &Path, title: &str, panels: &[(&str, &[&str])]) -> Result<(), LearnError> {
    let text = std::fs::read_to_string(csv).map_err(|source| LearnError::Io { path: csv.to_path_buf(), source })?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let rows: Vec<Vec<Option<f64>>> =
        lines.map(|l| l.split(',').map(|v| v.parse::<f64>().ok().filter(|x| x.is_finite())).collect()).collect();
    let series = |name: &str| -> Vec<(f64, f64)> {
        let Some(k) = header.iter().position(|h| *h == name) else { return Vec::new() };
        rows.iter().filter_map(|r| Some((r.first().copied()??, r.get(k).copied()??))).filter(|p| p.1 > 0.0).collect()
    };
    let panels: Vec<Panel<'_>> = panels
        .iter()
        .map(|(label, cols)| (*label, cols.iter().map(|c| (*c, series(c))).filter(|(_, s)| !s.is_empty()).collect()))
        .collect();
    let x_label = header.first().copied().unwrap_or("x");
    let fail = |path: &Path, e: String| LearnError::Io { path: path.to_path_buf(), source: std::io::Error::other(e) };
    draw_panels(&panels, x_label, out_svg, title).map_err(|e| fail(out_svg, e.to_string()))?;
    let png = out_svg.with_extension("png");
    svg_to_png(out_svg, &png).map_err(|e| fail(&png, e))
}

/// A panel: y label and named series of (x, y) points.
type Panel<'a> = (&'a str, Vec<(&'a str, Vec<(f64, f64)>)>);

fn draw_panels(panels: &[Panel<'_>], x_label: &str, out: &Path, title: &str) -> Result<(), Box<dyn std::error::Error>> {
    let root = SVGBackend::new(out, (900, 350 * panels.len().max(1) as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", 22))?;
    let colours = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    for (area, (label, series)) in root.split_evenly((panels.len().max(1), 1)).iter().zip(panels) {
        let points = series.iter().flat_map(|(_, s)| s.iter());
        let x_max = points.clone().map(|p| p.0).fold(1.0, f64::max);
        let (lo, hi) = points.fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        // Whole decades, so the log axis always has labelled ticks at both ends.
        let (lo, hi) = if lo > hi {
            (1e-3, 1.0)
        } else {
            (0.999 * 10f64.powf(lo.log10().floor()), 1.001 * 10f64.powf(hi.log10().ceil()))
        };
        let mut c = ChartBuilder::on(area)
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(65)
            .build_cartesian_2d(0.0..x_max, (lo..hi).log_scale())?;
        c.configure_mesh().x_desc(x_label).y_desc(*label).draw()?;
        for ((name, s), colour) in series.iter().zip(colours.iter().cycle()) {
            let colour = *colour;
            c.draw_series(LineSeries::new(s.iter().copied(), colour.stroke_width(2)))?
                .label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour));
        }
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_round_trips_truncates_and_plots() {
        let dir = std::env::temp_dir().join(format!("evpilot-curve-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("log.csv");
        let rows: Vec<LogRow> = (0..6)
            .map(|u| LogRow {
                stats: UpdateStats {
                    update: u,
                    env_steps: 1000 * (u as u64 + 1),
                    episodes: 3,
                    mean_return: u as f64,
                    ..Default::default()
                },
                wall_s: u as f64,
                eval: (u % 2 == 1).then_some([0.5, 0.4, 7.0]),
            })
            .collect();
        append(&log, &rows[..3]).unwrap();
        append(&log, &rows[3..]).unwrap();
        let text = std::fs::read_to_string(&log).unwrap();
        assert_eq!(text.lines().count(), 7);
        assert_eq!(text.lines().next().unwrap().split(',').count(), rows[0].csv().split(',').count());
        let s = read(&log).unwrap();
        assert_eq!(s.ret.len(), 6);
        assert_eq!(s.eval[0], vec![(0.002, 0.5), (0.004, 0.5), (0.006, 0.5)]);
        truncate(&log, 4).unwrap();
        assert_eq!(std::fs::read_to_string(&log).unwrap().lines().count(), 5);
        plot(&log, &dir.join("curve.svg"), "test").unwrap();
        plot_columns(&log, &dir.join("loss.svg"), "losses", &[("return", &["mean_return", "absent"])]).unwrap();
        let svg = std::fs::read_to_string(dir.join("loss.svg")).unwrap();
        assert!(svg.contains("mean_return") && !svg.contains("absent"), "legend names the drawn columns only");
        assert!(std::fs::read_to_string(dir.join("curve.svg")).unwrap().contains("<svg"));
        let png = std::fs::read(dir.join("curve.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
