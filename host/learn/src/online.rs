//! Online approximate imitation learning (`evpilot online`, the paper's "Online Training"): DAgger in
//! the state-only simulator, where the approximate student F̂_S + A stands in for the event student,
//! so no event is ever rendered (this module does not touch the renderer or the event camera).
//!
//! Each round flies `n_envs` fresh episodes for `rollout_steps` steps, each after a teacher-flown
//! lead-in of up to `lead_in_max_steps` steps ([`crate::lead_in`]), so that short rollouts visit every
//! part of an episode; an episode that ends mid-round is followed by a new one, with its own lead-in.
//! Teacher and approximate student see the same observation; the teacher labels every visited state,
//! and the executed action is the student's with probability `share`, else the teacher's, drawn per
//! env and step. **Adaptive sampling rule:** `share = clamp(1 − d̄ / d_ref, share_min, share_max)`,
//! where `d̄` is an exponential moving average (weight `ema` on the newest round) of the mean squared
//! teacher–student action difference over the visited states; the first round uses `share_min`. As
//! the student improves, `d̄` falls and its share grows.
//!
//! After each rollout, `updates_per_round` Adam steps train the selected part of the shared decoder A
//! (`trainable`, the paper's Table 2) on batches of the aggregated online data through the frozen
//! F̂_S: MSE(A(F̂_S(o), o), a_T). With `offline_align`, every step adds the offline alignment update on
//! a batch of offline rows with their precomputed h_S: MSE(A(h_S, o), a_T) + MSE(A(F̂_S(o), o), a_T) +
//! L1(F̂_S(o), h_S), which also trains F̂_S. Each term has a weight (`[online.weights]`, all 1 by
//! default); zero weights on both F̂_S terms freeze F̂_S. The event encoder and every unselected
//! parameter stay bit-identical.
//!
//! Files in the output directory: `last.safetensors` (resume point, written when
//! [`crate::round_state::checkpoint_due`]: student, Adam, aggregated data, counters),
//! `student.safetensors` (the fine-tuned student), `log.csv`, `curve.svg`/`.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use evpilot_sim::EnvModel;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::Module;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::checkpoint::Checkpoint;
use crate::dataset::Dataset;
use crate::error::LearnError;
use crate::phases::{Laps, Phases};
use crate::round_state::{RoundState, checkpoint_due};
use crate::sgdr::Schedule;
use crate::student_model::Student;
use crate::teacher::TeacherPolicy;

/// Which parameters of the shared decoder A the online stage trains (the paper's Table 2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trainable {
    /// The vector layers (command, previous action, state) and the fusion layer (the paper's default).
    VectorFusion,
    /// All of A.
    Decoder,
    /// Only the biases of A.
    Biases,
    /// Only A's last layer.
    LastLayer,
}

impl Trainable {
    /// Whether the variable `name` (a `decoder.*` path) is trained.
    pub fn selects(self, name: &str) -> bool {
        let Some(rest) = name.strip_prefix("decoder.") else { return false };
        match self {
            Self::VectorFusion => ["command.", "prev_action.", "state.", "fusion."].iter().any(|p| rest.starts_with(p)),
            Self::Decoder => true,
            Self::Biases => rest.ends_with(".bias"),
            Self::LastLayer => rest.starts_with("head2."),
        }
    }
}

/// The adaptive sampling rule (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Sampling {
    /// Action MSE at which the student's share reaches `share_min`.
    pub d_ref: f64,
    /// Lowest student share.
    pub share_min: f64,
    /// Highest student share.
    pub share_max: f64,
    /// Weight of the newest round in the moving average of the difference.
    pub ema: f64,
}

impl Default for Sampling {
    fn default() -> Self {
        Self { d_ref: 0.05, share_min: 0.1, share_max: 1.0, ema: 0.5 }
    }
}

impl Sampling {
    /// The student's share for a mean squared action difference `d` (`None`: not measured yet).
    pub fn share(&self, d: Option<f64>) -> f64 {
        match d {
            None => self.share_min,
            Some(d) => (1.0 - d / self.d_ref).clamp(self.share_min, self.share_max),
        }
    }
}

/// Weights of the online update's loss terms, each a batch mean (see [`losses`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineWeights {
    /// MSE(A(F̂_S(o), o), a_T) on online rows.
    pub online: f64,
    /// MSE(A(h_S, o), a_T) on offline rows (the alignment's event term).
    pub align_event: f64,
    /// MSE(A(F̂_S(o), o), a_T) on offline rows (trains F̂_S too).
    pub align_approx: f64,
    /// L1(F̂_S(o), h_S) on offline rows (feature consistency; trains only F̂_S).
    pub feature: f64,
}

impl Default for OnlineWeights {
    fn default() -> Self {
        Self { online: 1.0, align_event: 1.0, align_approx: 1.0, feature: 1.0 }
    }
}

impl OnlineWeights {
    fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Whether the alignment update trains F̂_S (zero weights on both of its F̂_S terms freeze it).
    fn trains_approx(&self) -> bool {
        self.align_approx > 0.0 || self.feature > 0.0
    }
}

/// The `[online]` section of a run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineConfig {
    /// DAgger rounds.
    pub rounds: usize,
    /// Parallel environments.
    pub n_envs: usize,
    /// Steps per environment and round.
    pub rollout_steps: usize,
    /// Longest teacher-flown lead-in before an episode's rollout steps, steps (0: none).
    pub lead_in_max_steps: usize,
    /// Adam steps after each rollout.
    pub updates_per_round: usize,
    /// Online rows per update.
    pub batch_size: usize,
    /// Learning rate per update.
    pub lr: Schedule,
    /// Global gradient-norm clip.
    pub max_grad_norm: f64,
    /// The trained part of A.
    pub trainable: Trainable,
    /// Add the offline alignment update (false: the "w/o offline alignment" ablation).
    pub offline_align: bool,
    /// Offline rows per alignment update.
    pub align_batch: usize,
    /// Aggregated online rows kept (oldest dropped first).
    pub buffer_capacity: usize,
    /// Adaptive sampling.
    pub sampling: Sampling,
    /// Loss weights; left out of the resolved config at their default, which reproduces the update
    /// from before they existed bit for bit, so that its stages keep their config hash.
    #[serde(skip_serializing_if = "OnlineWeights::is_default")]
    pub weights: OnlineWeights,
}

impl Default for OnlineConfig {
    fn default() -> Self {
        Self {
            rounds: 100,
            n_envs: 100,
            rollout_steps: 250,
            lead_in_max_steps: 0,
            updates_per_round: 100,
            batch_size: 512,
            lr: Schedule::Constant { lr: 3e-4 },
            max_grad_norm: 1.0,
            trainable: Trainable::VectorFusion,
            offline_align: true,
            align_batch: 512,
            buffer_capacity: 500_000,
            sampling: Sampling::default(),
            weights: OnlineWeights::default(),
        }
    }
}

impl OnlineConfig {
    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), LearnError> {
        let bad = |field, value: String, allowed| Err(LearnError::Hyper { field, value, allowed });
        for (field, v) in [
            ("online.rounds", self.rounds),
            ("online.n_envs", self.n_envs),
            ("online.rollout_steps", self.rollout_steps),
            ("online.updates_per_round", self.updates_per_round),
            ("online.batch_size", self.batch_size),
            ("online.align_batch", self.align_batch),
            ("online.buffer_capacity", self.buffer_capacity),
        ] {
            if v == 0 {
                return bad(field, v.to_string(), "≥ 1");
            }
        }
        let s = &self.sampling;
        if !(s.d_ref > 0.0 && 0.0 <= s.share_min && s.share_min <= s.share_max && s.share_max <= 1.0) {
            return bad("online.sampling", format!("{s:?}"), "d_ref > 0, 0 ≤ share_min ≤ share_max ≤ 1");
        }
        if !(s.ema > 0.0 && s.ema <= 1.0) {
            return bad("online.sampling.ema", s.ema.to_string(), "(0, 1]");
        }
        if !(self.max_grad_norm.is_finite() && self.max_grad_norm > 0.0) {
            return bad("online.max_grad_norm", self.max_grad_norm.to_string(), "> 0");
        }
        let w = &self.weights;
        let terms = [w.online, w.align_event, w.align_approx, w.feature];
        let align_action = if self.offline_align { w.align_event + w.align_approx } else { 0.0 };
        if terms.iter().any(|v| !(v.is_finite() && *v >= 0.0)) || w.online + align_action == 0.0 {
            return bad("online.weights", format!("{w:?}"), "finite, ≥ 0, an action term in use > 0");
        }
        Ok(())
    }
}

/// Paths of an online output directory.
#[derive(Clone, Debug)]
pub struct OnlineFiles {
    /// Resume checkpoint.
    pub last: PathBuf,
    /// The fine-tuned student.
    pub student: PathBuf,
    /// Training log.
    pub log: PathBuf,
    /// Curve plot.
    pub curve: PathBuf,
}

impl OnlineFiles {
    /// The files inside `dir`.
    pub fn in_dir(dir: &Path) -> Self {
        Self {
            last: dir.join("last.safetensors"),
            student: dir.join("student.safetensors"),
            log: dir.join("log.csv"),
            curve: dir.join("curve.svg"),
        }
    }
}

/// One round of `log.csv`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RoundRow {
    /// Round index (0-based).
    pub round: usize,
    /// Student share used in the rollout.
    pub share: f64,
    /// Mean squared teacher–student action difference over the visited states.
    pub action_mse: f64,
    /// Its moving average after the round.
    pub action_mse_ema: f64,
    /// Mean online loss of the round's updates.
    pub online_loss: f64,
    /// Mean alignment loss (0 without alignment).
    pub align_loss: f64,
    /// Episodes that ended in the rollout.
    pub episodes: usize,
    /// Their success rate.
    pub success_rate: f64,
    /// Their crash rate.
    pub crash_rate: f64,
    /// Environment steps so far.
    pub env_steps: u64,
    /// Wall time since training started (over resumes), s.
    pub wall_s: f64,
}

/// Header of the online `log.csv`.
pub const CSV_HEADER: &str =
    "round,share,action_mse,action_mse_ema,online_loss,align_loss,episodes,success_rate,crash_rate,env_steps,wall_s";

impl RoundRow {
    /// The `log.csv` line (no newline).
    pub(crate) fn csv(&self) -> String {
        format!(
            "{},{:.4},{:.6},{:.6},{:.6},{:.6},{},{:.4},{:.4},{},{:.2}",
            self.round,
            self.share,
            self.action_mse,
            self.action_mse_ema,
            self.online_loss,
            self.align_loss,
            self.episodes,
            self.success_rate,
            self.crash_rate,
            self.env_steps,
            self.wall_s
        )
    }
}

/// Offline rows for the alignment update: observation, teacher action and precomputed h_S.
#[derive(Clone, Debug, Default)]
pub struct AlignSet {
    /// Observations, `rows × obs_dim`.
    pub obs: Vec<f32>,
    /// Teacher actions, `rows × 4`.
    pub action: Vec<f32>,
    /// Precomputed h_S, `rows × feature_dim`.
    pub h_s: Vec<f32>,
}

impl AlignSet {
    /// The rows of dataset `ds` with the features of `features_path` (`features.safetensors`).
    pub fn load(ds: &Dataset, features_path: &Path) -> Result<Self, LearnError> {
        let f = Checkpoint::load(features_path)?;
        let hash = f.meta(features_path, "dataset_config_hash")?;
        if hash != ds.manifest.config_hash {
            return Err(LearnError::Checkpoint {
                path: features_path.to_path_buf(),
                why: format!(
                    "features of dataset {hash}, not of {} (run `evpilot offline` again)",
                    ds.manifest.config_hash
                ),
            });
        }
        let mut set = Self { h_s: f.f32s("h_S")?, ..Default::default() };
        for i in 0..ds.manifest.shards.len() {
            let (obs, action) = ds.labels(i)?;
            set.obs.extend(obs);
            set.action.extend(action);
        }
        let rows = set.action.len() / 4;
        if rows == 0 || !set.h_s.len().is_multiple_of(rows) {
            return Err(LearnError::Shape { name: "h_S".into(), expected: rows, got: set.h_s.len() });
        }
        Ok(set)
    }

    fn rows(&self) -> usize {
        self.action.len() / 4
    }
}

/// The aggregated online data: the latest `capacity` rows, a ring whose oldest row is `oldest`
/// once it is full (a new row then overwrites it instead of shifting every row down).
#[derive(Clone, Debug, Default)]
struct Buffer {
    obs: Vec<f32>,
    action: Vec<f32>,
    obs_dim: usize,
    capacity: usize,
    oldest: usize,
}

impl Buffer {
    fn push(&mut self, obs: &[f32], action: &[f32; 4]) {
        if self.rows() < self.capacity {
            self.obs.extend_from_slice(obs);
            self.action.extend_from_slice(action);
            return;
        }
        let (r, d) = (self.oldest, self.obs_dim);
        self.obs[r * d..(r + 1) * d].copy_from_slice(obs);
        self.action[r * 4..(r + 1) * 4].copy_from_slice(action);
        self.oldest = (r + 1) % self.capacity;
    }

    fn rows(&self) -> usize {
        self.action.len() / 4
    }

    /// Where `n` rows drawn uniformly with `rng` are stored, each draw the `k`-th oldest row for a
    /// uniform `k` (the draws a first-in-first-out list of the same rows would give).
    fn draw(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
        let rows = self.rows();
        (0..n).map(|_| (self.oldest + rng.random_range(0..rows)) % rows).collect()
    }

    /// Observations and actions, oldest row first (the checkpoint's layout, which a resumed
    /// buffer starts from with `oldest` 0).
    fn chronological(&self) -> (Vec<f32>, Vec<f32>) {
        let (mut obs, mut action) = (self.obs.clone(), self.action.clone());
        obs.rotate_left(self.oldest * self.obs_dim);
        action.rotate_left(self.oldest * 4);
        (obs, action)
    }
}

fn pick(data: &[f32], dim: usize, rows: &[usize]) -> Vec<f32> {
    rows.iter().flat_map(|&r| data[r * dim..(r + 1) * dim].iter().copied()).collect()
}

fn tensor(data: Vec<f32>, dim: usize) -> Tensor {
    let n = (data.len() / dim) as i64;
    Tensor::from_slice(&data).view([n, dim as i64])
}

/// One update's loss terms, unweighted, on a batch drawn with `rng`: the online loss
/// MSE(A(F̂_S(o), o), a_T) on `batch_size` buffer rows (F̂_S frozen) and, with `align`, the
/// alignment terms on `align_batch` offline rows, [MSE(A(h_S, o), a_T), MSE(A(F̂_S(o), o), a_T),
/// L1(F̂_S(o), h_S)]. A runs once over all three sets of rows (online, offline with h_S, offline
/// with F̂_S), and F̂_S once per set of observations: fewer, larger LibTorch calls than one per term.
fn losses(
    student: &Student,
    buffer: &Buffer,
    align: Option<&AlignSet>,
    cfg: &OnlineConfig,
    rng: &mut ChaCha8Rng,
) -> (Tensor, Option<[Tensor; 3]>) {
    let (nets, obs_dim) = (&student.nets, buffer.obs_dim);
    let rows = buffer.draw(cfg.batch_size, rng);
    let o = student.obs_tensor(pick(&buffer.obs, obs_dim, &rows));
    let a_t = tensor(pick(&buffer.action, 4, &rows), 4);
    let h_approx = tch::no_grad(|| nets.approx.forward(&o));
    let Some(set) = align else {
        return ((nets.decoder.forward(&h_approx, &o) - &a_t).square().mean(Kind::Float), None);
    };
    let d = set.h_s.len() / set.rows();
    let rows: Vec<usize> = (0..cfg.align_batch).map(|_| rng.random_range(0..set.rows())).collect();
    let o_off = student.obs_tensor(pick(&set.obs, obs_dim, &rows));
    let a_off = tensor(pick(&set.action, 4, &rows), 4);
    let h_s = tensor(pick(&set.h_s, d, &rows), d);
    let h_off = nets.approx.forward(&o_off);
    let actions =
        nets.decoder.forward(&Tensor::cat(&[&h_approx, &h_s, &h_off], 0), &Tensor::cat(&[&o, &o_off, &o_off], 0));
    let sq = (actions - Tensor::cat(&[&a_t, &a_off, &a_off], 0)).square();
    let (n, m) = (cfg.batch_size as i64, cfg.align_batch as i64);
    let mean = |start, len| sq.narrow(0, start, len).mean(Kind::Float);
    let align = [mean(n, m), mean(n + m, m), (&h_off - &h_s).abs().mean(Kind::Float)];
    (mean(0, n), Some(align))
}

/// The trained parameters: the selected part of A, and F̂_S when aligning with a weight on one of
/// its terms.
fn trained_params(student: &Student, cfg: &OnlineConfig) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = student
        .nets
        .vs
        .variables()
        .into_iter()
        .filter(|(n, t)| {
            let approx = cfg.offline_align && cfg.weights.trains_approx() && n.starts_with("approx.");
            t.requires_grad() && (cfg.trainable.selects(n) || approx)
        })
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// What [`train`] produced.
#[derive(Debug)]
pub struct OnlineOutcome {
    /// The fine-tuned student (its untrained variables have `requires_grad` off).
    pub student: Student,
    /// Wall time of the online stage (over resumes), s.
    pub wall_s: f64,
    /// Environment steps flown.
    pub env_steps: u64,
    /// This process's wall time per phase: `lead-in`, `rollout`, `update`, `files` (log line,
    /// checkpoint, and at the end the student and the curve).
    pub phases: Phases,
}

/// Fine-tunes the student of `offline_student` (a `student.safetensors`) online with `teacher`
/// labelling, writing into `dir`; `align` is the offline alignment set (required when
/// `cfg.offline_align`). With `resume`, continues from `last.safetensors`.
#[allow(clippy::too_many_arguments)]
pub fn train(
    model: &EnvModel,
    teacher: &TeacherPolicy,
    offline_student: &Path,
    align: Option<&AlignSet>,
    cfg: &OnlineConfig,
    seed: u64,
    dir: &Path,
    resume: bool,
    on_round: &mut dyn FnMut(&RoundRow),
) -> Result<OnlineOutcome, LearnError> {
    cfg.validate()?;
    teacher.check_obs_dim(model.obs_dim())?;
    let align = if cfg.offline_align {
        Some(align.ok_or(LearnError::Hyper {
            field: "online.offline_align",
            value: "true".into(),
            allowed: "false unless the offline features are given",
        })?)
    } else {
        None
    };
    std::fs::create_dir_all(dir).map_err(|source| LearnError::Io { path: dir.to_path_buf(), source })?;
    let files = OnlineFiles::in_dir(dir);
    let obs_dim = model.obs_dim();
    let resuming = resume && files.last.exists();
    let source = if resuming { &files.last } else { offline_student };
    let ckpt = Checkpoint::load(source)?;
    let student = Student::from_checkpoint(&ckpt, source, Device::Cpu)?;
    if student.shapes.obs_dim != obs_dim {
        return Err(LearnError::ObservationSize { policy: student.shapes.obs_dim, env: obs_dim });
    }
    let trained = trained_params(&student, cfg);
    // What is not trained gets no gradient: autograd would otherwise compute weight gradients for
    // A's frozen layers in every update.
    for (name, t) in student.nets.vs.variables() {
        if !trained.iter().any(|(n, _)| *n == name) {
            let _ = t.set_requires_grad(false);
        }
    }
    let mut adam = Adam::new(trained, 1e-8);
    let mut buffer = Buffer { obs_dim, capacity: cfg.buffer_capacity, ..Default::default() };
    let resumed = if resuming {
        let at = RoundState::restore(&ckpt, source, &mut adam)?;
        buffer.obs = ckpt.f32s("buffer.obs")?;
        buffer.action = ckpt.f32s("buffer.action")?;
        crate::curve::truncate(&files.log, at.round)?;
        tracing::info!(round = at.round, "resuming from {}", source.display());
        at
    } else {
        let _ = std::fs::remove_file(&files.log);
        RoundState::default()
    };
    let RoundState { mut round, mut env_steps, action_mse_ema: mut ema, wall_s: wall_offset_s } = resumed;
    let mut log = crate::curve::open_log(&files.log, CSV_HEADER)?;
    let t0 = Instant::now();
    let mut laps = Laps::from(t0);
    let mut saved = t0;
    let mut teacher = teacher.clone();
    while round < cfg.rounds {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(round as u64);
        let share = cfg.sampling.share(ema);
        // Rollout: fresh episodes every round, drawn from (seed, round).
        let lead_in = cfg.lead_in_max_steps;
        let mut envs = (0..cfg.n_envs)
            .map(|_| crate::lead_in::start_episode(model, &mut teacher, lead_in, &mut rng))
            .collect::<Result<Vec<_>, _>>()?;
        laps.lap("lead-in");
        let (mut diff_sum, mut finished, mut successes, mut crashes) = (0.0f64, 0usize, 0usize, 0usize);
        for _ in 0..cfg.rollout_steps {
            let obs: Vec<f32> = envs.iter().flat_map(|e| e.observation().iter().copied()).collect();
            let student_actions = student.approximate_actions(obs.clone());
            for (e, env) in envs.iter_mut().enumerate() {
                let row = &obs[e * obs_dim..(e + 1) * obs_dim];
                let a_t = teacher.action(row);
                let a_s: [f32; 4] = core::array::from_fn(|k| student_actions[e * 4 + k]);
                diff_sum += a_t.iter().zip(&a_s).map(|(t, s)| f64::from(t - s).powi(2)).sum::<f64>() / 4.0;
                buffer.push(row, &a_t);
                let executed = if rng.random_bool(share) { a_s } else { a_t };
                if env.step(executed)?.done.is_some() {
                    let stats = env.state().stats;
                    finished += 1;
                    successes += usize::from(stats.success(model.cfg.task.success_distance_m));
                    crashes += usize::from(stats.done.is_some_and(evpilot_sim::DoneReason::is_crash));
                    laps.lap("rollout");
                    *env = crate::lead_in::start_episode(model, &mut teacher, lead_in, &mut rng)?;
                    laps.lap("lead-in");
                }
            }
        }
        env_steps += (cfg.n_envs * cfg.rollout_steps) as u64;
        let action_mse = diff_sum / (cfg.n_envs * cfg.rollout_steps) as f64;
        let new_ema = ema.map_or(action_mse, |e: f64| (1.0 - cfg.sampling.ema) * e + cfg.sampling.ema * action_mse);
        ema = Some(new_ema);
        laps.lap("rollout");
        let (mut online_sum, mut align_sum) = (0.0, 0.0);
        for _ in 0..cfg.updates_per_round {
            let (online, align_terms) = losses(&student, &buffer, align, cfg, &mut rng);
            online_sum += online.double_value(&[]);
            let w = &cfg.weights;
            let mut total = online * w.online;
            if let Some(terms) = align_terms {
                for (term, weight) in terms.into_iter().zip([w.align_event, w.align_approx, w.feature]) {
                    align_sum += term.double_value(&[]);
                    total += term * weight;
                }
            }
            adam.zero_grad();
            total.backward();
            adam.clip_grad_norm(cfg.max_grad_norm)?;
            adam.step(cfg.lr.lr(round));
        }
        laps.lap("update");
        let n = cfg.updates_per_round as f64;
        let row = RoundRow {
            round,
            share,
            action_mse,
            action_mse_ema: new_ema,
            online_loss: online_sum / n,
            align_loss: align_sum / n,
            episodes: finished,
            success_rate: successes as f64 / finished.max(1) as f64,
            crash_rate: crashes as f64 / finished.max(1) as f64,
            env_steps,
            wall_s: wall_offset_s + t0.elapsed().as_secs_f64(),
        };
        if !(row.online_loss.is_finite() && row.align_loss.is_finite()) {
            return Err(LearnError::Diverged { update: round, what: "an online loss" });
        }
        crate::curve::log_line(&mut log, &files.log, &row.csv())?;
        on_round(&row);
        round += 1;
        if checkpoint_due(round, cfg.rounds, saved) {
            let at = RoundState { round, env_steps, action_mse_ema: ema, wall_s: row.wall_s };
            let mut c = at.checkpoint(&student, &adam);
            let (obs, action) = buffer.chronological();
            c.put_f32("buffer.obs", vec![obs.len()], obs);
            c.put_f32("buffer.action", vec![action.len()], action);
            c.save(&files.last)?;
            saved = Instant::now();
        }
        laps.lap("files");
    }
    student.checkpoint().save(&files.student)?;
    crate::curve::plot_columns(
        &files.log,
        &files.curve,
        "online approximate imitation learning",
        &[("action MSE / loss", &["action_mse", "action_mse_ema", "online_loss", "align_loss"])],
    )?;
    laps.lap("files");
    Ok(OnlineOutcome { student, wall_s: wall_offset_s + t0.elapsed().as_secs_f64(), env_steps, phases: laps.phases() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ppo::{Ppo, PpoConfig};
    use crate::student::StudentConfig;
    use crate::student_model::{MapScales, StudentShapes};
    use std::collections::BTreeMap;

    #[test]
    fn the_ring_buffer_keeps_and_draws_the_rows_a_fifo_list_would() {
        let (obs_dim, capacity) = (3, 10);
        let mut buffer = Buffer { obs_dim, capacity, ..Default::default() };
        // Reference: every row pushed, the latest `capacity` of them in order.
        let mut all: Vec<(Vec<f32>, [f32; 4])> = Vec::new();
        for k in 0..27 {
            let (obs, action) = (vec![k as f32, -(k as f32), 0.5 * k as f32], [k as f32; 4]);
            buffer.push(&obs, &action);
            all.push((obs, action));
            let kept = &all[all.len().saturating_sub(capacity)..];
            assert_eq!(buffer.rows(), kept.len());
            let (obs, action) = buffer.chronological();
            assert_eq!(obs, kept.iter().flat_map(|(o, _)| o.clone()).collect::<Vec<_>>(), "after {k}");
            assert_eq!(action, kept.iter().flat_map(|(_, a)| *a).collect::<Vec<_>>(), "after {k}");
            let mut rng = ChaCha8Rng::seed_from_u64(k);
            let mut fifo_rng = rng.clone();
            for r in buffer.draw(16, &mut rng) {
                let (o, a) = &kept[fifo_rng.random_range(0..kept.len())];
                assert_eq!((&buffer.obs[r * obs_dim..][..obs_dim], &buffer.action[r * 4..][..4]), (&o[..], &a[..]));
            }
        }
    }

    #[test]
    fn the_students_share_rises_as_the_difference_falls() {
        let s = Sampling { d_ref: 0.1, share_min: 0.1, share_max: 0.9, ema: 0.5 };
        let shares: Vec<f64> =
            [None, Some(0.2), Some(0.08), Some(0.05), Some(0.01), Some(0.0)].into_iter().map(|d| s.share(d)).collect();
        assert_eq!(shares[0], 0.1, "unmeasured: the teacher flies mostly");
        assert_eq!(shares[1], 0.1, "worse than d_ref: clamped at share_min");
        assert!(shares.windows(2).all(|w| w[1] >= w[0]), "{shares:?}");
        assert!((shares[3] - 0.5).abs() < 1e-12 && shares[5] == 0.9, "{shares:?}");
    }

    #[test]
    fn trainable_subsets_select_the_papers_parameter_groups() {
        let names = ["decoder.command.weight", "decoder.fusion.bias", "decoder.head1.weight", "decoder.head2.bias"];
        let pick = |t: Trainable| names.iter().filter(|n| t.selects(n)).copied().collect::<Vec<_>>();
        assert_eq!(pick(Trainable::VectorFusion), ["decoder.command.weight", "decoder.fusion.bias"]);
        assert_eq!(pick(Trainable::Decoder).len(), 4);
        assert_eq!(pick(Trainable::Biases), ["decoder.fusion.bias", "decoder.head2.bias"]);
        assert_eq!(pick(Trainable::LastLayer), ["decoder.head2.bias"]);
        assert!(!Trainable::Decoder.selects("approx.l0.weight"));
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("evpilot-online-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// A model, a tiny teacher, an untrained tiny student saved in `dir`, and an alignment set of
    /// observations flown by the scripted controller with random features.
    fn setup(dir: &Path) -> (EnvModel, TeacherPolicy, PathBuf, AlignSet) {
        let model = EnvModel::new(evpilot_sim::SimConfig::default()).unwrap();
        let ppo = PpoConfig { hidden: vec![8], n_envs: 1, rollout_steps: 1, minibatches: 1, ..Default::default() };
        let teacher = Ppo::new(ppo, model.obs_dim(), &model.hover_action()).unwrap().policy().unwrap();
        let cfg = StudentConfig {
            width_mult: 0.25,
            stages: 2,
            conv_gru_after: vec![2],
            feature_dim: 8,
            projection_hidden: 8,
            approx_hidden: vec![16, 16],
            vector_width: 8,
            fusion_width: 16,
            head_hidden: 8,
            aux_hidden: vec![8],
            ..StudentConfig::default()
        };
        let shapes = StudentShapes { events_hwc: [12, 16, 2], obs_dim: 33, band_len: 24, distance_bins: 10 };
        let mut env = evpilot_sim::VecEnv::new(model.clone(), 4, 3);
        let mut set = AlignSet::default();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..10 {
            let obs = env.observations().to_vec();
            for row in obs.chunks_exact(33) {
                set.obs.extend_from_slice(row);
                set.action.extend(teacher.clone().action(row));
                set.h_s.extend((0..8).map(|_| rng.random_range(-1.0f32..1.0)));
            }
            env.step(&model.hover_action().repeat(4)).unwrap();
        }
        let norm = Student::fit_obs_norm(&set.obs, 33);
        let scales = MapScales { band_m: 10.0, distance_m: 10.0 };
        let student = Student::new(&cfg, shapes, norm, scales, 3, Device::Cpu).unwrap();
        let path = dir.join("offline.safetensors");
        student.checkpoint().save(&path).unwrap();
        (model, teacher, path, set)
    }

    fn tiny(rounds: usize, trainable: Trainable, offline_align: bool) -> OnlineConfig {
        OnlineConfig {
            rounds,
            n_envs: 4,
            rollout_steps: 10,
            lead_in_max_steps: 20,
            updates_per_round: 5,
            batch_size: 16,
            align_batch: 16,
            buffer_capacity: 100,
            trainable,
            offline_align,
            lr: Schedule::Constant { lr: 1e-2 },
            ..OnlineConfig::default()
        }
    }

    /// Names of the tensors that differ between two checkpoints.
    fn changed(a: &Path, b: &Path) -> Vec<String> {
        let (a, b): (BTreeMap<_, _>, BTreeMap<_, _>) =
            (Checkpoint::load(a).unwrap().tensors, Checkpoint::load(b).unwrap().tensors);
        a.iter().filter(|(k, v)| b.get(*k) != Some(*v)).map(|(k, _)| k.clone()).collect()
    }

    #[test]
    fn only_the_selected_parameters_change_and_resuming_is_exact() {
        let dir = tmp("frozen");
        let (model, teacher, offline, set) = setup(&dir);
        let frozen_approx = OnlineWeights { align_approx: 0.0, feature: 0.0, ..OnlineWeights::default() };
        for (trainable, align, weights) in [
            (Trainable::VectorFusion, true, OnlineWeights::default()),
            (Trainable::LastLayer, false, OnlineWeights::default()),
            (Trainable::Decoder, true, frozen_approx),
        ] {
            let out = dir.join(format!("{trainable:?}-{align}"));
            let cfg = OnlineConfig { weights, ..tiny(3, trainable, align) };
            train(&model, &teacher, &offline, Some(&set), &cfg, 1, &out, false, &mut |_| ()).unwrap();
            let moved = changed(&offline, &out.join("student.safetensors"));
            let approx_trained = align && weights.trains_approx();
            for name in &moved {
                let ok = trainable.selects(name) || (approx_trained && name.starts_with("approx."));
                assert!(ok, "{trainable:?} (align {align}, {weights:?}) changed {name}");
            }
            assert!(moved.iter().any(|n| n.starts_with("decoder.")), "{moved:?}");
            assert_eq!(moved.iter().any(|n| n.starts_with("approx.")), approx_trained, "{moved:?}");
        }
        // 2 rounds, then resume to 3 = 3 straight.
        let (straight, resumed) = (dir.join("VectorFusion-true"), dir.join("resumed"));
        let cfg = |n| tiny(n, Trainable::VectorFusion, true);
        train(&model, &teacher, &offline, Some(&set), &cfg(2), 1, &resumed, false, &mut |_| ()).unwrap();
        let mut rows = Vec::new();
        train(&model, &teacher, &offline, Some(&set), &cfg(3), 1, &resumed, true, &mut |r| rows.push(*r)).unwrap();
        assert_eq!(rows.iter().map(|r| r.round).collect::<Vec<_>>(), [2]);
        assert!(changed(&straight.join("student.safetensors"), &resumed.join("student.safetensors")).is_empty());
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn the_update_loss_measures_the_same_difference_as_the_rollout() {
        // With a zero learning rate nothing moves: the loss on the aggregated rows (sampled with
        // replacement) estimates the rollout's mean squared teacher–student difference.
        let dir = tmp("consistent");
        let (model, teacher, offline, _) = setup(&dir);
        let cfg = OnlineConfig {
            updates_per_round: 20,
            batch_size: 64,
            lr: Schedule::Constant { lr: 0.0 },
            ..tiny(1, Trainable::Decoder, false)
        };
        let mut rows = Vec::new();
        train(&model, &teacher, &offline, None, &cfg, 1, &dir.join("o"), false, &mut |r| rows.push(*r)).unwrap();
        let r = rows[0];
        assert!((r.online_loss - r.action_mse).abs() < 0.25 * r.action_mse, "{r:?}");
        // The same with the alignment update in the step (other batches: the alignment draws from
        // the same generator): the online loss stays its own figure.
        let (_, _, _, set) = setup(&dir);
        let cfg = OnlineConfig { offline_align: true, ..cfg };
        let mut rows = Vec::new();
        train(&model, &teacher, &offline, Some(&set), &cfg, 1, &dir.join("a"), false, &mut |r| rows.push(*r)).unwrap();
        let a = rows[0];
        assert!((a.online_loss - a.action_mse).abs() < 0.25 * a.action_mse, "{a:?}");
        assert!(rows[0].align_loss > 0.0);
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn one_decoder_pass_gives_each_loss_term_as_computed_alone() {
        // Reference: every term on its own rows, A run once per term, as the update first did.
        let dir = tmp("losses");
        let (model, _, offline, set) = setup(&dir);
        let student = Student::from_checkpoint(&Checkpoint::load(&offline).unwrap(), &offline, Device::Cpu).unwrap();
        let obs_dim = model.obs_dim();
        let mut buffer = Buffer { obs_dim, capacity: 1000, ..Default::default() };
        for (row, a) in set.obs.chunks_exact(obs_dim).zip(set.action.chunks_exact(4)).skip(7) {
            buffer.push(row, &[a[3], a[2], a[1], a[0]]);
        }
        let cfg = OnlineConfig { batch_size: 24, align_batch: 10, ..tiny(1, Trainable::VectorFusion, true) };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (online, align) = losses(&student, &buffer, Some(&set), &cfg, &mut rng.clone());
        let (alone, none) = losses(&student, &buffer, None, &cfg, &mut rng.clone());
        assert!(none.is_none());

        let nets = &student.nets;
        let mse = |a: Tensor, b: &Tensor| (a - b).square().mean(Kind::Float).double_value(&[]);
        let rows = buffer.draw(24, &mut rng);
        let o = student.obs_tensor(pick(&buffer.obs, obs_dim, &rows));
        let want_online =
            mse(nets.decoder.forward(&nets.approx.forward(&o), &o), &tensor(pick(&buffer.action, 4, &rows), 4));
        let d = set.h_s.len() / set.rows();
        let rows: Vec<usize> = (0..10).map(|_| rng.random_range(0..set.rows())).collect();
        let o = student.obs_tensor(pick(&set.obs, obs_dim, &rows));
        let (a_t, h_s) = (tensor(pick(&set.action, 4, &rows), 4), tensor(pick(&set.h_s, d, &rows), d));
        let h = nets.approx.forward(&o);
        let want_align = mse(nets.decoder.forward(&h_s, &o), &a_t)
            + mse(nets.decoder.forward(&h, &o), &a_t)
            + (&h - &h_s).abs().mean(Kind::Float).double_value(&[]);

        let close = |got: f64, want: f64| (got - want).abs() <= 1e-5 * want.abs() && want > 0.0;
        let align: f64 = align.unwrap().iter().map(|t| t.double_value(&[])).sum();
        let got = [online.double_value(&[]), alone.double_value(&[]), align];
        assert!(close(got[0], want_online) && close(got[1], want_online), "{got:?} vs {want_online}");
        assert!(close(got[2], want_align), "{got:?} vs {want_align}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn bad_loss_weights_are_errors_naming_the_field() {
        let no_action = OnlineWeights { online: 0.0, align_event: 0.0, align_approx: 0.0, feature: 1.0 };
        let negative = OnlineWeights { feature: -1.0, ..OnlineWeights::default() };
        for weights in [no_action, negative, OnlineWeights { online: f64::NAN, ..OnlineWeights::default() }] {
            let err = OnlineConfig { weights, ..OnlineConfig::default() }.validate().unwrap_err().to_string();
            assert!(err.contains("online.weights"), "{err}");
        }
        let alignment_only = OnlineWeights { online: 0.0, ..OnlineWeights::default() };
        let err = OnlineConfig { weights: alignment_only, offline_align: false, ..OnlineConfig::default() }
            .validate()
            .unwrap_err()
            .to_string();
        assert!(err.contains("online.weights"), "without alignment the online term is the only one: {err}");
        assert!(OnlineConfig { weights: alignment_only, ..OnlineConfig::default() }.validate().is_ok());
        let frozen = OnlineWeights { align_approx: 0.0, feature: 0.0, ..OnlineWeights::default() };
        assert!(OnlineConfig { weights: frozen, ..OnlineConfig::default() }.validate().is_ok());
    }

    #[test]
    fn alignment_without_features_is_an_error_naming_the_field() {
        let dir = tmp("noalign");
        let (model, teacher, offline, _) = setup(&dir);
        let err =
            train(&model, &teacher, &offline, None, &tiny(1, Trainable::Decoder, true), 1, &dir, false, &mut |_| ())
                .unwrap_err()
                .to_string();
        assert!(err.contains("online.offline_align"), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
