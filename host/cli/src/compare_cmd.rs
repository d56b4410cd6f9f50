//! `evpilot compare`: two policies' evaluations side by side, each pooled over any number of
//! `evpilot eval` outputs (e.g. one per training seed), as a markdown table: every input's success
//! rate per density, the pooled rates with their Wilson intervals, the difference with Newcombe's
//! interval, where both flew the same forests, the forests only one of them flew through with the
//! exact McNemar test on them, each policy's median closest pass over its successful flights, and
//! on the forests both flew through the median difference of their closest passes with the exact
//! Wilcoxon signed-rank test.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use evpilot_learn::eval::{self, EvalReport, PairedOutcomes, PassComparison, RunResult};

/// Arguments of `evpilot compare`.
#[derive(Debug, clap::Args)]
pub struct CompareArgs {
    /// The first policy's evaluations: `evpilot eval` output directories or their `eval.json`
    /// (comma-separated, e.g. one per training seed).
    #[arg(long, value_delimiter = ',', required = true)]
    pub a: Vec<PathBuf>,
    /// The second policy's evaluations, likewise; the i-th is paired with the first policy's i-th.
    #[arg(long, value_delimiter = ',', required = true)]
    pub b: Vec<PathBuf>,
    /// The first policy's name in the table.
    #[arg(long, default_value = "A")]
    pub name_a: String,
    /// The second policy's name in the table.
    #[arg(long, default_value = "B")]
    pub name_b: String,
}

/// Runs `evpilot compare`.
pub fn run(args: &CompareArgs) -> Result<()> {
    let load = |paths: &[PathBuf]| paths.iter().map(|p| read(p)).collect::<Result<Vec<_>>>();
    let (a, b) = (load(&args.a)?, load(&args.b)?);
    print!("{}", table(&args.name_a, &a, &args.name_b, &b));
    Ok(())
}

/// An evaluation read from `path`, an `eval.json` or the directory holding it.
fn read(path: &Path) -> Result<(String, EvalReport)> {
    let json = if path.is_dir() { path.join("eval.json") } else { path.to_path_buf() };
    let report = EvalReport::read(&json).with_context(|| format!("reading the evaluation {}", json.display()))?;
    Ok((path.display().to_string(), report))
}

/// The densities any of `reports` was flown at, ascending.
fn densities(reports: &[&(String, EvalReport)]) -> Vec<f64> {
    let mut d: Vec<f64> = reports.iter().flat_map(|(_, r)| r.per_density.iter().map(|s| s.density_per_m2)).collect();
    d.sort_by(f64::total_cmp);
    d.dedup();
    d
}

/// Successes and runs at `density`, summed over `reports`.
fn pooled(reports: &[(String, EvalReport)], density: f64) -> (usize, usize) {
    reports.iter().filter_map(|(_, r)| r.at(density)).fold((0, 0), |(s, n), d| (s + d.successes(), n + d.runs))
}

/// `of` applied to the runs at `density` of each pair of `a` and `b` (the i-th of each); `None`
/// unless the two have as many inputs and `of` pairs each.
fn per_pair<T>(
    a: &[(String, EvalReport)],
    b: &[(String, EvalReport)],
    density: f64,
    of: impl Fn(&[RunResult], &[RunResult]) -> Option<T>,
) -> Option<Vec<T>> {
    if a.len() != b.len() {
        return None;
    }
    a.iter().zip(b).map(|((_, ra), (_, rb))| of(&ra.runs_at(density), &rb.runs_at(density))).collect()
}

/// The forests of `density` only one of `a` and `b` flew through, summed over the pairs; `None`
/// unless every pair flew the same forests.
fn paired(a: &[(String, EvalReport)], b: &[(String, EvalReport)], density: f64) -> Option<PairedOutcomes> {
    Some(per_pair(a, b, density, PairedOutcomes::of)?.into_iter().fold(PairedOutcomes::default(), PairedOutcomes::plus))
}

/// The closest passes `a − b` at `density` on the forests both flew through, over all pairs, m;
/// `None` unless every pair flew the same forests.
fn pass_differences_m(a: &[(String, EvalReport)], b: &[(String, EvalReport)], density: f64) -> Option<Vec<f64>> {
    Some(per_pair(a, b, density, eval::paired_pass_differences_m)?.concat())
}

/// The comparison as markdown.
fn table(name_a: &str, a: &[(String, EvalReport)], name_b: &str, b: &[(String, EvalReport)]) -> String {
    let all: Vec<_> = a.iter().chain(b).collect();
    let ds = densities(&all);
    let mut t = String::from("| Evaluation |");
    for d in &ds {
        let _ = write!(t, " δ = {d} |");
    }
    let _ = writeln!(t, "\n|---|{}", "---|".repeat(ds.len()));
    let cell = |(s, n): (usize, usize)| {
        let (lo, hi) = eval::wilson_interval_95(s, n);
        let rate = if n == 0 { 0.0 } else { s as f64 / n as f64 };
        format!("{rate:.2} ({lo:.2}–{hi:.2}), {s}/{n}")
    };
    for (name, reports) in [(name_a, a), (name_b, b)] {
        for (path, r) in reports {
            let _ = write!(t, "| {name}: `{path}` |");
            for &d in &ds {
                let _ = write!(t, " {} |", r.at(d).map_or("–".to_owned(), |s| cell((s.successes(), s.runs))));
            }
            t.push('\n');
        }
        if reports.len() > 1 {
            let _ = write!(t, "| **{name}, pooled** |");
            for &d in &ds {
                let _ = write!(t, " **{}** |", cell(pooled(reports, d)));
            }
            t.push('\n');
        }
    }
    let _ = write!(t, "| **{name_a} − {name_b}** (Newcombe's 95 % interval) |");
    for &d in &ds {
        let ((sa, na), (sb, nb)) = (pooled(a, d), pooled(b, d));
        if na == 0 || nb == 0 {
            t.push_str(" – |");
            continue;
        }
        let (lo, hi) = eval::difference_interval_95((sa, na), (sb, nb));
        let diff = sa as f64 / na as f64 - sb as f64 / nb as f64;
        let _ = write!(t, " **{diff:+.2}** ({lo:+.2} to {hi:+.2}) |");
    }
    t.push('\n');
    let pairs: Vec<_> = ds.iter().map(|&d| paired(a, b, d)).collect();
    if pairs.iter().any(Option::is_some) {
        let _ = write!(t, "| Same forests: only {name_a} / only {name_b} through (exact McNemar p) |");
        for p in &pairs {
            let _ = match p {
                Some(p) => write!(t, " {} / {} ({}) |", p.only_a, p.only_b, eval::p_text(p.mcnemar_exact_p())),
                None => write!(t, " not the same forests |"),
            };
        }
        t.push('\n');
    }
    let pass = |reports: &[(String, EvalReport)], d: f64| {
        eval::successes_median_pass(
            reports.iter().flat_map(|(_, r)| r.runs.iter().filter(move |x| x.density_per_m2 == d)),
        )
    };
    let passes: Vec<_> = ds.iter().map(|&d| (pass(a, d), pass(b, d))).collect();
    if passes.iter().any(|p| p.0.is_some() || p.1.is_some()) {
        let _ = write!(t, "| Closest pass of the successes, median: {name_a} / {name_b} [m] |");
        for &(pa, pb) in &passes {
            let _ = write!(t, " {} / {} |", eval::metres(pa), eval::metres(pb));
        }
        t.push('\n');
    }
    let diffs: Vec<_> = ds.iter().map(|&d| pass_differences_m(a, b, d).and_then(|v| PassComparison::of(&v))).collect();
    if diffs.iter().any(Option::is_some) {
        let _ = write!(
            t,
            "| Closest pass where both flew through: median {name_a} − {name_b} (forests, exact Wilcoxon signed-rank p) |"
        );
        for c in diffs {
            let _ = write!(t, " {} |", c.map_or("–".to_owned(), |c| c.text()));
        }
        t.push('\n');
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_learn::eval::DensitySummary;

    /// A report with the given outcomes per density, on forest seeds 1, 2, … at each.
    fn report(densities: &[(f64, &[bool])]) -> (String, EvalReport) {
        let mut runs = Vec::new();
        let per_density = densities
            .iter()
            .map(|&(d, outcomes)| {
                for (i, &success) in outcomes.iter().enumerate() {
                    let seed = i as u64 + 1;
                    runs.push(RunResult { index: runs.len(), density_per_m2: d, seed, success, ..Default::default() });
                }
                let s = outcomes.iter().filter(|&&x| x).count();
                DensitySummary {
                    density_per_m2: d,
                    runs: outcomes.len(),
                    success_rate: s as f64 / outcomes.len() as f64,
                    mean_velocity_mps: 0.0,
                    mean_distance_before_crash_m: None,
                    crash_causes: Default::default(),
                    flight_out_of_view: None,
                    feature_gap_l1: None,
                    median_closest_pass_m: None,
                }
            })
            .collect();
        ("r".into(), EvalReport { policy: "p".into(), command_speed_mps: 10.0, per_density, runs })
    }

    #[test]
    fn pools_the_inputs_and_pairs_the_same_forests() {
        let (t, f) = (true, false);
        let a = [report(&[(0.04, &[t, t, f, f])]), report(&[(0.04, &[t, t, t, f])])];
        let b = [report(&[(0.04, &[t, f, f, f])]), report(&[(0.04, &[f, t, f, f])])];
        assert_eq!(pooled(&a, 0.04), (5, 8));
        assert_eq!(pooled(&b, 0.04), (2, 8));
        let p = paired(&a, &b, 0.04).unwrap();
        assert_eq!((p.both, p.only_a, p.only_b, p.neither), (2, 3, 0, 3));
        let md = table("approx", &a, "bc", &b);
        assert!(md.contains("**approx, pooled** | **0.62"), "{md}");
        assert!(md.contains("**approx − bc**"), "{md}");
        // 3 discordant forests all one way: p = 2 / 2³.
        assert!(md.contains("3 / 0 (p = 0.250)"), "{md}");
        assert_eq!(eval::p_text(2.0 / 1024.0), "p = 0.002");
        assert_eq!(eval::p_text(1e-4), "p < 0.001");
        // A density flown by one side only, and unpaired inputs.
        let c = [report(&[(0.04, &[t, f, f, f]), (0.05, &[t])])];
        assert_eq!(paired(&a, &c, 0.04), None, "two against one");
        let md = table("a", &a[..1], "c", &c);
        assert!(md.contains("δ = 0.05") && md.contains("| – |"), "{md}");
        assert_eq!(paired(&a[..1], &c, 0.05), None, "a flew no forest at 0.05");
        assert!(!md.contains("Closest pass"), "no closest passes in the inputs: {md}");
    }

    #[test]
    fn the_closest_pass_row_pools_each_sides_successes() {
        let (t, f) = (true, false);
        let with_passes = |mut r: (String, EvalReport), passes: &[f64]| {
            for (run, &p) in r.1.runs.iter_mut().zip(passes) {
                run.closest_pass_m = Some(p);
            }
            r
        };
        let a = [
            with_passes(report(&[(0.04, &[t, t, f])]), &[0.8, 0.6, 0.1]),
            with_passes(report(&[(0.04, &[t, f, f])]), &[0.3, 0.2, 0.1]),
        ];
        let b = [report(&[(0.04, &[t, t, t])]), report(&[(0.04, &[t, t, t])])];
        let md = table("a", &a, "b", &b);
        // a's successes passed 0.8, 0.6 and 0.3 m; b's evaluations predate the measure.
        assert!(md.contains("| Closest pass of the successes, median: a / b [m] | 0.60 / – |"), "{md}");
        assert!(!md.contains("where both flew through"), "no pair with two passes: {md}");
        // Both through on forests 1 and 2 of the first pair and 1 of the second: a − b = +0.3,
        // +0.1 and −0.2 m, median +0.1; W⁺ = 3 + 1 of ranks 1 to 3: 2 · P(W⁺ ≥ 4) = 2 · 3/8.
        let b = [
            with_passes(report(&[(0.04, &[t, t, t])]), &[0.5, 0.5, 0.9]),
            with_passes(report(&[(0.04, &[t, t, t])]), &[0.5, 0.3, 0.3]),
        ];
        let md = table("a", &a, "b", &b);
        assert!(
            md.contains("median a − b (forests, exact Wilcoxon signed-rank p) | +0.10 m (3 forests, p = 0.750) |"),
            "{md}"
        );
        assert_eq!(pass_differences_m(&a, &b[..1], 0.04), None, "two against one");
    }
}
