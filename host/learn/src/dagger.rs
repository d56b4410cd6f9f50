//! The DAgger baselines with online event rendering (the paper's "DAgger" and "BC+DAgger"): the same
//! online budget, lead-ins and adaptive sampling as the approximate-IL stage (`[online]`), but the acting
//! student is the event student itself, so every visited step is rendered by an event camera per
//! environment, and the aggregated data (event stacks, observations, teacher labels) trains the whole
//! event student — F_S and A — with behaviour cloning over burn-in + truncated-BPTT windows (the
//! offline trainer's update, `[dagger]` sizes). "DAgger" starts from freshly initialised networks,
//! "BC+DAgger" from the offline student; both use the offline student's observation normalisation.
//!
//! Files in the output directory: `last.safetensors` (resume point, written when
//! [`crate::round_state::checkpoint_due`]: student, Adam, the aggregated rows with their event stacks,
//! counters; [`crate::round_state`]), `student.safetensors`, `log.csv` (the online log's columns; the
//! loss is the BC loss, `align_loss` is 0), `curve.svg`/`.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use evpilot_sim::dynamics::QuadState;
use evpilot_sim::events::camera_rig::EventCamera;
use evpilot_sim::{Env, EnvModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use crate::adam::Adam;
use crate::checkpoint::Checkpoint;
use crate::error::LearnError;
use crate::offline::{LossWeights, OfflineConfig};
use crate::online::{OnlineConfig, RoundRow};
use crate::phases::{Laps, Phases};
use crate::round_state::{RoundState, checkpoint_due};
use crate::sequences::{EventSequences, SimLabels};
use crate::student_model::Student;
use crate::teacher::TeacherPolicy;

/// Where a DAgger baseline starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Start {
    /// Freshly initialised networks ("DAgger").
    Scratch,
    /// The offline student ("BC+DAgger").
    Offline,
}

/// The `[dagger]` section: how the baselines train the event student on their aggregated data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaggerConfig {
    /// Windows per update.
    pub batch_sequences: usize,
    /// BPTT steps per window.
    pub bptt_steps: usize,
    /// Burn-in steps per window.
    pub burn_in_steps: usize,
    /// Aggregated rows kept (oldest episodes dropped first; each row holds an event stack).
    pub buffer_rows: usize,
}

impl Default for DaggerConfig {
    fn default() -> Self {
        Self { batch_sequences: 32, bptt_steps: 10, burn_in_steps: 5, buffer_rows: 100_000 }
    }
}

impl DaggerConfig {
    /// Checks ranges; errors name the field.
    pub fn validate(&self) -> Result<(), LearnError> {
        for (field, v) in [
            ("dagger.batch_sequences", self.batch_sequences),
            ("dagger.bptt_steps", self.bptt_steps),
            ("dagger.buffer_rows", self.buffer_rows),
        ] {
            if v == 0 {
                return Err(LearnError::Hyper { field, value: "0".into(), allowed: "≥ 1" });
            }
        }
        Ok(())
    }
}

/// One environment of the rollout with its camera and the rows of its current episode.
struct Lane {
    env: Env,
    cam: EventCamera,
    counts: Vec<u16>,
    starts_episode: bool,
    rows: EventSequences,
}

impl Lane {
    /// A fresh episode after its teacher-flown lead-in ([`crate::lead_in`]), the camera starting there
    /// (its first frame rendered); `laps` times the two as `lead-in` and `render`.
    fn new(
        model: &EnvModel,
        teacher: &mut TeacherPolicy,
        lead_in_max_steps: usize,
        rng: &mut ChaCha8Rng,
        empty: &EventSequences,
        laps: &mut Laps,
    ) -> Result<Self, LearnError> {
        let env = crate::lead_in::start_episode(model, teacher, lead_in_max_steps, rng)?;
        laps.lap("lead-in");
        let cam = EventCamera::new(
            &model.cfg.camera,
            model.quad.control_dt_s,
            &env.state().scenario.forest,
            env.quad(),
            rng.random(),
        )?;
        laps.lap("render");
        Ok(Self { env, cam, counts: vec![0; empty.stack_len()], starts_episode: true, rows: empty.clone() })
    }
}

/// Appends the episode `ep` to `buffer` and drops the oldest episodes beyond `cap` rows.
fn aggregate(buffer: &mut EventSequences, ep: EventSequences, cap: usize) {
    let start = buffer.rows();
    let (Some(b), Some(e)) = (buffer.sim.as_mut(), ep.sim) else { return };
    let n = e.action.len() / 4;
    if n == 0 {
        return;
    }
    buffer.events.extend(ep.events);
    b.obs.extend(e.obs);
    b.action.extend(e.action);
    buffer.episodes.push(start..start + n);
    while buffer.rows() > cap && buffer.episodes.len() > 1 {
        let first = buffer.episodes.remove(0);
        let (len, stack) = (first.len(), buffer.stack_len());
        buffer.events.drain(..len * stack);
        let b = buffer.sim.as_mut().expect("labelled");
        b.obs.drain(..len * b.obs_dim);
        b.action.drain(..len * 4);
        for e in &mut buffer.episodes {
            *e = e.start - len..e.end - len;
        }
    }
}

/// What [`train`] produced.
#[derive(Debug)]
pub struct DaggerOutcome {
    /// The trained event student.
    pub student: Student,
    /// Wall time of the stage (over resumes), s.
    pub wall_s: f64,
    /// Environment steps flown (each one rendered).
    pub env_steps: u64,
    /// This process's wall time per phase: `lead-in`, `rollout`, `render` (events, each episode's
    /// first frame included), `update`, `files` (log line, checkpoint, and at the end the student and
    /// the curve).
    pub phases: Phases,
}

/// The trained student's file in a DAgger output directory.
pub fn student_path(dir: &Path) -> PathBuf {
    dir.join("student.safetensors")
}

/// The resume checkpoint's file in a DAgger output directory.
pub fn last_path(dir: &Path) -> PathBuf {
    dir.join("last.safetensors")
}

/// Adds the aggregated rows (event stacks, observations, teacher labels, episode ranges) to `c`.
fn put_buffer(c: &mut Checkpoint, buffer: &EventSequences) {
    let labels = buffer.sim.as_ref().expect("labelled");
    c.put_u16("buffer.events", buffer.events.clone());
    c.put_f32("buffer.obs", vec![labels.obs.len()], labels.obs.clone());
    c.put_f32("buffer.action", vec![labels.action.len()], labels.action.clone());
    let ranges = buffer.episodes.iter().flat_map(|e| [e.start as f64, e.end as f64]).collect();
    c.put_f64("buffer.episodes", ranges);
}

/// Restores the aggregated rows of `c` (read from `path`) into `buffer` (empty, shaped as the student's).
fn take_buffer(c: &Checkpoint, path: &Path, buffer: &mut EventSequences) -> Result<(), LearnError> {
    buffer.events = c.u16s("buffer.events")?;
    let stack_len = buffer.stack_len();
    let labels = buffer.sim.as_mut().expect("labelled");
    labels.obs = c.f32s("buffer.obs")?;
    labels.action = c.f32s("buffer.action")?;
    let ranges = c.f64s("buffer.episodes")?;
    buffer.episodes = ranges.chunks_exact(2).map(|r| r[0] as usize..r[1] as usize).collect();
    let rows = buffer.episodes.last().map_or(0, |e| e.end);
    let consistent = buffer.events.len() == rows * stack_len
        && labels.obs.len() == rows * labels.obs_dim
        && labels.action.len() == rows * 4;
    if !consistent {
        return Err(LearnError::Checkpoint {
            path: path.to_path_buf(),
            why: format!("the aggregated rows do not match their {rows} episode rows"),
        });
    }
    Ok(())
}

/// Runs a DAgger baseline from `start` with the budget of `online` (rounds, envs, steps, updates,
/// sampling, learning rate) and the windows of `cfg`, writing into `dir`. `offline_student` gives
/// the initial weights ([`Start::Offline`]) or only the observation normalisation ([`Start::Scratch`]).
/// With `resume`, continues from `last.safetensors` when there is one.
#[allow(clippy::too_many_arguments)]
pub fn train(
    model: &EnvModel,
    teacher: &TeacherPolicy,
    offline_student: &Path,
    start: Start,
    online: &OnlineConfig,
    cfg: &DaggerConfig,
    seed: u64,
    dir: &Path,
    resume: bool,
    on_round: &mut dyn FnMut(&RoundRow),
) -> Result<DaggerOutcome, LearnError> {
    online.validate()?;
    cfg.validate()?;
    teacher.check_obs_dim(model.obs_dim())?;
    std::fs::create_dir_all(dir).map_err(|source| LearnError::Io { path: dir.to_path_buf(), source })?;
    let last = last_path(dir);
    let resumed = if resume && last.exists() { Some(Checkpoint::load(&last)?) } else { None };
    let student = match (&resumed, start) {
        (Some(c), _) => Student::from_checkpoint(c, &last, Device::Cpu)?,
        (None, Start::Offline) => Student::load(offline_student, Device::Cpu)?,
        (None, Start::Scratch) => {
            let offline = Student::load(offline_student, Device::Cpu)?;
            Student::new(&offline.cfg, offline.shapes, offline.obs_norm, offline.scales, seed, Device::Cpu)?
        }
    };
    if student.shapes.events_hwc != crate::dataset::shapes_of(model).events_hwc {
        return Err(LearnError::Data {
            path: offline_student.to_path_buf(),
            why: "the student's event stacks differ from the camera's".into(),
        });
    }
    let params: Vec<(String, Tensor)> = student
        .nets
        .vs
        .variables()
        .into_iter()
        .filter(|(n, t)| t.requires_grad() && (n.starts_with("encoder.") || n.starts_with("decoder.")))
        .collect();
    let mut adam = Adam::new(params, 1e-8);
    let update_cfg = OfflineConfig {
        batch_sequences: cfg.batch_sequences,
        bptt_steps: cfg.bptt_steps,
        burn_in_steps: cfg.burn_in_steps,
        max_grad_norm: online.max_grad_norm,
        weights: LossWeights { bc: 1.0, aux_sim: 0.0, aux_real: 0.0, feature: 0.0, approx_action: 0.0 },
        ..OfflineConfig::default()
    };
    let obs_dim = model.obs_dim();
    let empty = EventSequences {
        hwc: student.shapes.events_hwc,
        band_len: student.shapes.band_len,
        sim: Some(SimLabels { obs_dim, ..Default::default() }),
        ..Default::default()
    };
    let mut buffer = empty.clone();
    let files_log = dir.join("log.csv");
    let at = match &resumed {
        Some(c) => {
            let at = RoundState::restore(c, &last, &mut adam)?;
            take_buffer(c, &last, &mut buffer)?;
            crate::curve::truncate(&files_log, at.round)?;
            tracing::info!(round = at.round, "resuming from {}", last.display());
            at
        }
        None => {
            let _ = std::fs::remove_file(&files_log);
            RoundState::default()
        }
    };
    drop(resumed);
    let RoundState { round: first_round, mut env_steps, action_mse_ema: mut ema, wall_s: wall_offset_s } = at;
    let mut log = crate::curve::open_log(&files_log, crate::online::CSV_HEADER)?;
    let t0 = Instant::now();
    let mut laps = Laps::from(t0);
    let mut teacher = teacher.clone();
    let dev = student.nets.vs.device();
    let mut saved = Instant::now();
    for round in first_round..online.rounds {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(round as u64);
        let share = online.sampling.share(ema);
        let lead_in = online.lead_in_max_steps;
        let mut lanes = (0..online.n_envs)
            .map(|_| Lane::new(model, &mut teacher, lead_in, &mut rng, &empty, &mut laps))
            .collect::<Result<Vec<_>, _>>()?;
        let mut state = student.nets.encoder.initial_state();
        let (mut diff_sum, mut finished, mut successes, mut crashes) = (0.0f64, 0usize, 0usize, 0usize);
        let mut substeps: Vec<QuadState<f64>> = Vec::new();
        for _ in 0..online.rollout_steps {
            let keep: Vec<f32> = lanes.iter().map(|l| f32::from(u8::from(!l.starts_episode))).collect();
            state.reset_lanes(&Tensor::from_slice(&keep));
            let stacks = EventSequences {
                hwc: empty.hwc,
                events: lanes.iter().flat_map(|l| l.counts.iter().copied()).collect(),
                ..Default::default()
            };
            let rows: Vec<Option<usize>> = (0..lanes.len()).map(Some).collect();
            let obs: Vec<f32> = lanes.iter().flat_map(|l| l.env.observation().iter().copied()).collect();
            let student_actions = tch::no_grad(|| {
                let x = stacks.event_batch(&rows, student.cfg.event_clip, dev);
                let h = student.nets.encoder.forward_t(&x, &mut state, false);
                crate::mlp::tensor_to_vec(&student.nets.decoder.forward(&h, &student.obs_tensor(obs.clone())))
            });
            for (e, lane) in lanes.iter_mut().enumerate() {
                let row = &obs[e * obs_dim..(e + 1) * obs_dim];
                let a_t = teacher.action(row);
                let a_s: [f32; 4] = core::array::from_fn(|k| student_actions[e * 4 + k]);
                diff_sum += a_t.iter().zip(&a_s).map(|(t, s)| f64::from(t - s).powi(2)).sum::<f64>() / 4.0;
                lane.rows.events.extend_from_slice(&lane.counts);
                let labels = lane.rows.sim.as_mut().expect("labelled");
                labels.obs.extend_from_slice(row);
                labels.action.extend_from_slice(&a_t);
                let executed = if rng.random_bool(share) { a_s } else { a_t };
                let before = *lane.env.quad();
                substeps.clear();
                let out = lane.env.step_recording(executed, &mut substeps)?;
                if out.done.is_some() {
                    let stats = lane.env.state().stats;
                    finished += 1;
                    successes += usize::from(stats.success(model.cfg.task.success_distance_m));
                    crashes += usize::from(stats.done.is_some_and(evpilot_sim::DoneReason::is_crash));
                    let ep = std::mem::replace(&mut lane.rows, empty.clone());
                    aggregate(&mut buffer, ep, cfg.buffer_rows);
                    laps.lap("rollout");
                    *lane = Lane::new(model, &mut teacher, lead_in, &mut rng, &empty, &mut laps)?;
                } else {
                    laps.lap("rollout");
                    lane.cam.step(&before, &substeps, &mut lane.counts)?;
                    laps.lap("render");
                    lane.starts_episode = false;
                }
            }
        }
        for lane in lanes {
            aggregate(&mut buffer, lane.rows, cfg.buffer_rows);
        }
        env_steps += (online.n_envs * online.rollout_steps) as u64;
        let action_mse = diff_sum / (online.n_envs * online.rollout_steps) as f64;
        let new_ema =
            ema.map_or(action_mse, |e: f64| (1.0 - online.sampling.ema) * e + online.sampling.ema * action_mse);
        ema = Some(new_ema);
        laps.lap("rollout");
        let mut loss_sum = 0.0;
        // A window's labelled rows lie in one episode (its burn-in may begin before it).
        let trainable = buffer.episodes.iter().any(|e| e.len() >= cfg.bptt_steps);
        for _ in 0..online.updates_per_round {
            if !trainable {
                break;
            }
            let [bc, ..] =
                crate::offline::sim_update(&student, &mut adam, &buffer, &update_cfg, &mut rng, online.lr.lr(round))?;
            loss_sum += bc;
        }
        laps.lap("update");
        let row = RoundRow {
            round,
            share,
            action_mse,
            action_mse_ema: new_ema,
            online_loss: loss_sum / online.updates_per_round as f64,
            align_loss: 0.0,
            episodes: finished,
            success_rate: successes as f64 / finished.max(1) as f64,
            crash_rate: crashes as f64 / finished.max(1) as f64,
            env_steps,
            wall_s: wall_offset_s + t0.elapsed().as_secs_f64(),
        };
        if !row.online_loss.is_finite() {
            return Err(LearnError::Diverged { update: round, what: "the DAgger loss" });
        }
        crate::curve::log_line(&mut log, &files_log, &row.csv())?;
        on_round(&row);
        if checkpoint_due(round + 1, online.rounds, saved) {
            let at = RoundState { round: round + 1, env_steps, action_mse_ema: ema, wall_s: row.wall_s };
            let mut c = at.checkpoint(&student, &adam);
            put_buffer(&mut c, &buffer);
            c.save(&last)?;
            saved = Instant::now();
        }
        laps.lap("files");
    }
    let path = student_path(dir);
    student.checkpoint().save(&path)?;
    crate::curve::plot_columns(
        &files_log,
        &dir.join("curve.svg"),
        "DAgger with online rendering",
        &[("action MSE / BC loss", &["action_mse", "action_mse_ema", "online_loss"])],
    )?;
    laps.lap("files");
    Ok(DaggerOutcome { student, wall_s: wall_offset_s + t0.elapsed().as_secs_f64(), env_steps, phases: laps.phases() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::Checkpoint;
    use crate::dataset::tests::tiny;
    use crate::online::Sampling;
    use crate::sgdr::Schedule;
    use crate::student_model::{MapScales, StudentShapes};

    fn episode(first: u16, n: usize) -> EventSequences {
        let mut e = EventSequences {
            hwc: [1, 1, 2],
            sim: Some(SimLabels { obs_dim: 1, ..Default::default() }),
            ..Default::default()
        };
        for k in 0..n {
            e.events.extend([first + k as u16, 0]);
            let l = e.sim.as_mut().unwrap();
            l.obs.push(f32::from(first) + k as f32);
            l.action.extend([0.0; 4]);
        }
        e
    }

    #[test]
    fn the_aggregated_data_drops_whole_oldest_episodes() {
        let mut buffer = episode(0, 0);
        aggregate(&mut buffer, episode(0, 3), 6);
        aggregate(&mut buffer, episode(10, 2), 6);
        aggregate(&mut buffer, episode(20, 4), 6);
        assert_eq!(buffer.episodes, [0..2, 2..6], "the first episode went, ranges shifted");
        assert_eq!(buffer.sim.as_ref().unwrap().obs, [10.0, 11.0, 20.0, 21.0, 22.0, 23.0]);
        assert_eq!(buffer.events[..2], [10, 0]);
    }

    const DAGGER: DaggerConfig = DaggerConfig { batch_sequences: 2, bptt_steps: 2, burn_in_steps: 1, buffer_rows: 100 };

    /// A tiny offline student saved in a fresh directory `evpilot-dagger-<what>-<pid>`.
    fn offline_student(what: &str) -> (PathBuf, PathBuf) {
        let dir = std::env::temp_dir().join(format!("evpilot-dagger-{what}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cfg = crate::student::tiny_config();
        let shapes = StudentShapes { events_hwc: [12, 16, 2], obs_dim: 33, band_len: 24, distance_bins: 10 };
        let norm = Student::fit_obs_norm(&[0.0; 33], 33);
        let s = Student::new(&cfg, shapes, norm, MapScales { band_m: 10.0, distance_m: 10.0 }, 1, Device::Cpu).unwrap();
        let offline = dir.join("offline.safetensors");
        s.checkpoint().save(&offline).unwrap();
        (dir, offline)
    }

    /// A tiny online budget of `rounds` rounds.
    fn budget(rounds: usize) -> OnlineConfig {
        OnlineConfig {
            rounds,
            n_envs: 2,
            rollout_steps: 8,
            lead_in_max_steps: 5,
            updates_per_round: 2,
            lr: Schedule::Constant { lr: 1e-2 },
            sampling: Sampling { share_min: 0.5, ..Sampling::default() },
            ..OnlineConfig::default()
        }
    }

    #[test]
    fn bc_dagger_renders_every_step_and_trains_the_whole_event_student() {
        let (model, teacher, _) = tiny();
        let (dir, offline) = offline_student("bc");
        let frames = evpilot_sim::render::frames_rendered();
        let mut rows = Vec::new();
        let out = train(
            &model,
            &teacher,
            &offline,
            Start::Offline,
            &budget(2),
            &DAGGER,
            3,
            &dir.join("d"),
            false,
            &mut |r| rows.push(*r),
        )
        .unwrap();
        assert_eq!(out.env_steps, 32);
        // Two frames per rendered step (frames_per_step = 2) and one per camera start, at least.
        assert!(evpilot_sim::render::frames_rendered() - frames >= 2 * 28, "events were rendered online");
        assert!(rows.iter().all(|r| r.online_loss > 0.0), "{rows:?}");
        let before = Checkpoint::load(&offline).unwrap().tensors;
        let after = Checkpoint::load(&student_path(&dir.join("d"))).unwrap().tensors;
        let changed = |prefix: &str| before.iter().any(|(k, v)| k.starts_with(prefix) && after.get(k) != Some(v));
        assert!(changed("encoder.") && changed("decoder."), "F_S and A both train");
        assert!(!changed("approx.") && !changed("aux_"), "nothing else does");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn resuming_is_exact() {
        let (model, teacher, _) = tiny();
        let (dir, offline) = offline_student("resume");
        let run = |rounds, out: &str, resume| {
            let mut rows = Vec::new();
            let online = budget(rounds);
            let d = dir.join(out);
            train(&model, &teacher, &offline, Start::Scratch, &online, &DAGGER, 3, &d, resume, &mut |r| rows.push(*r))
                .unwrap();
            (rows, Checkpoint::load(&student_path(&d)).unwrap().tensors)
        };
        let (straight, straight_student) = run(3, "straight", false);
        run(2, "resumed", false);
        let (rows, resumed_student) = run(3, "resumed", true);
        assert_eq!(rows.iter().map(|r| r.round).collect::<Vec<_>>(), [2], "only the third round was flown");
        let timeless = |r: &RoundRow| RoundRow { wall_s: 0.0, ..*r };
        assert_eq!(timeless(&rows[0]), timeless(&straight[2]), "the third round repeats");
        assert!(resumed_student == straight_student, "2 rounds + 1 resumed = 3 straight, bit for bit");
        let log = std::fs::read_to_string(dir.join("resumed/log.csv")).unwrap();
        assert_eq!(log.lines().count(), 4, "header + 3 rounds:\n{log}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
