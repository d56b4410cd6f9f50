//! Horizontal bar charts (SVG, and a PNG rasterised from it) with one labelled row per method, top
//! to bottom in the given order: stacked parts (wall time per training phase) and rates with their
//! 95 % intervals (success per test density).

use std::error::Error;
use std::path::Path;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use crate::curve::svg_to_png;
use crate::error::LearnError;

/// A chart whose y axis holds one row per label, row `i` spanning `[n − 1 − i, n − i)`.
type RowChart<'a, 'b> = ChartContext<'a, SVGBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Horizontal stacked bars into `out_svg` (and `.png`): one bar per `(label, [first, second])`, the two
/// parts coloured and named by `parts`, the axis labelled `x_label` (e.g. wall time per training phase).
pub fn stacked_bars(
    out_svg: &Path,
    title: &str,
    x_label: &str,
    parts: [&str; 2],
    bars: &[(String, [f64; 2])],
) -> Result<(), LearnError> {
    let labels: Vec<&str> = bars.iter().map(|(l, _)| l.as_str()).collect();
    let x_max = bars.iter().map(|(_, [a, b])| a + b).fold(1e-9, f64::max) * 1.05;
    save(out_svg, 45, bars.len(), |root| {
        let mut c = row_chart(root, title, x_label, x_max, &labels)?;
        for (k, (colour, part)) in [BLUE.mix(0.7), RED.mix(0.7)].into_iter().zip(parts).enumerate() {
            let rects = bars.iter().enumerate().map(move |(i, (_, v))| {
                let start = if k == 0 { 0.0 } else { v[0] };
                let y = row_base(i, bars.len());
                Rectangle::new([(start, y + 0.2), (start + v[k], y + 0.8)], colour.filled())
            });
            c.draw_series(rects)?
                .label(part)
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], colour.filled()));
        }
        legend(&mut c)
    })
}

/// Horizontal bars of rates in `[0, 1]` with their 95 % interval as whiskers into `out_svg` (and
/// `.png`): per `(label, [a, b])` one bar for each of the two series that `series` names (e.g.
/// success at each test density), each `Some([rate, low, high])`, or `None` where there is none; the
/// rate is written at the whisker's end.
pub fn interval_bars(
    out_svg: &Path,
    title: &str,
    x_label: &str,
    series: [&str; 2],
    rows: &[(String, [Option<[f64; 3]>; 2])],
) -> Result<(), LearnError> {
    let labels: Vec<&str> = rows.iter().map(|(l, _)| l.as_str()).collect();
    save(out_svg, 60, rows.len(), |root| {
        let mut c = row_chart(root, title, x_label, 1.15, &labels)?;
        for (k, (colour, name)) in [GREEN.mix(0.8), RED.mix(0.8)].into_iter().zip(series).enumerate() {
            // Series 0 in the row's upper half, series 1 in its lower half.
            let at = |i: usize| row_base(i, rows.len()) + 0.55 - 0.4 * k as f64;
            let values = || rows.iter().enumerate().filter_map(move |(i, (_, v))| v[k].map(|v| (at(i), v)));
            c.draw_series(
                values().map(|(y, [rate, ..])| Rectangle::new([(0.0, y), (rate, y + 0.3)], colour.filled())),
            )?
            .label(name)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], colour.filled()));
            let mid = |y: f64| y + 0.15;
            c.draw_series(values().map(|(y, [_, lo, hi])| PathElement::new(vec![(lo, mid(y)), (hi, mid(y))], BLACK)))?;
            for end in [1, 2] {
                c.draw_series(
                    values().map(|(y, v)| PathElement::new(vec![(v[end], y + 0.05), (v[end], y + 0.25)], BLACK)),
                )?;
            }
            c.draw_series(values().map(|(y, [rate, _, hi])| {
                Text::new(format!("{rate:.2}"), (hi + 0.01, y + 0.27), ("sans-serif", 13).into_font())
            }))?;
        }
        legend(&mut c)
    })
}

/// The bottom of row `i`'s band among `n` rows (row 0 on top).
fn row_base(i: usize, n: usize) -> f64 {
    (n - 1 - i) as f64
}

/// The frame both charts share: `x` from 0 to `x_max` labelled `x_label`, and one band per label.
fn row_chart<'a, 'b>(
    root: &'a DrawingArea<SVGBackend<'b>, Shift>,
    title: &str,
    x_label: &str,
    x_max: f64,
    labels: &[&str],
) -> Result<RowChart<'a, 'b>, Box<dyn Error>> {
    let n = labels.len().max(1);
    let mut c = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(220)
        .build_cartesian_2d(0.0..x_max, 0.0..n as f64)?;
    let label_of = |y: &f64| {
        let band = y.floor() as usize;
        labels.len().checked_sub(band + 1).map_or_else(String::new, |row| labels[row].to_owned())
    };
    c.configure_mesh()
        .x_desc(x_label)
        .y_labels(n * 2 + 1)
        .y_label_formatter(&|y| if (y.fract() - 0.5).abs() < 0.01 { label_of(y) } else { String::new() })
        .disable_y_mesh()
        .draw()?;
    Ok(c)
}

/// The series legend, lower right.
fn legend<'a, 'b: 'a>(c: &mut RowChart<'a, 'b>) -> Result<(), Box<dyn Error>> {
    c.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    Ok(())
}

/// Draws a chart of `rows` rows, `row_px` pixels each, into `out_svg`, then rasterises it beside it.
fn save(
    out_svg: &Path,
    row_px: u32,
    rows: usize,
    draw: impl FnOnce(&DrawingArea<SVGBackend<'_>, Shift>) -> Result<(), Box<dyn Error>>,
) -> Result<(), LearnError> {
    let fail = |path: &Path, e: String| LearnError::Io { path: path.to_path_buf(), source: std::io::Error::other(e) };
    let drawn = (|| {
        let root = SVGBackend::new(out_svg, (900, 120 + row_px * rows.max(1) as u32)).into_drawing_area();
        root.fill(&WHITE)?;
        draw(&root)?;
        root.present()?;
        Ok::<(), Box<dyn Error>>(())
    })();
    drawn.map_err(|e| fail(out_svg, e.to_string()))?;
    let png = out_svg.with_extension("png");
    svg_to_png(out_svg, &png).map_err(|e| fail(&png, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_charts_draw_every_label_top_down_and_a_png() {
        let dir = std::env::temp_dir().join(format!("evpilot-bars-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let stacked = dir.join("time.svg");
        let bars = [("first".to_owned(), [3.0, 1.0]), ("second".to_owned(), [0.0, 2.0])];
        stacked_bars(&stacked, "time", "wall time [s]", ["pre", "policy"], &bars).unwrap();
        let rates = dir.join("success.svg");
        let rows = [
            ("teacher".to_owned(), [Some([0.94, 0.88, 0.97]), Some([0.92, 0.85, 0.95])]),
            ("student".to_owned(), [Some([0.63, 0.54, 0.71]), None]),
        ];
        interval_bars(&rates, "success", "success rate", ["δ = 0.04", "δ = 0.05"], &rows).unwrap();
        // plotters writes each text element's content on a line of its own.
        let text_of = |label: &str| format!("\n{label}\n</text>");
        for (svg, labels) in [(&stacked, ["first", "second"]), (&rates, ["teacher", "student"])] {
            let text = std::fs::read_to_string(svg).unwrap();
            // The first row's label sits above (smaller SVG y) the second's.
            let y_of = |label: &str| {
                let at = text.find(&text_of(label)).unwrap_or_else(|| panic!("{label} in {}", svg.display()));
                let tag = &text[text[..at].rfind("<text").unwrap()..at];
                let y = tag.split("y=\"").nth(1).unwrap().split('"').next().unwrap();
                y.parse::<f64>().unwrap()
            };
            assert!(y_of(labels[0]) < y_of(labels[1]), "{labels:?} top-down in {}", svg.display());
            assert_eq!(&std::fs::read(svg.with_extension("png")).unwrap()[1..4], b"PNG");
        }
        let text = std::fs::read_to_string(&rates).unwrap();
        for rate in ["0.94", "0.92", "0.63"] {
            assert!(text.contains(&text_of(rate)), "rate {rate} written");
        }
        let two_decimals =
            |l: &str| l.len() == 4 && l.as_bytes()[1] == b'.' && l.bytes().all(|b| b == b'.' || b.is_ascii_digit());
        assert_eq!(text.lines().filter(|l| two_decimals(l)).count(), 3, "three rates, none for the missing one");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
