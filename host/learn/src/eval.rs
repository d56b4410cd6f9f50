//! The evaluation harness every stage uses: fly a policy on the paper's 20 test forests (or on forests
//! from user-given seeds and densities), one episode each, in parallel; summarise success rate, mean
//! velocity, mean distance before a crash, crash causes and how often the direction of flight lay
//! outside the event camera's view per density; write JSON, markdown, one trajectory CSV and one
//! top-down plot per run.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use evpilot_sim::forest::Forest;
use evpilot_sim::math::Quat;
use evpilot_sim::plot::{Flight, top_down_svg};
use evpilot_sim::testset::{self, TestForest};
use evpilot_sim::trajectory::{self, Sample};
use evpilot_sim::{Env, EnvModel, EpisodeStats, Policy, Scenario};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::LearnError;
use crate::signed_rank;

/// One evaluation episode: a forest (density, seed) flown from the test-set start with the test-set
/// command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalCase {
    /// Index in the case list (the test-forest index for the paper's set).
    pub index: usize,
    /// Tree density δ, trees/m².
    pub density_per_m2: f64,
    /// Forest seed.
    pub seed: u64,
}

impl EvalCase {
    /// The scenario of this case under `model` (start and command as the paper's test set).
    pub fn scenario(&self, model: &EnvModel) -> Scenario {
        testset::scenario(
            model,
            &TestForest { index: self.index, density_per_m2: self.density_per_m2, seed: self.seed },
        )
    }
}

/// The paper's 20 test forests.
pub fn paper_cases() -> Vec<EvalCase> {
    testset::test_forests()
        .into_iter()
        .map(|t| EvalCase { index: t.index, density_per_m2: t.density_per_m2, seed: t.seed })
        .collect()
}

/// Base seed of the validation forests, disjoint from the test forests, for
/// choosing among checkpoints during training without looking at the test set.
pub const VALIDATION_SEED_BASE: u64 = 10_000_000;

/// `per_density` validation forests per test density (same start and command as the test set, other
/// seeds).
pub fn validation_cases(per_density: usize) -> Vec<EvalCase> {
    let seeds: Vec<u64> = (0..per_density as u64).map(|i| VALIDATION_SEED_BASE + i).collect();
    custom_cases(&seeds, &testset::TEST_DENSITIES_PER_M2)
}

/// The `[eval]` section: the run report's evaluations beyond the paper's 20 test forests.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Held-out forests per test density ([`heldout_cases`]) on which the main job flies every policy
    /// again (0: none). Ten per density give 95 % intervals about ±0.25 wide; forty about ±0.15.
    pub heldout_forests_per_density: usize,
}

impl EvalConfig {
    /// Most held-out forests per density accepted.
    pub const MAX_HELDOUT_FORESTS: usize = 100_000;

    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), LearnError> {
        let n = self.heldout_forests_per_density;
        if n > Self::MAX_HELDOUT_FORESTS {
            return Err(LearnError::Hyper {
                field: "eval.heldout_forests_per_density",
                value: n.to_string(),
                allowed: "≤ 100000",
            });
        }
        Ok(())
    }
}

/// Base seed of the held-out forests of the run report, disjoint from the test forests and from the
/// validation forests the teacher's checkpoints are chosen on.
pub const HELDOUT_SEED_BASE: u64 = 30_000_000;

/// `per_density` held-out forests per test density (same start and command as the test set, seeds
/// from [`HELDOUT_SEED_BASE`]).
pub fn heldout_cases(per_density: usize) -> Vec<EvalCase> {
    let seeds: Vec<u64> = (0..per_density as u64).map(|i| HELDOUT_SEED_BASE + i).collect();
    custom_cases(&seeds, &testset::TEST_DENSITIES_PER_M2)
}

/// Every combination of `densities` × `seeds`, in that order.
pub fn custom_cases(seeds: &[u64], densities: &[f64]) -> Vec<EvalCase> {
    densities
        .iter()
        .flat_map(|&d| seeds.iter().map(move |&s| (d, s)))
        .enumerate()
        .map(|(index, (density_per_m2, seed))| EvalCase { index, density_per_m2, seed })
        .collect()
}

/// Result of one episode.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// Case index.
    pub index: usize,
    /// Tree density, trees/m².
    pub density_per_m2: f64,
    /// Forest seed.
    pub seed: u64,
    /// More than the success distance along the command without a crash.
    pub success: bool,
    /// How it ended (`tree`, `ground`, `ceiling`, `wall`, `success`, `time-limit`).
    pub end: String,
    /// Distance along the command, m.
    pub progress_m: f64,
    /// Mean speed, m/s.
    pub mean_speed_mps: f64,
    /// Episode length, control steps.
    pub steps: u32,
    /// Steps flown faster than [`VIEW_MIN_SPEED_MPS`] (0 in files written before it was counted).
    #[serde(default)]
    pub fast_steps: u32,
    /// Those of them whose direction of flight lay outside the camera's horizontal field of view.
    #[serde(default)]
    pub out_of_view_steps: u32,
    /// An event student's feature gap along the flight ([`Flown::feature_gap_l1`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub feature_gap_l1: Option<f64>,
    /// The flight's closest pass ([`closest_pass_m`]; `None` in files written before it was measured,
    /// or when no tree came within [`CLOSEST_PASS_RANGE_M`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closest_pass_m: Option<f64>,
}

/// Horizontal speed above which a step's direction of flight counts for the camera's view, m/s.
pub const VIEW_MIN_SPEED_MPS: f64 = 3.0;

/// ([`RunResult::fast_steps`], [`RunResult::out_of_view_steps`]) of a flight: the steps faster than
/// [`VIEW_MIN_SPEED_MPS`], and those whose horizontal velocity points more than `hfov_deg / 2` away
/// from the heading (the body x axis on the ground plane, the camera's axis). An event student cannot
/// see where it flies in those; a teacher that flies so gives it nothing to learn from.
pub fn flight_out_of_view(samples: &[Sample], hfov_deg: f64) -> (u32, u32) {
    let cos_half = (0.5 * hfov_deg).to_radians().cos();
    let (mut fast, mut out) = (0, 0);
    for s in samples {
        let [vx, vy, _] = s.vel_world_mps;
        let speed = vx.hypot(vy);
        if speed <= VIEW_MIN_SPEED_MPS {
            continue;
        }
        let [w, x, y, z] = s.att_wxyz;
        let [hx, hy] = Quat { w, x, y, z }.heading_xy();
        fast += 1;
        out += u32::from((vx * hx + vy * hy) / speed < cos_half);
    }
    (fast, out)
}

/// Trees farther than this from every point of a flight do not count for its closest pass, m.
pub const CLOSEST_PASS_RANGE_M: f64 = 5.0;

/// The smallest horizontal distance from the quadrotor's centre to a tree surface along a flight, m:
/// exact on the straight segments between consecutive samples (heights ignored); `None` if no tree
/// came within [`CLOSEST_PASS_RANGE_M`]. A flight that ends in a tree passes at most its collision
/// radius from it; how close the successful flights pass is how much margin a policy keeps.
pub fn closest_pass_m(forest: &Forest, samples: &[Sample]) -> Option<f64> {
    samples
        .windows(2)
        .filter_map(|w| forest.sweep_clearance_m(w[0].pos_world_m, w[1].pos_world_m, CLOSEST_PASS_RANGE_M))
        .min_by(f64::total_cmp)
}

/// Summary of the runs at one density.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DensitySummary {
    /// Tree density, trees/m².
    pub density_per_m2: f64,
    /// Number of runs.
    pub runs: usize,
    /// Fraction of successful runs.
    pub success_rate: f64,
    /// Mean over runs of the mean speed, m/s (the paper's "mean velocity").
    pub mean_velocity_mps: f64,
    /// Mean distance along the command of the runs that crashed, m (`None` without crashes).
    pub mean_distance_before_crash_m: Option<f64>,
    /// Crash causes and their counts.
    pub crash_causes: BTreeMap<String, usize>,
    /// Fraction of the runs' fast steps flown outside the camera's view (`None` without fast steps).
    #[serde(default)]
    pub flight_out_of_view: Option<f64>,
    /// Mean over the runs of [`RunResult::feature_gap_l1`] (`None` for policies without one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub feature_gap_l1: Option<f64>,
    /// Median [`RunResult::closest_pass_m`] of the successful runs, m (`None` if none has one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub median_closest_pass_m: Option<f64>,
}

/// Everything one evaluation produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// What was flown.
    pub policy: String,
    /// Commanded speed, m/s.
    pub command_speed_mps: f64,
    /// Per-density summaries, in ascending density.
    pub per_density: Vec<DensitySummary>,
    /// Every run.
    pub runs: Vec<RunResult>,
}

/// One flown case.
#[derive(Clone, Debug)]
pub struct Flown {
    /// Samples, start included.
    pub samples: Vec<Sample>,
    /// Episode statistics.
    pub stats: EpisodeStats,
    /// For an event student, the mean over its steps of the mean absolute difference between its
    /// encoder's features h_S and its approximate student's F̂_S(o): how far from the features the
    /// online stage trained A on the student's own flight takes it.
    pub feature_gap_l1: Option<f64>,
}

impl From<(Vec<Sample>, EpisodeStats)> for Flown {
    fn from((samples, stats): (Vec<Sample>, EpisodeStats)) -> Self {
        Self { samples, stats, feature_gap_l1: None }
    }
}

/// How one case is flown: in the scenario given (whose forest the plots and the closest pass use).
pub type FlyFn<'a> = dyn Fn(&EvalCase, Scenario) -> Result<Flown, LearnError> + Sync + 'a;

/// Flies every case with `fly` in parallel; writes `runNN.csv` and `runNN.svg` into `out_dir` if given.
pub fn evaluate_with(
    model: &EnvModel,
    policy: &str,
    cases: &[EvalCase],
    fly: &FlyFn<'_>,
    out_dir: Option<&Path>,
    on_done: &(dyn Fn() + Sync),
) -> Result<EvalReport, LearnError> {
    if let Some(dir) = out_dir {
        std::fs::create_dir_all(dir).map_err(|source| LearnError::Io { path: dir.to_path_buf(), source })?;
    }
    let success_m = model.cfg.task.success_distance_m;
    let hfov_deg = model.cfg.camera.hfov_deg;
    // Fix the caller's LibTorch thread count before the workers lower the default for new threads.
    tch::get_num_threads();
    let runs = cases
        .par_iter()
        .map(|case| {
            one_torch_thread_here();
            let scenario = case.scenario(model);
            let forest = scenario.forest.clone();
            let Flown { samples, stats, feature_gap_l1 } = fly(case, scenario)?;
            let (fast_steps, out_of_view_steps) = flight_out_of_view(&samples, hfov_deg);
            if let Some(dir) = out_dir {
                write_run(dir, case, &forest, &samples, &stats)?;
            }
            on_done();
            Ok(RunResult {
                index: case.index,
                density_per_m2: case.density_per_m2,
                seed: case.seed,
                success: stats.success(success_m),
                end: stats.end_label().to_owned(),
                progress_m: stats.progress_m,
                mean_speed_mps: stats.mean_speed_mps(),
                steps: stats.steps,
                fast_steps,
                out_of_view_steps,
                feature_gap_l1,
                closest_pass_m: closest_pass_m(&forest, &samples),
            })
        })
        .collect::<Result<Vec<_>, LearnError>>()?;
    Ok(EvalReport {
        policy: policy.to_owned(),
        command_speed_mps: model.cfg.task.eval_speed_mps,
        per_density: summarise(&runs),
        runs,
    })
}

/// Runs the calling thread's LibTorch operations on that thread alone.
///
/// Parallel flights run on rayon's workers, so the cores are already busy. A worker whose LibTorch
/// operations used OpenMP would start a team of its own; libgomp, then managing more threads than
/// there are CPUs, cuts every team's spin-wait short for the rest of the process, and the main
/// thread's training ran 1.5x to 2.4x slower after an evaluation. LibTorch's default for threads that
/// have not used it yet becomes one thread too.
fn one_torch_thread_here() {
    if tch::get_num_threads() != 1 {
        tch::set_num_threads(1);
    }
}

/// [`evaluate_with`] for a [`Policy`] flying the simulator directly; `make_policy` gives each parallel
/// flight its own instance.
pub fn evaluate_policy(
    model: &EnvModel,
    policy: &str,
    cases: &[EvalCase],
    make_policy: &(dyn Fn() -> Box<dyn Policy> + Sync),
    out_dir: Option<&Path>,
    on_done: &(dyn Fn() + Sync),
) -> Result<EvalReport, LearnError> {
    let fly = |_: &EvalCase, scenario: Scenario| {
        let mut env = Env::new(model.clone(), scenario);
        let samples = env.fly(make_policy().as_mut())?;
        Ok((samples, env.state().stats).into())
    };
    evaluate_with(model, policy, cases, &fly, out_dir, on_done)
}

fn write_run(
    dir: &Path,
    case: &EvalCase,
    forest: &Forest,
    samples: &[Sample],
    stats: &EpisodeStats,
) -> Result<(), LearnError> {
    let name = format!("run{:02}", case.index);
    let csv = dir.join(format!("{name}.csv"));
    trajectory::write_csv(&csv, samples).map_err(|source| LearnError::Io { path: csv, source })?;
    let crashed = stats.done.is_some_and(|d| d.is_crash());
    let title = format!("run {} (δ = {}, seed {}): {}", case.index, case.density_per_m2, case.seed, stats.end_label());
    let svg = dir.join(format!("{name}.svg"));
    top_down_svg(&svg, &title, forest, &[Flight { samples, crashed }])
        .map_err(|e| LearnError::Io { path: svg, source: std::io::Error::other(e.to_string()) })
}

fn summarise(runs: &[RunResult]) -> Vec<DensitySummary> {
    let mut densities: Vec<f64> = runs.iter().map(|r| r.density_per_m2).collect();
    densities.sort_by(f64::total_cmp);
    densities.dedup();
    densities
        .into_iter()
        .map(|d| {
            let rs: Vec<&RunResult> = runs.iter().filter(|r| r.density_per_m2 == d).collect();
            let n = rs.len() as f64;
            let crashed: Vec<&&RunResult> = rs.iter().filter(|r| is_crash_label(&r.end)).collect();
            let mut crash_causes = BTreeMap::new();
            for r in &crashed {
                *crash_causes.entry(r.end.clone()).or_insert(0) += 1;
            }
            DensitySummary {
                density_per_m2: d,
                runs: rs.len(),
                success_rate: rs.iter().filter(|r| r.success).count() as f64 / n,
                mean_velocity_mps: rs.iter().map(|r| r.mean_speed_mps).sum::<f64>() / n,
                mean_distance_before_crash_m: (!crashed.is_empty())
                    .then(|| crashed.iter().map(|r| r.progress_m).sum::<f64>() / crashed.len() as f64),
                crash_causes,
                flight_out_of_view: out_of_view_share(rs.iter().copied()),
                feature_gap_l1: mean_feature_gap(rs.iter().copied()),
                median_closest_pass_m: successes_median_pass(rs.iter().copied()),
            }
        })
        .collect()
}

/// The median closest pass of the successful `runs` that have one: the mean of the middle two for
/// an even count; `None` if none has one.
pub fn successes_median_pass<'a>(runs: impl Iterator<Item = &'a RunResult>) -> Option<f64> {
    median(runs.filter(|r| r.success).filter_map(|r| r.closest_pass_m).collect())
}

/// The median of `v`: the mean of the middle two for an even count; `None` if `v` is empty.
fn median(mut v: Vec<f64>) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    (n > 0).then(|| 0.5 * (v[(n - 1) / 2] + v[n / 2]))
}

/// Mean feature gap of those of `runs` that have one (`None` if none has).
fn mean_feature_gap<'a>(runs: impl Iterator<Item = &'a RunResult>) -> Option<f64> {
    let gaps: Vec<f64> = runs.filter_map(|r| r.feature_gap_l1).collect();
    (!gaps.is_empty()).then(|| gaps.iter().sum::<f64>() / gaps.len() as f64)
}

/// Fraction of the fast steps of `runs` flown outside the camera's view (`None` without fast steps).
fn out_of_view_share<'a>(runs: impl Iterator<Item = &'a RunResult>) -> Option<f64> {
    let (fast, out) = runs.fold((0, 0), |(f, o), r| (f + r.fast_steps, o + r.out_of_view_steps));
    (fast > 0).then(|| f64::from(out) / f64::from(fast))
}

/// The Wilson score interval of a success rate at 95 % confidence, `(low, high)`, for `successes` of
/// `runs` (`(0, 1)` without runs). With the paper's 10 forests per density it is about ±0.25 wide:
/// differences of one or two forests between methods are within it.
pub fn wilson_interval_95(successes: usize, runs: usize) -> (f64, f64) {
    if runs == 0 {
        return (0.0, 1.0);
    }
    const Z: f64 = 1.959_963_984_540_054; // the standard normal's 97.5 % quantile
    let (n, p) = (runs as f64, successes as f64 / runs as f64);
    let centre = (p + Z * Z / (2.0 * n)) / (1.0 + Z * Z / n);
    let half = Z / (1.0 + Z * Z / n) * (p * (1.0 - p) / n + Z * Z / (4.0 * n * n)).sqrt();
    // At 0 and at `runs` successes a bound is exactly 0 or 1; rounding would leave it a hair inside.
    let low = if successes == 0 { 0.0 } else { (centre - half).max(0.0) };
    let high = if successes >= runs { 1.0 } else { (centre + half).min(1.0) };
    (low, high)
}

/// A 95 % interval `(low, high)` for the difference `a − b` of two success rates, each given as
/// `(successes, runs)`: Newcombe's hybrid score interval (method 10 of Newcombe 1998), built from the
/// two rates' Wilson intervals. It treats the samples as independent, so for two methods flown on
/// the same forests it is conservative (wider than a paired interval).
pub fn difference_interval_95(a: (usize, usize), b: (usize, usize)) -> (f64, f64) {
    let rate = |(s, n): (usize, usize)| if n == 0 { 0.0 } else { s as f64 / n as f64 };
    let (pa, pb) = (rate(a), rate(b));
    let ((la, ua), (lb, ub)) = (wilson_interval_95(a.0, a.1), wilson_interval_95(b.0, b.1));
    let d = pa - pb;
    (d - (pa - la).hypot(ub - pb), d + (ua - pa).hypot(pb - lb))
}

/// The runs of `a` and `b` paired by forest (seed and density), in ascending order of the forest;
/// `None` unless both flew exactly the same set of forests, each once.
pub fn same_forests<'r>(a: &'r [RunResult], b: &'r [RunResult]) -> Option<Vec<(&'r RunResult, &'r RunResult)>> {
    let by_case = |runs: &'r [RunResult]| -> BTreeMap<_, &'r RunResult> {
        runs.iter().map(|r| ((r.seed, r.density_per_m2.to_bits()), r)).collect()
    };
    let (cases_a, cases_b) = (by_case(a), by_case(b));
    // A forest flown twice on either side, or one the other did not fly: no pairing.
    if cases_a.len() != a.len() || cases_b.len() != b.len() || cases_a.keys().ne(cases_b.keys()) {
        return None;
    }
    Some(cases_a.into_values().zip(cases_b.into_values()).collect())
}

/// The differences `a − b` of the closest passes ([`RunResult::closest_pass_m`]), m, on the forests
/// both flew through where both have one, in [`same_forests`]' order; `None` unless they flew the
/// same forests. Positive: `a` kept the wider berth.
pub fn paired_pass_differences_m(a: &[RunResult], b: &[RunResult]) -> Option<Vec<f64>> {
    let pairs = same_forests(a, b)?;
    Some(
        pairs
            .into_iter()
            .filter(|(x, y)| x.success && y.success)
            .filter_map(|(x, y)| Some(x.closest_pass_m? - y.closest_pass_m?))
            .collect(),
    )
}

/// Two policies' closest passes compared on the forests both flew through
/// ([`paired_pass_differences_m`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PassComparison {
    /// Median of the differences `a − b`, m (the mean of the middle two for an even count).
    pub median_difference_m: f64,
    /// Number of forests compared.
    pub forests: usize,
    /// The exact Wilcoxon signed-rank test's two-sided p-value (`None` if every difference is 0).
    pub p_two_sided: Option<f64>,
}

impl PassComparison {
    /// The comparison of the differences `a − b` in `differences_m`; `None` if there are none.
    pub fn of(differences_m: &[f64]) -> Option<Self> {
        Some(Self {
            median_difference_m: median(differences_m.to_vec())?,
            forests: differences_m.len(),
            p_two_sided: signed_rank::wilcoxon_signed_rank(differences_m).map(|t| t.p_two_sided),
        })
    }

    /// A table cell, e.g. `+0.10 m (63 forests, p = 0.013)`.
    pub fn text(&self) -> String {
        let p = self.p_two_sided.map_or("all equal".to_owned(), p_text);
        format!("{:+.2} m ({} forests, {p})", self.median_difference_m, self.forests)
    }
}

/// A p-value to three decimals, `p < 0.001` below them.
pub fn p_text(p: f64) -> String {
    if p < 0.001 { "p < 0.001".to_owned() } else { format!("p = {p:.3}") }
}

/// Two policies' outcomes on the same forests, counted per forest (the discordant pairs are what a
/// paired comparison rests on).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PairedOutcomes {
    /// Forests both policies flew through.
    pub both: usize,
    /// Forests only the first flew through.
    pub only_a: usize,
    /// Forests only the second flew through.
    pub only_b: usize,
    /// Forests neither flew through.
    pub neither: usize,
}

impl PairedOutcomes {
    /// The outcomes of `a` and `b` on the forests (seed and density) both flew; `None` unless they
    /// flew exactly the same set of forests ([`same_forests`]).
    pub fn of(a: &[RunResult], b: &[RunResult]) -> Option<Self> {
        let mut p = Self::default();
        for (x, y) in same_forests(a, b)? {
            match (x.success, y.success) {
                (true, true) => p.both += 1,
                (true, false) => p.only_a += 1,
                (false, true) => p.only_b += 1,
                (false, false) => p.neither += 1,
            }
        }
        Some(p)
    }

    /// The sum of two counts (e.g. two training seeds' pairs).
    pub fn plus(self, o: Self) -> Self {
        Self {
            both: self.both + o.both,
            only_a: self.only_a + o.only_a,
            only_b: self.only_b + o.only_b,
            neither: self.neither + o.neither,
        }
    }

    /// The two-sided p-value of the exact McNemar test (a sign test on the discordant pairs): the
    /// chance, if either policy were as likely as the other to be the one that flew through, of a
    /// split of the `only_a + only_b` discordant forests at least as uneven as this one.
    pub fn mcnemar_exact_p(&self) -> f64 {
        let (n, k) = (self.only_a + self.only_b, self.only_a.min(self.only_b));
        // ln P(X = i) for X ~ Binomial(n, 1/2), from ln C(n, i) built up term by term.
        let mut ln_c = 0.0f64;
        let ln_terms: Vec<f64> = (0..=k)
            .map(|i| {
                if i > 0 {
                    ln_c += ((n - i + 1) as f64 / i as f64).ln();
                }
                ln_c - n as f64 * std::f64::consts::LN_2
            })
            .collect();
        let max = ln_terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let tail = max.exp() * ln_terms.iter().map(|t| (t - max).exp()).sum::<f64>();
        (2.0 * tail).min(1.0)
    }
}

impl DensitySummary {
    /// The number of successful runs.
    pub fn successes(&self) -> usize {
        (self.success_rate * self.runs as f64).round() as usize
    }

    /// The success rate's 95 % Wilson interval ([`wilson_interval_95`]).
    pub fn success_interval_95(&self) -> (f64, f64) {
        wilson_interval_95(self.successes(), self.runs)
    }

    /// The success rate with its 95 % interval, e.g. `0.40 (0.17–0.69)`.
    pub fn success_text(&self) -> String {
        let (lo, hi) = self.success_interval_95();
        format!("{:.2} ({lo:.2}–{hi:.2})", self.success_rate)
    }
}

/// A fraction as a whole percentage, `–` when there is none.
pub fn percent(fraction: Option<f64>) -> String {
    fraction.map_or("–".to_owned(), |f| format!("{:.0} %", 100.0 * f))
}

/// A distance to centimetres, in m without the unit (`–` for `None`): a table cell.
pub fn metres(distance_m: Option<f64>) -> String {
    distance_m.map_or("–".to_owned(), |d| format!("{d:.2}"))
}

fn is_crash_label(end: &str) -> bool {
    matches!(end, "tree" | "ground" | "ceiling" | "wall")
}

impl EvalReport {
    /// Fraction of all runs' fast steps flown outside the camera's view (`None` without fast steps).
    pub fn flight_out_of_view(&self) -> Option<f64> {
        out_of_view_share(self.runs.iter())
    }

    /// Median closest pass of all successful runs, m (`None` if none has one).
    pub fn median_closest_pass_m(&self) -> Option<f64> {
        successes_median_pass(self.runs.iter())
    }

    /// Success rate and mean velocity at `density` (the paper's table cells), if it was evaluated.
    pub fn at(&self, density: f64) -> Option<&DensitySummary> {
        self.per_density.iter().find(|s| s.density_per_m2 == density)
    }

    /// The runs flown at `density`.
    pub fn runs_at(&self, density: f64) -> Vec<RunResult> {
        self.runs.iter().filter(|r| r.density_per_m2 == density).cloned().collect()
    }

    /// The report as markdown: the summary table, then one row per run.
    pub fn markdown(&self) -> String {
        let mut m = String::new();
        let _ = writeln!(m, "# Evaluation: {}\n\nCommand +x at {} m/s.\n", self.policy, self.command_speed_mps);
        let _ = writeln!(
            m,
            "| δ [trees/m²] | Runs | Success rate (95 % interval) | Mean velocity [m/s] | Mean distance before crash [m] \
             | Crash causes | Flight out of the camera's view | Closest pass, successes (median) [m] |"
        );
        let _ = writeln!(m, "|---|---|---|---|---|---|---|---|");
        for s in &self.per_density {
            let dist = s.mean_distance_before_crash_m.map_or("–".to_owned(), |d| format!("{d:.1}"));
            let causes: Vec<String> = s.crash_causes.iter().map(|(k, v)| format!("{k} {v}")).collect();
            let causes = if causes.is_empty() { "–".to_owned() } else { causes.join(", ") };
            let view = percent(s.flight_out_of_view);
            let pass = metres(s.median_closest_pass_m);
            let _ = writeln!(
                m,
                "| {} | {} | {} | {:.2} | {dist} | {causes} | {view} | {pass} |",
                s.density_per_m2,
                s.runs,
                s.success_text(),
                s.mean_velocity_mps
            );
        }
        let gaps: Vec<String> = self
            .per_density
            .iter()
            .filter_map(|s| s.feature_gap_l1.map(|g| format!("{g:.4} at δ = {}", s.density_per_m2)))
            .collect();
        if !gaps.is_empty() {
            let _ = writeln!(m, "\nFeature gap along the flights, mean |h_S − F̂_S(o)|: {}.", gaps.join(", "));
        }
        let _ = writeln!(
            m,
            "\n| Run | δ | Seed | End | Progress [m] | Mean speed [m/s] | Steps | Closest pass [m] |\n\
             |---|---|---|---|---|---|---|---|"
        );
        for r in &self.runs {
            let pass = metres(r.closest_pass_m);
            let _ = writeln!(
                m,
                "| {} | {} | {} | {} | {:.1} | {:.2} | {} | {pass} |",
                r.index, r.density_per_m2, r.seed, r.end, r.progress_m, r.mean_speed_mps, r.steps
            );
        }
        m
    }

    /// Reads an `eval.json` written by [`EvalReport::write`].
    pub fn read(path: &Path) -> Result<Self, LearnError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| LearnError::Io { path: path.to_path_buf(), source })?;
        serde_json::from_str(&text)
            .map_err(|e| LearnError::Io { path: path.to_path_buf(), source: std::io::Error::other(e.to_string()) })
    }

    /// Writes `eval.json` and `eval.md` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), LearnError> {
        std::fs::create_dir_all(dir).map_err(|source| LearnError::Io { path: dir.to_path_buf(), source })?;
        let json = serde_json::to_string_pretty(self).map_err(|e| LearnError::Io {
            path: dir.join("eval.json"),
            source: std::io::Error::other(e.to_string()),
        })?;
        for (name, text) in [("eval.json", json), ("eval.md", self.markdown())] {
            let path = dir.join(name);
            std::fs::write(&path, text).map_err(|source| LearnError::Io { path, source })?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_sim::SimConfig;
    use evpilot_sim::forest::Tree;

    /// Flies straight along +x at the commanded speed with a P controller on velocity and height
    /// (the scripted reference controller without steering).
    fn straight() -> Box<dyn Policy> {
        Box::new(evpilot_sim::controller::HoverAndGo { clear_m: 0.0, ..Default::default() })
    }

    fn fly_in(model: &EnvModel, trees: Vec<Tree>) -> RunResult {
        let fly = |_: &EvalCase, mut scenario: Scenario| {
            scenario.forest = Forest::from_trees(&model.cfg.world, trees.clone());
            let mut env = Env::new(model.clone(), scenario);
            let samples = env.fly(straight().as_mut())?;
            Ok((samples, env.state().stats).into())
        };
        let case = EvalCase { index: 0, density_per_m2: 0.04, seed: 1 };
        let report = evaluate_with(model, "straight", &[case], &fly, None, &|| ()).unwrap();
        report.runs[0].clone()
    }

    #[test]
    fn the_success_interval_is_wilsons_as_newcombe_tabulates_it() {
        // Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score, no
        // continuity correction), to the 4 decimals printed there.
        for (k, n, lo, hi) in
            [(81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611), (1, 29, 0.0061, 0.1718)]
        {
            let (l, h) = wilson_interval_95(k, n);
            assert!((l - lo).abs() < 5e-5 && (h - hi).abs() < 5e-5, "{k}/{n}: ({l:.5}, {h:.5}), table ({lo}, {hi})");
        }
        for k in 0..=10 {
            let ((l, h), (l2, h2)) = (wilson_interval_95(k, 10), wilson_interval_95(10 - k, 10));
            assert!((l - (1.0 - h2)).abs() < 1e-12 && (h - (1.0 - l2)).abs() < 1e-12, "symmetric in k ↔ n − k");
            assert!(l <= k as f64 / 10.0 && k as f64 / 10.0 <= h, "holds the rate");
        }
        let s = DensitySummary {
            density_per_m2: 0.04,
            runs: 10,
            success_rate: 0.4,
            mean_velocity_mps: 8.0,
            mean_distance_before_crash_m: None,
            crash_causes: BTreeMap::new(),
            flight_out_of_view: None,
            feature_gap_l1: None,
            median_closest_pass_m: None,
        };
        assert_eq!(s.success_text(), "0.40 (0.17–0.69)");
        assert_eq!(s.successes(), 4);
        assert_eq!(wilson_interval_95(0, 0), (0.0, 1.0));
    }

    #[test]
    fn heldout_forests_are_disjoint_from_the_test_and_validation_forests() {
        let held = heldout_cases(40);
        assert_eq!(held.len(), 80);
        assert!(held.iter().all(|h| testset::TEST_DENSITIES_PER_M2.contains(&h.density_per_m2)));
        for other in paper_cases().iter().chain(&validation_cases(1000)) {
            assert!(held.iter().all(|h| h.seed != other.seed), "seed {} reused", other.seed);
        }
        assert!(EvalConfig { heldout_forests_per_density: EvalConfig::MAX_HELDOUT_FORESTS }.validate().is_ok());
        let bad = EvalConfig { heldout_forests_per_density: EvalConfig::MAX_HELDOUT_FORESTS + 1 }.validate();
        assert!(bad.unwrap_err().to_string().contains("eval.heldout_forests_per_density"));
    }

    #[test]
    fn the_difference_interval_is_newcombes_hybrid_score() {
        // Newcombe (1998), Statistics in Medicine 17:873, Table II, method 10, to the 4 decimals
        // printed there: examples (a), (b) and (e).
        for (a, b, lo, hi) in [
            ((56, 70), (48, 80), 0.0524, 0.3339),
            ((9, 10), (3, 10), 0.1705, 0.8090),
            ((0, 10), (0, 20), -0.1611, 0.2775),
        ] {
            let (l, h) = difference_interval_95(a, b);
            assert!((l - lo).abs() < 5e-5 && (h - hi).abs() < 5e-5, "{a:?} − {b:?}: ({l:.5}, {h:.5})");
            let (l2, h2) = difference_interval_95(b, a);
            assert!((l2 + h).abs() < 1e-12 && (h2 + l).abs() < 1e-12, "antisymmetric in a ↔ b");
        }
        let (l, h) = difference_interval_95((4, 10), (4, 10));
        assert!(l < 0.0 && h > 0.0 && (l + h).abs() < 1e-12, "equal rates: symmetric about 0");
    }

    #[test]
    fn paired_outcomes_count_per_forest_and_the_mcnemar_p_is_the_exact_binomial_tail() {
        let run = |seed, density_per_m2, success| RunResult { seed, density_per_m2, success, ..Default::default() };
        let a = [run(1, 0.04, true), run(2, 0.04, true), run(3, 0.04, false), run(1, 0.05, false)];
        // The same forests in another order.
        let b = [run(1, 0.05, true), run(3, 0.04, false), run(2, 0.04, false), run(1, 0.04, true)];
        let p = PairedOutcomes::of(&a, &b).unwrap();
        assert_eq!(p, PairedOutcomes { both: 1, only_a: 1, only_b: 1, neither: 1 });
        assert_eq!(p.plus(p).only_a, 2);
        assert_eq!(PairedOutcomes::of(&a, &b[..3]), None, "another forest count");
        let other = [run(9, 0.04, true), b[1].clone(), b[2].clone(), b[3].clone()];
        assert_eq!(PairedOutcomes::of(&a, &other), None, "another forest");
        let twice = [a[0].clone(), a[0].clone(), a[2].clone(), a[3].clone()];
        assert_eq!(PairedOutcomes::of(&twice, &b), None, "a forest twice");
        assert_eq!(PairedOutcomes::of(&twice, &twice), None, "a forest twice on both sides");
        // Exact binomial tails by hand: 2·(C(10,0) + C(10,1))/2¹⁰ = 22/1024; 2·C(5,0)/2⁵ = 2/32;
        // 2·(1 + 20 + 190)/2²⁰ for 2 of 20; an even split and no discordant pair give 1.
        let pairs = |only_a, only_b| PairedOutcomes { only_a, only_b, ..Default::default() };
        for (pa, pb, want) in
            [(1, 9, 22.0 / 1024.0), (9, 1, 22.0 / 1024.0), (0, 5, 2.0 / 32.0), (18, 2, 422.0 / 1_048_576.0)]
        {
            let got = pairs(pa, pb).mcnemar_exact_p();
            assert!(((got - want) / want).abs() < 1e-10, "{pa}/{pb}: {got} vs {want}");
        }
        assert_eq!(pairs(7, 7).mcnemar_exact_p(), 1.0);
        assert_eq!(pairs(0, 0).mcnemar_exact_p(), 1.0);
        // Where C(n, k) and 2⁻ⁿ over- and underflow on their own: 1000 of 2000 discordant pairs each
        // way is an even split; 900 against 1100 gives 8.457089535503927e-6 (Python: 2·Σ_{i≤900}
        // comb(2000, i) / 2²⁰⁰⁰ in exact fractions).
        assert_eq!(pairs(1000, 1000).mcnemar_exact_p(), 1.0);
        let lopsided = pairs(900, 1100).mcnemar_exact_p();
        assert!((lopsided / 8.457_089_535_503_927e-6 - 1.0).abs() < 1e-9, "{lopsided}");
    }

    #[test]
    fn straight_flight_succeeds_in_an_empty_forest_and_crashes_into_a_tree() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let free = fly_in(&model, Vec::new());
        assert!(free.success && free.end == "success", "{free:?}");
        let [x, y, _] = model.start_position();
        let blocked = fly_in(&model, vec![Tree { x_m: x + 15.0, y_m: y, radius_m: 0.5 }]);
        assert!(!blocked.success && blocked.end == "tree", "{blocked:?}");
        assert!((13.0..15.0).contains(&blocked.progress_m), "{blocked:?}");
    }

    #[test]
    fn the_closest_pass_is_the_gap_to_the_nearest_tree_surface_beside_a_straight_flight() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let [x, y, _] = model.start_position();
        let flown = |trees: Vec<Tree>| {
            let mut scenario = EvalCase { index: 0, density_per_m2: 0.04, seed: 1 }.scenario(&model);
            scenario.forest = Forest::from_trees(&model.cfg.world, trees);
            let forest = scenario.forest.clone();
            let mut env = Env::new(model.clone(), scenario);
            let samples = env.fly(straight().as_mut()).unwrap();
            (closest_pass_m(&forest, &samples), samples)
        };
        let (none, _) = flown(Vec::new());
        assert_eq!(none, None);
        // Trees 2 m and 3 m beside the path (surfaces 1.5 m and 2.6 m away), one 7.5 m away (past the
        // range); the straight flight's lateral drift, measured, is what separates the gap from 1.5 m.
        let (near, samples) = flown(vec![
            Tree { x_m: x + 15.0, y_m: y + 2.0, radius_m: 0.5 },
            Tree { x_m: x + 25.0, y_m: y - 3.0, radius_m: 0.4 },
            Tree { x_m: x + 20.0, y_m: y + 8.0, radius_m: 0.5 },
        ]);
        let drift_m = samples.iter().map(|s| (s.pos_world_m[1] - y).abs()).fold(0.0, f64::max);
        let near = near.unwrap();
        assert!(drift_m < 0.3 && (near - 1.5).abs() <= drift_m + 1e-9, "{near} m, drift {drift_m} m");
        let (far, _) = flown(vec![Tree { x_m: x + 20.0, y_m: y + 8.0, radius_m: 0.5 }]);
        assert_eq!(far, None);
        let (hit, _) = flown(vec![Tree { x_m: x + 15.0, y_m: y, radius_m: 0.5 }]);
        assert!(hit.unwrap() <= model.cfg.quad.collision_radius_m, "{hit:?}");
    }

    #[test]
    fn summary_takes_the_median_closest_pass_of_the_successes() {
        let run = |success: bool, pass: Option<f64>| RunResult {
            density_per_m2: 0.04,
            success,
            end: if success { "success" } else { "tree" }.into(),
            closest_pass_m: pass,
            ..Default::default()
        };
        let runs =
            [run(true, Some(2.0)), run(true, Some(0.5)), run(false, Some(0.1)), run(true, None), run(true, Some(1.0))];
        assert_eq!(summarise(&runs)[0].median_closest_pass_m, Some(1.0));
        assert_eq!(summarise(&runs[..2])[0].median_closest_pass_m, Some(1.25));
        assert_eq!(summarise(&runs[2..4])[0].median_closest_pass_m, None);
        let mut at_05 = run(true, Some(0.7));
        at_05.density_per_m2 = 0.05;
        let all = [&runs[..], &[at_05]].concat();
        let report =
            EvalReport { policy: "p".into(), command_speed_mps: 10.0, per_density: summarise(&all), runs: all };
        assert_eq!(report.median_closest_pass_m(), Some(0.85), "over both densities");
        assert_eq!(report.per_density[1].median_closest_pass_m, Some(0.7));
    }

    #[test]
    fn pass_differences_pair_the_forests_both_flew_through() {
        let run = |seed, success, pass: Option<f64>| RunResult {
            seed,
            density_per_m2: 0.04,
            success,
            closest_pass_m: pass,
            ..Default::default()
        };
        let a = [run(1, true, Some(0.9)), run(2, true, Some(0.5)), run(3, false, Some(0.2)), run(4, true, None)];
        // The same forests in another order: 1 and 2 both through, 3 only b, 4 without a pass on a.
        let b = [run(4, true, Some(0.6)), run(3, true, Some(0.7)), run(2, true, Some(0.75)), run(1, true, Some(0.4))];
        let d = paired_pass_differences_m(&a, &b).unwrap();
        assert_eq!(d.len(), 2);
        assert!((d[0] - 0.5).abs() < 1e-12 && (d[1] + 0.25).abs() < 1e-12, "{d:?}");
        assert_eq!(paired_pass_differences_m(&a, &b[1..]), None, "not the same forests");
    }

    #[test]
    fn parallel_flights_use_one_torch_thread_and_the_caller_keeps_its_own() {
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let before = tch::get_num_threads();
        let seen = std::sync::Mutex::new(Vec::new());
        let fly = |_: &EvalCase, scenario: Scenario| {
            seen.lock().unwrap().push(tch::get_num_threads());
            let env = Env::new(model.clone(), scenario);
            Ok((Vec::new(), env.state().stats).into())
        };
        let cases: Vec<_> = (0..8).map(|i| EvalCase { index: i, density_per_m2: 0.04, seed: i as u64 }).collect();
        evaluate_with(&model, "threads", &cases, &fly, None, &|| ()).unwrap();
        assert_eq!(seen.into_inner().unwrap(), vec![1; 8]);
        assert_eq!(tch::get_num_threads(), before);
    }

    #[test]
    fn summary_counts_crash_causes_per_density() {
        let run = |d, end: &str, success, progress_m| RunResult {
            index: 0,
            density_per_m2: d,
            seed: 0,
            success,
            end: end.into(),
            progress_m,
            mean_speed_mps: 2.0,
            steps: 10,
            fast_steps: 8,
            out_of_view_steps: if d == 0.05 { 2 } else { 0 },
            feature_gap_l1: (d == 0.05).then_some(progress_m / 100.0),
            closest_pass_m: None,
        };
        let runs = [run(0.05, "tree", false, 10.0), run(0.04, "success", true, 41.0), run(0.05, "ground", false, 20.0)];
        let s = summarise(&runs);
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].density_per_m2, s[0].success_rate, s[0].mean_distance_before_crash_m), (0.04, 1.0, None));
        assert_eq!(s[1].success_rate, 0.0);
        assert_eq!(s[1].mean_distance_before_crash_m, Some(15.0));
        assert_eq!(s[1].crash_causes, BTreeMap::from([("ground".into(), 1), ("tree".into(), 1)]));
        assert_eq!((s[0].flight_out_of_view, s[1].flight_out_of_view), (Some(0.0), Some(0.25)));
        assert_eq!(s[0].feature_gap_l1, None, "no run has a gap");
        assert!((s[1].feature_gap_l1.unwrap() - 0.15).abs() < 1e-12, "mean of 0.10 and 0.20");
        let report = EvalReport { policy: "p".into(), command_speed_mps: 10.0, per_density: s, runs: runs.to_vec() };
        assert!(report.markdown().contains("mean |h_S − F̂_S(o)|: 0.1500 at δ = 0.05."), "{}", report.markdown());
    }

    /// A sample flying at `speed_mps` along world +x with the heading `yaw_deg` counter-clockwise.
    fn flying(speed_mps: f64, yaw_deg: f64) -> Sample {
        let half = 0.5 * yaw_deg.to_radians();
        Sample {
            t_s: 0.0,
            pos_world_m: [0.0; 3],
            vel_world_mps: [speed_mps, 0.0, 0.0],
            att_wxyz: [half.cos(), 0.0, 0.0, half.sin()],
            omega_body_rad_s: [0.0; 3],
            action: [0.0; 4],
            reward: 0.0,
        }
    }

    #[test]
    fn flight_out_of_view_compares_the_direction_of_flight_with_the_cameras_half_field_of_view() {
        let samples = [flying(8.0, 0.0), flying(8.0, -40.0), flying(8.0, 50.0), flying(8.0, -62.0), flying(2.0, 90.0)];
        assert_eq!(flight_out_of_view(&samples, 90.0), (4, 2));
        assert_eq!(flight_out_of_view(&samples, 130.0), (4, 0));
        assert_eq!(flight_out_of_view(&samples, 60.0), (4, 3));
        // Straight along the command with the heading on it: always in view.
        let model = EnvModel::new(SimConfig::default()).unwrap();
        let free = fly_in(&model, Vec::new());
        assert!(free.fast_steps > 100 && free.out_of_view_steps == 0, "{free:?}");
    }
}
