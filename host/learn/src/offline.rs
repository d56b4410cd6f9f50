//! Offline training (`evpilot offline`, the paper's "Offline Training"): every iteration first takes a
//! batch of real-world windows (event stacks + three-band distance maps) and updates F_S and D on the
//! distance task, then a batch of simulated windows that updates F_S, A and D_o (behaviour cloning of
//! the teacher action, gravity-aligned distance map) and F̂_S (L1 to the detached h_S, MSE of its
//! action through A to the detached event-student action). `use_real = false` (`--no-real`) drops
//! the real batch: the paper's "BC w/o M3ED" ablation.
//!
//! Windows are `burn_in_steps + bptt_steps` consecutive ticks: the burn-in steps run without gradient
//! to warm the ConvGRU state, the loss and truncated BPTT cover the last `bptt_steps`, which lie in
//! one episode (any of its rows, the first ones included). Burn-in ticks before the episode's first
//! row are padding, and the state is zeroed at that row, as a flight starts. Each
//! iteration draws from a generator seeded by `(seed, iteration)`, so a resumed run continues
//! exactly. The last `holdout_fraction` of the shards (whole shards, never trained on) give the
//! held-out metrics of the paper's Table 4: action MSE event–teacher and approximate–teacher, and
//! feature L1 event–approximate, measured by walking every held-out episode from its start.
//!
//! Files in the output directory: `last.safetensors` (resume point: weights, both Adam states,
//! counters), `student.safetensors` (the final student), `features.safetensors` (h_S of every
//! dataset row from the frozen final encoder, for the online stage), `log.csv`, `curve.svg`/`.png`,
//! `holdout.json`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::Module;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint::Checkpoint;
use crate::dataset::Dataset;
use crate::error::LearnError;
use crate::sequences::{EventSequences, gather, gather_rows, keep_mask};
use crate::sgdr::Schedule;
use crate::student::StudentConfig;
use crate::student_model::{MapScales, Student, StudentShapes};

/// Weights of the offline losses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossWeights {
    /// Behaviour cloning, MSE of A(F_S) to the teacher action.
    pub bc: f64,
    /// D_o, MSE to the scaled gravity-aligned map.
    pub aux_sim: f64,
    /// D, MSE to the scaled three-band map (real batches).
    pub aux_real: f64,
    /// F̂_S, L1 to the detached h_S.
    pub feature: f64,
    /// F̂_S, MSE of A(F̂_S) to the detached event-student action.
    pub approx_action: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self { bc: 1.0, aux_sim: 0.1, aux_real: 0.1, feature: 1.0, approx_action: 1.0 }
    }
}

/// The `[offline]` section of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OfflineConfig {
    /// Training iterations (each one real and one simulated update).
    pub iterations: usize,
    /// Windows per batch.
    pub batch_sequences: usize,
    /// Steps per window with loss and gradient (the BPTT truncation length).
    pub bptt_steps: usize,
    /// Steps per window that only warm the recurrent state.
    pub burn_in_steps: usize,
    /// Learning rate per iteration (the paper: cosine annealing with warm restarts).
    pub lr: Schedule,
    /// Global gradient-norm clip of each update.
    pub max_grad_norm: f64,
    /// Loss weights.
    pub weights: LossWeights,
    /// Share of the shards held out for the Table 4 metrics (at least one shard).
    pub holdout_fraction: f64,
    /// Held-out metrics every this many iterations (and after the last).
    pub eval_every: usize,
    /// Resume checkpoint every this many iterations (and after the last).
    pub checkpoint_every: usize,
    /// Batch lanes when walking whole episodes (held-out metrics, feature precomputation).
    pub eval_lanes: usize,
    /// Alternate with real-world batches (false: "BC w/o M3ED").
    pub use_real: bool,
}

impl Default for OfflineConfig {
    fn default() -> Self {
        Self {
            iterations: 20_000,
            batch_sequences: 32,
            bptt_steps: 10,
            burn_in_steps: 5,
            lr: Schedule::Sgdr { lr_max: 3e-4, lr_min: 1e-6, first_cycle: 2000, cycle_mult: 2 },
            max_grad_norm: 1.0,
            weights: LossWeights::default(),
            holdout_fraction: 0.1,
            eval_every: 1000,
            checkpoint_every: 200,
            eval_lanes: 64,
            use_real: true,
        }
    }
}

impl OfflineConfig {
    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), LearnError> {
        let bad = |field, value: String, allowed| Err(LearnError::Hyper { field, value, allowed });
        for (field, v) in [
            ("offline.iterations", self.iterations),
            ("offline.batch_sequences", self.batch_sequences),
            ("offline.bptt_steps", self.bptt_steps),
            ("offline.eval_every", self.eval_every),
            ("offline.checkpoint_every", self.checkpoint_every),
            ("offline.eval_lanes", self.eval_lanes),
        ] {
            if v == 0 {
                return bad(field, v.to_string(), "≥ 1");
            }
        }
        if !(self.holdout_fraction > 0.0 && self.holdout_fraction < 1.0) {
            return bad("offline.holdout_fraction", self.holdout_fraction.to_string(), "(0, 1)");
        }
        if !(self.max_grad_norm.is_finite() && self.max_grad_norm > 0.0) {
            return bad("offline.max_grad_norm", self.max_grad_norm.to_string(), "> 0");
        }
        let w = &self.weights;
        if [w.bc, w.aux_sim, w.aux_real, w.feature, w.approx_action].iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
            return bad("offline.weights", format!("{w:?}"), "finite and ≥ 0");
        }
        Ok(())
    }
}

/// Paths of an offline output directory.
#[derive(Clone, Debug)]
pub struct OfflineFiles {
    /// Resume checkpoint.
    pub last: PathBuf,
    /// The final student.
    pub student: PathBuf,
    /// Precomputed h_S of every dataset row.
    pub features: PathBuf,
    /// Training log.
    pub log: PathBuf,
    /// Loss-curve plot.
    pub curve: PathBuf,
    /// Final held-out metrics.
    pub holdout: PathBuf,
}

impl OfflineFiles {
    /// The files inside `dir`.
    pub fn in_dir(dir: &Path) -> Self {
        Self {
            last: dir.join("last.safetensors"),
            student: dir.join("student.safetensors"),
            features: dir.join("features.safetensors"),
            log: dir.join("log.csv"),
            curve: dir.join("curve.svg"),
            holdout: dir.join("holdout.json"),
        }
    }
}

/// Mean losses of one iteration's updates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct IterationLosses {
    /// Behaviour cloning MSE.
    pub bc: f64,
    /// D_o MSE (scaled).
    pub aux_sim: f64,
    /// F̂_S feature L1.
    pub feature: f64,
    /// F̂_S action MSE to the event student.
    pub approx_action: f64,
    /// D MSE on the real batch (scaled; `None` without real data).
    pub aux_real: Option<f64>,
    /// Gradient norm of the simulated update before clipping.
    pub grad_norm_sim: f64,
}

/// The paper's Table 4 columns (and the auxiliary errors) on held-out data.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HoldoutMetrics {
    /// Rows evaluated.
    pub rows: usize,
    /// Action MSE, event student vs teacher.
    pub event_action_mse: f64,
    /// Action MSE, approximate student vs teacher.
    pub approx_action_mse: f64,
    /// Mean absolute feature difference, event vs approximate student.
    pub feature_l1: f64,
    /// D_o MSE (scaled).
    pub aux_sim_mse: f64,
    /// D MSE on the simulated three-band maps (scaled).
    pub aux_band_mse: f64,
}

/// One row of `log.csv`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OfflineRow {
    /// Iteration index (0-based).
    pub iteration: usize,
    /// Learning rate used.
    pub lr: f64,
    /// Training losses.
    pub losses: IterationLosses,
    /// Wall time since training started (over resumes), s.
    pub wall_s: f64,
    /// Held-out metrics, when evaluated.
    pub holdout: Option<HoldoutMetrics>,
}

/// Header of the offline `log.csv`.
pub const CSV_HEADER: &str = "iteration,lr,bc,aux_sim,feature_l1,approx_action,aux_real,grad_norm_sim,wall_s,\
holdout_event_action_mse,holdout_approx_action_mse,holdout_feature_l1,holdout_aux_sim_mse";

impl OfflineRow {
    fn csv(&self) -> String {
        let l = &self.losses;
        let real = l.aux_real.map_or(String::new(), |v| format!("{v:.6}"));
        let hold = self.holdout.map_or(",,,".to_owned(), |h| {
            format!("{:.6},{:.6},{:.6},{:.6}", h.event_action_mse, h.approx_action_mse, h.feature_l1, h.aux_sim_mse)
        });
        format!(
            "{},{:e},{:.6},{:.6},{:.6},{:.6},{real},{:.4},{:.1},{hold}",
            self.iteration, self.lr, l.bc, l.aux_sim, l.feature, l.approx_action, l.grad_norm_sim, self.wall_s
        )
    }
}

/// What [`train`] produced.
#[derive(Debug)]
pub struct OfflineOutcome {
    /// The final student.
    pub student: Student,
    /// Its held-out metrics.
    pub holdout: HoldoutMetrics,
    /// Wall time of the training loop (over resumes), s.
    pub train_wall_s: f64,
    /// Wall time of the feature precomputation, s.
    pub features_wall_s: f64,
}

/// Indices of the (training, held-out) shards of a manifest with `n` shards.
pub fn split(n: usize, holdout_fraction: f64) -> (Vec<usize>, Vec<usize>) {
    let hold = ((n as f64 * holdout_fraction).round() as usize).clamp(1, n.saturating_sub(1).max(1));
    let first_hold = n.saturating_sub(hold);
    ((0..first_hold).collect(), (first_hold..n).collect())
}

/// The two optimisers: the simulated update's (F_S, A, F̂_S, D_o) and the real update's (F_S, D).
struct Optimisers {
    sim: Adam,
    real: Adam,
}

impl Optimisers {
    fn new(student: &Student) -> Self {
        let vars = student.nets.vs.variables();
        let pick = |prefixes: &[&str]| {
            let mut v: Vec<(String, Tensor)> = vars
                .iter()
                .filter(|(n, t)| t.requires_grad() && prefixes.iter().any(|p| n.starts_with(p)))
                .map(|(n, t)| (n.clone(), t.shallow_clone()))
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        Self {
            sim: Adam::new(pick(&["encoder.", "decoder.", "approx.", "aux_sim."]), 1e-8),
            real: Adam::new(pick(&["encoder.", "aux_band."]), 1e-8),
        }
    }

    fn put(&self, c: &mut Checkpoint) {
        for (prefix, opt) in [("sim", &self.sim), ("real", &self.real)] {
            for (name, t) in opt.state() {
                let shape = t.size().iter().map(|&s| s as usize).collect();
                c.put_f32(format!("{prefix}.{name}"), shape, crate::mlp::tensor_to_vec(&t));
            }
            c.metadata.insert(format!("{prefix}_adam_steps"), opt.steps.to_string());
        }
    }

    fn restore(&mut self, c: &Checkpoint, path: &Path) -> Result<(), LearnError> {
        for (prefix, opt) in [("sim", &mut self.sim), ("real", &mut self.real)] {
            let steps = c.meta_parse::<i64>(path, &format!("{prefix}_adam_steps"))?;
            opt.restore(steps, |name| c.f32s(&format!("{prefix}.{name}")))?;
        }
        Ok(())
    }
}

/// Mean squared error.
fn mse(a: &Tensor, b: &Tensor) -> Tensor {
    (a - b).square().mean(Kind::Float)
}

/// The data of one training run.
struct TrainData {
    sim: EventSequences,
    hold: EventSequences,
    real: Option<EventSequences>,
}

/// Zeroes the state of the lanes whose row at this tick starts an episode or is padding.
fn reset_at_starts(
    seqs: &EventSequences,
    state: &mut crate::student::EncoderState,
    rows: &[Option<usize>],
    dev: Device,
) {
    if rows.iter().any(|r| r.is_none_or(|r| seqs.starts_episode(r))) {
        state.reset_lanes(&keep_mask(seqs, rows, dev));
    }
}

/// Warms a fresh encoder state over the burn-in ticks of the windows `ticks`, without gradient.
fn burn_in(
    student: &Student,
    seqs: &EventSequences,
    ticks: &[Vec<Option<usize>>],
    burn_in: usize,
) -> crate::student::EncoderState {
    let dev = student.nets.vs.device();
    let mut state = student.nets.encoder.initial_state();
    tch::no_grad(|| {
        for rows in &ticks[..burn_in] {
            reset_at_starts(seqs, &mut state, rows, dev);
            let x = seqs.event_batch(rows, student.cfg.event_clip, dev);
            let _ = student.nets.encoder.forward_t(&x, &mut state, true);
        }
    });
    state
}

/// One real-world update (F_S + D); returns the mean scaled MSE.
fn real_update(
    student: &Student,
    opt: &mut Adam,
    real: &EventSequences,
    cfg: &OfflineConfig,
    rng: &mut ChaCha8Rng,
    lr: f64,
) -> Result<f64, LearnError> {
    let ticks = real.windows(cfg.burn_in_steps, cfg.bptt_steps, cfg.batch_sequences, rng)?;
    let dev = student.nets.vs.device();
    let mut state = burn_in(student, real, &ticks, cfg.burn_in_steps);
    let mut loss = Tensor::zeros([], (Kind::Float, dev));
    for rows in &ticks[cfg.burn_in_steps..] {
        reset_at_starts(real, &mut state, rows, dev);
        let x = real.event_batch(rows, student.cfg.event_clip, dev);
        let h = student.nets.encoder.forward_t(&x, &mut state, true);
        let target = gather(&real.band_map, real.band_len, rows, dev) / student.scales.band_m;
        loss += mse(&student.nets.aux_band.forward(&h), &target);
    }
    let loss = loss / cfg.bptt_steps as f64;
    opt.zero_grad();
    (&loss * cfg.weights.aux_real).backward();
    opt.clip_grad_norm(cfg.max_grad_norm)?;
    opt.step(lr);
    Ok(loss.double_value(&[]))
}

/// One simulated update (F_S + A + D_o + F̂_S) on `cfg.batch_sequences` windows of `sim`; returns (bc,
/// aux_sim, feature, approx_action, grad norm). Terms with weight 0 are not computed (reported as 0),
/// so rows without distance maps can train behaviour cloning alone.
pub(crate) fn sim_update(
    student: &Student,
    opt: &mut Adam,
    sim: &EventSequences,
    cfg: &OfflineConfig,
    rng: &mut ChaCha8Rng,
    lr: f64,
) -> Result<[f64; 5], LearnError> {
    let labels = sim.sim.as_ref().ok_or_else(|| LearnError::Data {
        path: "<training set>".into(),
        why: "simulated rows without teacher labels".into(),
    })?;
    let ticks = sim.windows(cfg.burn_in_steps, cfg.bptt_steps, cfg.batch_sequences, rng)?;
    let dev = student.nets.vs.device();
    let nets = &student.nets;
    let w = &cfg.weights;
    let (with_aux, with_approx) = (w.aux_sim > 0.0, w.feature > 0.0 || w.approx_action > 0.0);
    let mut state = burn_in(student, sim, &ticks, cfg.burn_in_steps);
    let zero = || Tensor::zeros([], (Kind::Float, dev));
    let (mut bc, mut aux, mut feat, mut act) = (zero(), zero(), zero(), zero());
    for rows in &ticks[cfg.burn_in_steps..] {
        reset_at_starts(sim, &mut state, rows, dev);
        let x = sim.event_batch(rows, student.cfg.event_clip, dev);
        let obs = student.obs_tensor(gather_rows(&labels.obs, labels.obs_dim, rows));
        let teacher = gather(&labels.action, 4, rows, dev);
        let h = nets.encoder.forward_t(&x, &mut state, true);
        let a = nets.decoder.forward(&h, &obs);
        bc += mse(&a, &teacher);
        if with_aux {
            let dmap = gather(&labels.distance_map, labels.distance_bins, rows, dev) / student.scales.distance_m;
            aux += mse(&nets.aux_sim.forward(&h), &dmap);
        }
        if with_approx {
            let h_approx = nets.approx.forward(&obs);
            feat += (&h_approx - h.detach()).abs().mean(Kind::Float);
            act += mse(&nets.decoder.forward(&h_approx, &obs), &a.detach());
        }
    }
    let n = cfg.bptt_steps as f64;
    let (bc, aux, feat, act) = (bc / n, aux / n, feat / n, act / n);
    let total = &bc * w.bc + &aux * w.aux_sim + &feat * w.feature + &act * w.approx_action;
    opt.zero_grad();
    total.backward();
    let norm = opt.clip_grad_norm(cfg.max_grad_norm)?;
    opt.step(lr);
    Ok([bc.double_value(&[]), aux.double_value(&[]), feat.double_value(&[]), act.double_value(&[]), norm])
}

/// What [`walk`] calls at every tick with the lanes' rows and their h_S.
pub type Visit<'a> = dyn FnMut(&[Option<usize>], &Tensor) -> Result<(), LearnError> + 'a;

/// Walks every episode of `seqs` from its start in `lanes` batch lanes (eval mode, no gradient),
/// calling `visit(rows, h_S)` at every tick.
pub fn walk(student: &Student, seqs: &EventSequences, lanes: usize, visit: &mut Visit<'_>) -> Result<(), LearnError> {
    let dev = student.nets.vs.device();
    let mut state = student.nets.encoder.initial_state();
    tch::no_grad(|| {
        for rows in seqs.lanes(lanes) {
            reset_at_starts(seqs, &mut state, &rows, dev);
            let x = seqs.event_batch(&rows, student.cfg.event_clip, dev);
            let h = student.nets.encoder.forward_t(&x, &mut state, false);
            visit(&rows, &h)?;
        }
        Ok(())
    })
}

/// The held-out metrics of `student` on `hold` (which must carry simulation labels).
pub fn holdout_metrics(student: &Student, hold: &EventSequences, lanes: usize) -> Result<HoldoutMetrics, LearnError> {
    let labels = hold.sim.as_ref().ok_or_else(|| LearnError::Data {
        path: "<held-out set>".into(),
        why: "held-out rows without teacher labels".into(),
    })?;
    let dev = student.nets.vs.device();
    let nets = &student.nets;
    let mut sums = [0.0f64; 5];
    let mut n_rows = 0usize;
    walk(student, hold, lanes, &mut |rows, h| {
        let valid: Vec<f32> = rows.iter().map(|r| f32::from(u8::from(r.is_some()))).collect();
        let valid = Tensor::from_slice(&valid).to_device(dev).view([-1, 1]);
        n_rows += rows.iter().flatten().count();
        let obs = student.obs_tensor(gather_rows(&labels.obs, labels.obs_dim, rows));
        let teacher = gather(&labels.action, 4, rows, dev);
        let dmap = gather(&labels.distance_map, labels.distance_bins, rows, dev) / student.scales.distance_m;
        let band = gather(&hold.band_map, hold.band_len, rows, dev) / student.scales.band_m;
        let h_approx = nets.approx.forward(&obs);
        let row_mean = |e: Tensor| (e * &valid).mean_dim(1, false, Kind::Double).sum(Kind::Double).double_value(&[]);
        sums[0] += row_mean((nets.decoder.forward(h, &obs) - &teacher).square());
        sums[1] += row_mean((nets.decoder.forward(&h_approx, &obs) - &teacher).square());
        sums[2] += row_mean((&h_approx - h).abs());
        sums[3] += row_mean((nets.aux_sim.forward(h) - dmap).square());
        sums[4] += row_mean((nets.aux_band.forward(h) - band).square());
        Ok(())
    })?;
    let n = n_rows.max(1) as f64;
    Ok(HoldoutMetrics {
        rows: n_rows,
        event_action_mse: sums[0] / n,
        approx_action_mse: sums[1] / n,
        feature_l1: sums[2] / n,
        aux_sim_mse: sums[3] / n,
        aux_band_mse: sums[4] / n,
    })
}

/// h_S of every row of `seqs`, `rows × feature_dim`, from walking its episodes.
pub fn precompute_features(student: &Student, seqs: &EventSequences, lanes: usize) -> Result<Vec<f32>, LearnError> {
    let d = student.cfg.feature_dim;
    let mut out = vec![0.0f32; seqs.rows() * d];
    walk(student, seqs, lanes, &mut |rows, h| {
        let h = crate::mlp::tensor_to_vec(h);
        for (k, row) in rows.iter().enumerate() {
            if let Some(r) = *row {
                out[r * d..(r + 1) * d].copy_from_slice(&h[k * d..(k + 1) * d]);
            }
        }
        Ok(())
    })?;
    Ok(out)
}

fn load_data(ds: &Dataset, real: Option<EventSequences>, cfg: &OfflineConfig) -> Result<TrainData, LearnError> {
    let (train_idx, hold_idx) = split(ds.manifest.shards.len(), cfg.holdout_fraction);
    if train_idx.is_empty() {
        return Err(LearnError::Data {
            path: ds.dir.clone(),
            why: "needs at least two shards (one to train on, one held out)".into(),
        });
    }
    let sim = EventSequences::from_dataset(ds, &train_idx, true)?;
    let hold = EventSequences::from_dataset(ds, &hold_idx, true)?;
    if let Some(r) = &real
        && r.hwc != sim.hwc
    {
        return Err(LearnError::Data {
            path: "<real-world set>".into(),
            why: format!("event stacks are {:?} (H, W, C), the simulated ones {:?}", r.hwc, sim.hwc),
        });
    }
    Ok(TrainData { sim, hold, real })
}

fn max_or_one(v: &[f32]) -> f64 {
    let m = v.iter().copied().filter(|x| x.is_finite()).fold(0.0f32, f32::max);
    if m > 0.0 { f64::from(m) } else { 1.0 }
}

/// Trains the students on dataset `ds` (and, when `cfg.use_real`, the real-world set `real`), writing
/// into `dir`; with `resume`, continues from `last.safetensors`. Calls `on_iteration` after every
/// iteration.
#[allow(clippy::too_many_arguments)]
pub fn train(
    ds: &Dataset,
    real: Option<EventSequences>,
    student_cfg: &StudentConfig,
    cfg: &OfflineConfig,
    seed: u64,
    dir: &Path,
    resume: bool,
    on_iteration: &mut dyn FnMut(&OfflineRow),
) -> Result<OfflineOutcome, LearnError> {
    cfg.validate()?;
    student_cfg.validate()?;
    if cfg.use_real && real.is_none() {
        return Err(LearnError::Hyper {
            field: "offline.use_real",
            value: "true".into(),
            allowed: "false unless a real-world set is given",
        });
    }
    std::fs::create_dir_all(dir).map_err(|source| LearnError::Io { path: dir.to_path_buf(), source })?;
    let files = OfflineFiles::in_dir(dir);
    let data = load_data(ds, real.filter(|_| cfg.use_real), cfg)?;
    let labels = data.sim.sim.as_ref().expect("loaded with labels");
    let dev = Device::Cpu;
    let resuming = resume && files.last.exists();
    let (student, mut opts, start, wall_offset_s) = if resuming {
        let c = Checkpoint::load(&files.last)?;
        let student = Student::from_checkpoint(&c, &files.last, dev)?;
        let mut opts = Optimisers::new(&student);
        opts.restore(&c, &files.last)?;
        let it = c.meta_parse::<usize>(&files.last, "iteration")?;
        let wall = c.meta_parse::<f64>(&files.last, "wall_s")?;
        crate::curve::truncate(&files.log, it)?;
        tracing::info!(iteration = it, "resuming from {}", files.last.display());
        (student, opts, it, wall)
    } else {
        let _ = std::fs::remove_file(&files.log);
        let shapes = StudentShapes {
            events_hwc: data.sim.hwc,
            obs_dim: labels.obs_dim,
            band_len: data.sim.band_len,
            distance_bins: labels.distance_bins,
        };
        let band_rows = data.real.as_ref().map_or(&data.sim.band_map, |r| &r.band_map);
        let scales = MapScales { band_m: max_or_one(band_rows), distance_m: max_or_one(&labels.distance_map) };
        let norm = Student::fit_obs_norm(&labels.obs, labels.obs_dim);
        let student = Student::new(student_cfg, shapes, norm, scales, seed, dev)?;
        let opts = Optimisers::new(&student);
        (student, opts, 0, 0.0)
    };
    if student.cfg != *student_cfg {
        return Err(LearnError::Checkpoint {
            path: files.last.clone(),
            why: "the [student] config changed since this checkpoint; train again without --resume".into(),
        });
    }
    if let Some(r) = &data.real
        && r.band_len != student.shapes.band_len
    {
        return Err(LearnError::Data {
            path: "<real-world set>".into(),
            why: format!("three-band maps of {} values, D predicts {}", r.band_len, student.shapes.band_len),
        });
    }
    let t0 = Instant::now();
    let wall = |t0: &Instant| wall_offset_s + t0.elapsed().as_secs_f64();
    let save = |student: &Student, opts: &Optimisers, iteration: usize, wall_s: f64| -> Result<(), LearnError> {
        let mut c = student.checkpoint();
        opts.put(&mut c);
        c.metadata.insert("iteration".into(), iteration.to_string());
        c.metadata.insert("wall_s".into(), wall_s.to_string());
        c.save(&files.last)
    };
    let mut log = crate::curve::open_log(&files.log, CSV_HEADER)?;
    for it in start..cfg.iterations {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(it as u64);
        let lr = cfg.lr.lr(it);
        let aux_real = match &data.real {
            Some(real) => Some(real_update(&student, &mut opts.real, real, cfg, &mut rng, lr)?),
            None => None,
        };
        let [bc, aux_sim, feature, approx_action, grad_norm_sim] =
            sim_update(&student, &mut opts.sim, &data.sim, cfg, &mut rng, lr)?;
        let losses = IterationLosses { bc, aux_sim, feature, approx_action, aux_real, grad_norm_sim };
        if ![bc, aux_sim, feature, approx_action, aux_real.unwrap_or(0.0)].iter().all(|v| v.is_finite()) {
            return Err(LearnError::Diverged { update: it, what: "an offline loss" });
        }
        let done = it + 1;
        let last = done == cfg.iterations;
        let holdout = (done % cfg.eval_every == 0 || last)
            .then(|| holdout_metrics(&student, &data.hold, cfg.eval_lanes))
            .transpose()?;
        let row = OfflineRow { iteration: it, lr, losses, wall_s: wall(&t0), holdout };
        crate::curve::log_line(&mut log, &files.log, &row.csv())?;
        on_iteration(&row);
        if done % cfg.checkpoint_every == 0 || last {
            save(&student, &opts, done, row.wall_s)?;
        }
    }
    let train_wall_s = wall(&t0);
    student.checkpoint().save(&files.student)?;
    let holdout = holdout_metrics(&student, &data.hold, cfg.eval_lanes)?;
    let json = serde_json::to_string_pretty(&holdout)
        .map_err(|e| LearnError::Data { path: files.holdout.clone(), why: e.to_string() })?;
    crate::checkpoint::write_atomic(&files.holdout, json.as_bytes())?;
    crate::curve::plot_columns(
        &files.log,
        &files.curve,
        "offline training",
        &[
            ("training loss", &["bc", "aux_sim", "feature_l1", "approx_action", "aux_real"]),
            ("held-out", &["holdout_event_action_mse", "holdout_approx_action_mse", "holdout_feature_l1"]),
        ],
    )?;
    let t1 = Instant::now();
    write_features(&student, ds, &data, cfg, &files.features)?;
    Ok(OfflineOutcome { student, holdout, train_wall_s, features_wall_s: t1.elapsed().as_secs_f64() })
}

/// Writes h_S of every dataset row, in manifest order, to `path` (tensor `h_S`, `rows × feature_dim`;
/// metadata `dataset_config_hash`, `rows`).
fn write_features(
    student: &Student,
    ds: &Dataset,
    data: &TrainData,
    cfg: &OfflineConfig,
    path: &Path,
) -> Result<(), LearnError> {
    // Training shards come first in manifest order, then the held-out ones (see `split`).
    let mut h = precompute_features(student, &data.sim, cfg.eval_lanes)?;
    h.extend(precompute_features(student, &data.hold, cfg.eval_lanes)?);
    let rows = data.sim.rows() + data.hold.rows();
    let mut c = Checkpoint::default();
    c.put_f32("h_S", vec![rows, student.cfg.feature_dim], h);
    c.metadata.insert("dataset_config_hash".into(), ds.manifest.config_hash.clone());
    c.metadata.insert("rows".into(), rows.to_string());
    c.save(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::tests::{tiny, tmp};
    use crate::dataset::{DatasetConfig, generate};

    fn tiny_student() -> StudentConfig {
        StudentConfig {
            width_mult: 0.25,
            depth_mult: 0.34,
            stages: 3,
            conv_gru_after: vec![2, 3],
            feature_dim: 16,
            projection_hidden: 32,
            approx_hidden: vec![32, 32],
            vector_width: 8,
            fusion_width: 32,
            head_hidden: 16,
            aux_hidden: vec![32, 32, 32],
            ..StudentConfig::default()
        }
    }

    fn tiny_offline(iterations: usize) -> OfflineConfig {
        OfflineConfig {
            iterations,
            batch_sequences: 4,
            bptt_steps: 4,
            burn_in_steps: 2,
            lr: Schedule::Constant { lr: 2e-3 },
            holdout_fraction: 0.25,
            eval_every: 1000,
            checkpoint_every: 2,
            eval_lanes: 3,
            ..OfflineConfig::default()
        }
    }

    /// A 2 env × 40 step dataset in 4 shards.
    fn dataset(name: &str) -> Dataset {
        let (model, teacher, _) = tiny();
        let dir = tmp(name);
        let cfg = DatasetConfig {
            n_envs: 2,
            steps_per_env: 40,
            shard_steps: 20,
            action_noise_std: 0.05,
            action_noise_tau_s: 0.0,
        };
        generate(&model, &teacher, &cfg, Default::default(), 3, "h", &dir, &|_| ()).unwrap();
        Dataset::open(&dir).unwrap()
    }

    fn real_of(ds: &Dataset) -> EventSequences {
        EventSequences::from_dataset(ds, &(0..ds.manifest.shards.len()).collect::<Vec<_>>(), false).unwrap()
    }

    fn mean(rows: &[OfflineRow], f: impl Fn(&OfflineRow) -> f64) -> f64 {
        rows.iter().map(f).sum::<f64>() / rows.len() as f64
    }

    #[test]
    fn a_tiny_run_lowers_every_loss_and_the_held_out_errors() {
        let ds = dataset("offline-lowers");
        let out = ds.dir.join("offline");
        let mut rows = Vec::new();
        let cfg = tiny_offline(80);
        let before = {
            let d = load_data(&ds, None, &cfg).unwrap();
            let l = d.sim.sim.as_ref().unwrap();
            let shapes = StudentShapes {
                events_hwc: d.sim.hwc,
                obs_dim: l.obs_dim,
                band_len: d.sim.band_len,
                distance_bins: l.distance_bins,
            };
            let scales = MapScales { band_m: max_or_one(&d.sim.band_map), distance_m: max_or_one(&l.distance_map) };
            let s =
                Student::new(&tiny_student(), shapes, Student::fit_obs_norm(&l.obs, l.obs_dim), scales, 1, Device::Cpu)
                    .unwrap();
            holdout_metrics(&s, &d.hold, 3).unwrap()
        };
        let r = train(&ds, Some(real_of(&ds)), &tiny_student(), &cfg, 1, &out, false, &mut |r| rows.push(*r)).unwrap();
        assert_eq!(rows.len(), 80);
        let (first, last) = (&rows[..10], &rows[70..]);
        type Loss = fn(&OfflineRow) -> f64;
        let losses: [(&str, Loss); 5] = [
            ("bc", |r| r.losses.bc),
            ("aux_sim", |r| r.losses.aux_sim),
            ("feature", |r| r.losses.feature),
            ("approx_action", |r| r.losses.approx_action),
            ("aux_real", |r| r.losses.aux_real.unwrap()),
        ];
        for (name, f) in losses {
            let (a, b) = (mean(first, f), mean(last, f));
            assert!(b < a, "{name}: first 10 iterations {a:.5}, last 10 {b:.5}");
        }
        let h = r.holdout;
        assert_eq!(h.rows, 20, "one held-out shard of 20 rows");
        assert!(h.event_action_mse < before.event_action_mse, "{h:?} vs untrained {before:?}");
        assert!(h.approx_action_mse < before.approx_action_mse, "{h:?} vs untrained {before:?}");
        for f in
            ["student.safetensors", "last.safetensors", "features.safetensors", "log.csv", "curve.svg", "curve.png"]
        {
            assert!(out.join(f).exists(), "{f}");
        }
        std::fs::remove_dir_all(&ds.dir).unwrap();
    }

    #[test]
    fn resuming_continues_exactly_and_precomputed_features_match_a_step_by_step_pass() {
        let ds = dataset("offline-resume");
        let (straight, resumed) = (ds.dir.join("straight"), ds.dir.join("resumed"));
        let cfg = |n| OfflineConfig { use_real: false, ..tiny_offline(n) };
        let run =
            |n, dir: &Path, resume| train(&ds, None, &tiny_student(), &cfg(n), 7, dir, resume, &mut |_| ()).unwrap();
        run(4, &straight, false);
        run(2, &resumed, false);
        run(4, &resumed, true);
        let tensors = |dir: &Path| Checkpoint::load(&dir.join("student.safetensors")).unwrap().tensors;
        assert_eq!(tensors(&straight), tensors(&resumed), "2 iterations + resume to 4 = 4 straight");
        let log = std::fs::read_to_string(resumed.join("log.csv")).unwrap();
        assert_eq!(log.lines().count(), 5, "header + 4 iterations, none repeated: {log}");

        // The precomputed h_S of the held-out shard (rows after the training shards) equal a pass
        // with batch 1 from a fresh state at every episode start.
        let student = Student::load(&straight.join("student.safetensors"), Device::Cpu).unwrap();
        let features = Checkpoint::load(&straight.join("features.safetensors")).unwrap();
        let h_all = features.f32s("h_S").unwrap();
        let d = 16;
        assert_eq!(h_all.len(), 80 * d, "every row of the dataset");
        let hold = EventSequences::from_dataset(&ds, &[3], true).unwrap();
        let offset = 60;
        let mut state = student.nets.encoder.initial_state();
        for row in 0..hold.rows() {
            if hold.starts_episode(row) {
                state = student.nets.encoder.initial_state();
            }
            let x = hold.event_batch(&[Some(row)], student.cfg.event_clip, Device::Cpu);
            let h = crate::mlp::tensor_to_vec(&tch::no_grad(|| student.nets.encoder.forward_t(&x, &mut state, false)));
            let pre = &h_all[(offset + row) * d..(offset + row + 1) * d];
            for (a, b) in h.iter().zip(pre) {
                assert!((a - b).abs() <= 1e-5 * (1.0 + a.abs()), "row {row}: {a} vs precomputed {b}");
            }
        }
        std::fs::remove_dir_all(&ds.dir).unwrap();
    }

    #[test]
    fn asking_for_real_data_without_a_set_is_an_error_naming_the_field() {
        let ds = dataset("offline-noreal");
        let err = train(&ds, None, &tiny_student(), &tiny_offline(1), 1, &ds.dir.join("o"), false, &mut |_| ())
            .unwrap_err()
            .to_string();
        assert!(err.contains("offline.use_real"), "{err}");
        std::fs::remove_dir_all(&ds.dir).unwrap();
    }

    #[test]
    fn split_holds_out_whole_shards_at_the_end() {
        assert_eq!(split(10, 0.1), ((0..9).collect(), vec![9]));
        assert_eq!(split(4, 0.25), ((0..3).collect(), vec![3]));
        assert_eq!(split(2, 0.9), (vec![0], vec![1]), "always one shard to train on");
    }
}
