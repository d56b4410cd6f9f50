//! The approximate student in closed loop (`evpilot eval --approximate`): A(F̂_S(o), o) flown in the
//! state-only simulator, the policy the online stage rolls out and trains. No event is rendered: the
//! state observation stands in for the event stream, as in the online stage. Flying a student both
//! ways separates what the online stage learnt in its own world from what carries over to events.

use std::path::Path;

use evpilot_sim::{Env, EnvModel, Policy, Scenario};

use crate::checkpoint::Checkpoint;
use crate::error::LearnError;
use crate::eval::{self, EvalCase, EvalReport};
use crate::student_model::Student;

/// A student flown through its approximate student F̂_S (stateless: F̂_S and A are feed-forward).
#[derive(Debug)]
pub struct ApproximatePilot {
    student: Student,
}

impl ApproximatePilot {
    /// The pilot of `student`, for a simulator whose observations have `obs_dim` values.
    pub fn new(student: Student, obs_dim: usize) -> Result<Self, LearnError> {
        if student.shapes.obs_dim != obs_dim {
            return Err(LearnError::ObservationSize { policy: student.shapes.obs_dim, env: obs_dim });
        }
        Ok(Self { student })
    }
}

impl Policy for ApproximatePilot {
    /// Nothing to forget: F̂_S replaces the recurrent encoder.
    fn reset(&mut self) {}

    fn act(&mut self, env: &Env) -> [f32; 4] {
        let a = self.student.approximate_actions(env.observation().to_vec());
        core::array::from_fn(|k| a[k])
    }
}

/// Evaluates the student checkpoint at `path` through its approximate student on `cases`, as
/// [`eval::evaluate_with`] does; the config's camera is never used.
pub fn evaluate_approximate(
    model: &EnvModel,
    label: &str,
    cases: &[EvalCase],
    path: &Path,
    out_dir: Option<&Path>,
    on_done: &(dyn Fn() + Sync),
) -> Result<EvalReport, LearnError> {
    let ckpt = Checkpoint::load(path)?;
    ApproximatePilot::new(Student::from_checkpoint(&ckpt, path, tch::Device::Cpu)?, model.obs_dim())?;
    // Tensors are not `Sync`: every parallel flight builds its own networks from the checkpoint.
    let fly_case = |_: &EvalCase, scenario: Scenario| {
        let mut pilot =
            ApproximatePilot::new(Student::from_checkpoint(&ckpt, path, tch::Device::Cpu)?, model.obs_dim())?;
        let mut env = Env::new(model.clone(), scenario);
        let samples = env.fly(&mut pilot)?;
        Ok((samples, env.state().stats).into())
    };
    eval::evaluate_with(model, label, cases, &fly_case, out_dir, on_done)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::tests::{tiny, tmp};
    use crate::student_model::{MapScales, StudentShapes};

    fn tiny_student(obs_dim: usize, events_hwc: [usize; 3], seed: u64) -> Student {
        let shapes = StudentShapes { events_hwc, obs_dim, band_len: 12, distance_bins: 10 };
        let norm = crate::normalize::RunningNorm::new(obs_dim, 10.0);
        let scales = MapScales { band_m: 10.0, distance_m: 10.0 };
        Student::new(&crate::student::tiny_config(), shapes, norm, scales, seed, tch::Device::Cpu).unwrap()
    }

    #[test]
    fn the_pilot_acts_row_by_row_as_the_online_stage_acts_in_batch_and_flies_a_test_forest() {
        let (model, _, _) = tiny();
        let obs_dim = model.obs_dim();
        let student = tiny_student(obs_dim, camera_hwc(&model), 3);
        let case = &eval::paper_cases()[0];
        let mut env = Env::new(model.clone(), case.scenario(&model));
        let mut rows = Vec::new();
        for _ in 0..5 {
            rows.extend_from_slice(env.observation());
            env.step([0.2, 0.0, 0.0, 0.0]).unwrap();
        }
        let batched = student.approximate_actions(rows.clone());
        let mut pilot = ApproximatePilot::new(student, obs_dim).unwrap();
        let mut env = Env::new(model.clone(), case.scenario(&model));
        for r in 0..5 {
            assert_eq!(env.observation(), &rows[r * obs_dim..(r + 1) * obs_dim]);
            let a = pilot.act(&env);
            for k in 0..4 {
                assert!((a[k] - batched[r * 4 + k]).abs() < 1e-5, "row {r}: {a:?} vs {:?}", &batched[r * 4..r * 4 + 4]);
            }
            env.step([0.2, 0.0, 0.0, 0.0]).unwrap();
        }
        pilot.reset();
        let mut env = Env::new(model.clone(), case.scenario(&model));
        let samples = env.fly(&mut pilot).unwrap();
        assert_eq!(samples.len(), env.state().stats.steps as usize + 1, "one sample per step and the start");
        assert!(env.state().stats.done.is_some());
    }

    #[test]
    fn flies_without_the_camera_the_event_evaluation_needs_and_repeats_itself() {
        let (model, _, _) = tiny();
        let dir = tmp("approx-pilot");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("student.safetensors");
        // Built for event stacks the config's camera does not give: the event evaluation refuses it.
        let [h, w, c] = camera_hwc(&model);
        tiny_student(model.obs_dim(), [h + 2, w, c], 4).checkpoint().save(&path).unwrap();
        let cases = &eval::paper_cases()[..2];
        let events = crate::event_pilot::evaluate_student(&model, "s", cases, &path, None, &|| ());
        assert!(matches!(events, Err(LearnError::Data { .. })), "{events:?}");
        let a = evaluate_approximate(&model, "s", cases, &path, None, &|| ()).unwrap();
        let b = evaluate_approximate(&model, "s", cases, &path, None, &|| ()).unwrap();
        assert_eq!(a.runs.len(), 2);
        assert_eq!(serde_json::to_string(&a).unwrap(), serde_json::to_string(&b).unwrap());
        let mut sim = model.cfg.clone();
        sim.sensor.n_bins = 8;
        let other = EnvModel::new(sim).unwrap();
        let wrong = evaluate_approximate(&other, "s", cases, &path, None, &|| ());
        assert!(matches!(wrong, Err(LearnError::ObservationSize { .. })), "{wrong:?}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    fn camera_hwc(model: &EnvModel) -> [usize; 3] {
        crate::dataset::shapes_of(model).events_hwc
    }
}
