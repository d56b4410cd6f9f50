//! The exported student as an [`EventPolicy`]: the fixed-point blob run by `evpilot_core::policy`
//! exactly as the companion computer runs it, its vector input taken from the simulator's
//! observation at the indices the student was trained with — except the previous action, which is
//! the blob's own last action, as on the companion (it knows what it commanded, not what the flight
//! controller made of it); the first step takes the observation's (the hover action).

use evpilot_core::ActionScaling;
use evpilot_core::blob::Blob;
use evpilot_core::policy::Policy;

use crate::HilError;
use crate::closed_loop::EventPolicy;

/// The blob's policy step over a caller's arena.
pub struct BlobPilot<'a> {
    policy: Policy<'a>,
    events_q: Vec<i8>,
    vector_obs: Vec<usize>,
    prev_action: Option<[f32; 4]>,
}

impl<'a> BlobPilot<'a> {
    /// A pilot for `blob` over `arena` (`blob.arena_len` bytes); `vector_obs` are the observation
    /// indices of the deployed vector (command ×3, previous action ×4, state …), as many as the blob's
    /// vector input.
    pub fn new(
        blob: Blob<'a>,
        arena: &'a mut [i8],
        scaling: ActionScaling,
        vector_obs: Vec<usize>,
    ) -> Result<Self, HilError> {
        let events = blob.tensor(blob.inputs[0]).map_or(0, |t| t.len as usize);
        let policy = Policy::new(blob, arena, scaling).map_err(|e| HilError::Policy(format!("{e:?}")))?;
        if vector_obs.len() != policy.vector_len() {
            return Err(HilError::Policy(format!(
                "the blob takes {} vector values, {} observation indices given",
                policy.vector_len(),
                vector_obs.len()
            )));
        }
        Ok(Self { policy, events_q: vec![0; events], vector_obs, prev_action: None })
    }
}

impl EventPolicy for BlobPilot<'_> {
    fn reset(&mut self) {
        self.policy.reset();
        self.prev_action = None;
    }

    fn act(&mut self, counts: &[u16], obs: &[f32]) -> Result<[f32; 4], HilError> {
        let v = |k: usize| self.vector_obs.get(k).and_then(|&i| obs.get(i)).copied().unwrap_or(f32::NAN);
        let mut state = [0f32; evpilot_core::policy::MAX_VECTOR];
        let n_state = self.vector_obs.len().saturating_sub(7);
        for (k, s) in state.iter_mut().enumerate().take(n_state) {
            *s = v(7 + k);
        }
        let prev = self.prev_action.unwrap_or([v(3), v(4), v(5), v(6)]);
        let (action, _) = self
            .policy
            .step(counts, &mut self.events_q, [v(0), v(1), v(2)], prev, &state[..n_state])
            .map_err(|e| HilError::Policy(format!("{e:?}")))?;
        self.prev_action = Some(action);
        Ok(action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::fly_msp_events;
    use crate::fc_config::FcSettings;
    use crate::link::LinkFaults;
    use evpilot_sim::observation::{CMD_BODY, PREV_ACTION};
    use evpilot_sim::{EnvModel, SimConfig, testset};

    /// The golden student (random weights): it will not fly well, but every part of the loop runs —
    /// camera, blob, MSP, FC — and the recorded latencies are one per step.
    #[test]
    fn the_golden_blob_flies_through_msp_with_rendered_events() {
        let bytes = include_bytes!("../../firmware/core/tests/golden/tiny-student.evb");
        let blob = Blob::parse(bytes).unwrap();
        let mut arena = vec![0i8; blob.arena_len];
        let events_hwc = blob.tensor(blob.inputs[0]).unwrap().dims;
        // The golden student reads 12×16×4 stacks: a camera downsampled to that size.
        let mut cfg = SimConfig::default();
        cfg.camera.width_px = 48;
        cfg.camera.height_px = 36;
        cfg.camera.downsample = 3;
        cfg.camera.bins = 2;
        let model = EnvModel::new(cfg).unwrap();
        let spec = model.cfg.camera.spec(model.quad.control_dt_s);
        assert_eq!([spec.height(), spec.width(), spec.channels()], events_hwc.map(usize::from)[..3]);
        let state_obs: Vec<usize> = (0..16).map(|i| 12 + i % 10).collect();
        let vector: Vec<usize> =
            (CMD_BODY..CMD_BODY + 3).chain(PREV_ACTION..PREV_ACTION + 4).chain(state_obs).collect();
        let mut pilot = BlobPilot::new(blob.clone(), &mut arena, model.quad.scaling, vector).unwrap();
        let t = testset::test_forests()[0];
        let run = fly_msp_events(
            &model,
            &FcSettings::default(),
            testset::scenario(&model, &t),
            LinkFaults::default(),
            1,
            2,
            &mut pilot,
        )
        .unwrap();
        assert_eq!(run.policy_step_s.len(), run.samples.len(), "one policy step per control step");
        assert!(run.frames_ok as usize >= run.samples.len().saturating_sub(1));
        assert_eq!(run.frames_bad, 0);
        let mut arena2 = vec![0i8; blob.arena_len];
        assert!(BlobPilot::new(blob, &mut arena2, model.quad.scaling, vec![0; 3]).is_err(), "wrong vector length");
    }
}
