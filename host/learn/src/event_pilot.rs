//! The event student in closed loop with online rendering (the BC event student's evaluation): at
//! every control step the event camera renders the step just flown, the encoder advances its ConvGRU
//! state on the new event stack, and the shared decoder turns h_S and the vector inputs into the next
//! action. The first step sees an empty stack, as the dataset's first row does.

use evpilot_sim::events::camera_rig::EventCamera;
use evpilot_sim::trajectory::Sample;
use evpilot_sim::{Env, EnvModel, Scenario};
use tch::Tensor;
use tch::nn::Module;

use std::path::Path;

use crate::checkpoint::Checkpoint;
use crate::dataset::shapes_of;
use crate::error::LearnError;
use crate::eval::{self, EvalCase, EvalReport, Flown};
use crate::student::EncoderState;
use crate::student_model::Student;

/// An event student with its recurrent state.
#[derive(Debug)]
pub struct EventPilot {
    student: Student,
    state: EncoderState,
    /// Sum over the steps since the last reset of mean |h_S − F̂_S(o)|, and the steps.
    gap_sum: f64,
    gap_steps: u32,
}

impl EventPilot {
    /// A pilot with a fresh recurrent state.
    pub fn new(student: Student) -> Self {
        let state = student.nets.encoder.initial_state();
        Self { student, state, gap_sum: 0.0, gap_steps: 0 }
    }

    /// A pilot on the CPU for the student checkpoint at `path`.
    pub fn load(path: &Path) -> Result<Self, LearnError> {
        Ok(Self::new(Student::load(path, tch::Device::Cpu)?))
    }

    /// The student it flies.
    pub fn student(&self) -> &Student {
        &self.student
    }

    /// Forgets the recurrent state and the feature gap (a new flight).
    pub fn reset(&mut self) {
        self.state = self.student.nets.encoder.initial_state();
        (self.gap_sum, self.gap_steps) = (0.0, 0);
    }

    /// Mean over the steps since the last reset of the mean absolute difference between the
    /// encoder's features h_S and the approximate student's F̂_S(o) (`None` before the first step).
    pub fn feature_gap_l1(&self) -> Option<f64> {
        (self.gap_steps > 0).then(|| self.gap_sum / f64::from(self.gap_steps))
    }

    /// The action for the event stack `counts` (`H × W × C`) of the last control window and the
    /// current observation `obs`.
    pub fn act(&mut self, counts: &[u16], obs: &[f32]) -> [f32; 4] {
        let [h, w, c] = self.student.shapes.events_hwc.map(|v| v as i64);
        let clip = self.student.cfg.event_clip;
        let x: Vec<f32> = counts.iter().map(|&n| crate::student::event_input(n, clip)).collect();
        let dev = self.student.nets.vs.device();
        let x = Tensor::from_slice(&x).view([1, h, w, c]).permute([0, 3, 1, 2]).to_device(dev);
        let obs = self.student.obs_tensor(obs.to_vec());
        let (a, gap) = tch::no_grad(|| {
            let feat = self.student.nets.encoder.forward_t(&x, &mut self.state, false);
            let gap = (&feat - self.student.nets.approx.forward(&obs)).abs().mean(tch::Kind::Float);
            (self.student.nets.decoder.forward(&feat, &obs), gap.double_value(&[]))
        });
        self.gap_sum += gap;
        self.gap_steps += 1;
        let v = crate::mlp::tensor_to_vec(&a);
        core::array::from_fn(|k| v[k])
    }
}

/// Flies `pilot` through `scenario` with an event camera seeded by `camera_seed` until the episode
/// ends; returns the samples (start included), the episode statistics and the feature gap.
pub fn fly(
    model: &EnvModel,
    pilot: &mut EventPilot,
    scenario: Scenario,
    camera_seed: u64,
) -> Result<Flown, LearnError> {
    let hwc = shapes_of(model).events_hwc;
    if hwc != pilot.student.shapes.events_hwc {
        return Err(LearnError::Data {
            path: "<[sim.camera]>".into(),
            why: format!(
                "the camera gives {hwc:?} (H, W, C) event stacks, the student was trained on {:?}",
                pilot.student.shapes.events_hwc
            ),
        });
    }
    pilot.reset();
    let dt = model.quad.control_dt_s;
    let mut env = Env::new(model.clone(), scenario);
    let mut cam = EventCamera::new(&model.cfg.camera, dt, &env.state().scenario.forest, env.quad(), camera_seed)?;
    let mut counts = vec![0u16; hwc.iter().product()];
    let mut substeps = Vec::new();
    let mut samples = vec![Sample::of(0.0, env.quad(), env.state().prev_action, 0.0)];
    loop {
        let action = pilot.act(&counts, env.observation());
        let before = *env.quad();
        substeps.clear();
        let out = env.step_recording(action, &mut substeps)?;
        samples.push(Sample::of(env.time_s(), env.quad(), action, out.reward));
        if out.done.is_some() {
            return Ok(Flown { samples, stats: env.state().stats, feature_gap_l1: pilot.feature_gap_l1() });
        }
        cam.step(&before, &substeps, &mut counts)?;
    }
}

/// Evaluates the student checkpoint at `path` on `cases` with online rendering (each case's camera
/// seeded by the case seed), as [`eval::evaluate_with`] does.
pub fn evaluate_student(
    model: &EnvModel,
    label: &str,
    cases: &[EvalCase],
    path: &Path,
    out_dir: Option<&Path>,
    on_done: &(dyn Fn() + Sync),
) -> Result<EvalReport, LearnError> {
    let ckpt = Checkpoint::load(path)?;
    // Tensors are not `Sync`: every parallel flight builds its own networks from the checkpoint.
    let fly_case = |case: &EvalCase, scenario: Scenario| {
        let mut pilot = EventPilot::new(Student::from_checkpoint(&ckpt, path, tch::Device::Cpu)?);
        fly(model, &mut pilot, scenario, case.seed)
    };
    eval::evaluate_with(model, label, cases, &fly_case, out_dir, on_done)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::tests::{tiny, tmp};
    use crate::dataset::{Dataset, generate};
    use crate::sequences::EventSequences;
    use crate::student_model::{MapScales, StudentShapes};
    use tch::Device;

    #[test]
    fn the_pilot_acts_as_the_batched_training_path_and_flies_a_test_forest() {
        let (model, teacher, cfg) = tiny();
        let dir = tmp("pilot");
        generate(&model, &teacher, &cfg, Default::default(), 4, "h", &dir, &|_| ()).unwrap();
        let ds = Dataset::open(&dir).unwrap();
        let seqs = EventSequences::from_dataset(&ds, &[0, 1, 2], true).unwrap();
        let labels = seqs.sim.as_ref().unwrap();
        let student_cfg = crate::student::tiny_config();
        let shapes = StudentShapes { events_hwc: seqs.hwc, obs_dim: 33, band_len: seqs.band_len, distance_bins: 10 };
        let scales = MapScales { band_m: 10.0, distance_m: 10.0 };
        let norm = Student::fit_obs_norm(&labels.obs, 33);
        let make = || Student::new(&student_cfg, shapes.clone(), norm.clone(), scales, 2, Device::Cpu).unwrap();
        // Batched path: walk the episodes in two lanes, then decode every row.
        let student = make();
        let h = crate::offline::precompute_features(&student, &seqs, 2).unwrap();
        let batched = tch::no_grad(|| {
            let h = Tensor::from_slice(&h).view([seqs.rows() as i64, 8]);
            student.nets.decoder.forward(&h, &student.obs_tensor(labels.obs.clone()))
        });
        let batched = crate::mlp::tensor_to_vec(&batched);
        let approx = tch::no_grad(|| student.nets.approx.forward(&student.obs_tensor(labels.obs.clone())));
        let approx = crate::mlp::tensor_to_vec(&approx);
        // The pilot, one row at a time, reset at every episode start; its feature gap is the mean
        // over the episode's rows so far of the batched features' mean |h_S − F̂_S(o)|.
        let mut pilot = EventPilot::new(make());
        let n = seqs.stack_len();
        let mut gaps = Vec::new();
        for r in 0..seqs.rows() {
            if seqs.starts_episode(r) {
                pilot.reset();
                gaps.clear();
                assert_eq!(pilot.feature_gap_l1(), None);
            }
            let a = pilot.act(&seqs.events[r * n..(r + 1) * n], &labels.obs[r * 33..(r + 1) * 33]);
            for k in 0..4 {
                assert!((a[k] - batched[r * 4 + k]).abs() < 1e-5, "row {r}: {a:?} vs {:?}", &batched[r * 4..r * 4 + 4]);
            }
            let row = r * 8..(r + 1) * 8;
            gaps.push(h[row.clone()].iter().zip(&approx[row]).map(|(h, g)| f64::from(h - g).abs()).sum::<f64>() / 8.0);
            let expected = gaps.iter().sum::<f64>() / gaps.len() as f64;
            let gap = pilot.feature_gap_l1().unwrap();
            assert!(expected > 0.0 && (gap - expected).abs() < 1e-5, "row {r}: gap {gap} vs {expected}");
        }
        let case = &crate::eval::paper_cases()[0];
        let Flown { samples, stats, feature_gap_l1 } = fly(&model, &mut pilot, case.scenario(&model), 1).unwrap();
        assert_eq!(samples.len(), stats.steps as usize + 1, "one sample per step and the start");
        assert!(stats.done.is_some());
        assert!(feature_gap_l1.is_some_and(|g| g.is_finite() && g > 0.0), "{feature_gap_l1:?}");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
