//! Where the online stages' episodes begin: a fresh training episode flown by the teacher for a random
//! number of steps first (the lead-in), so that rollouts shorter than an episode still visit every
//! part of it — the cruise among the trees, not only the take-off. Lead-in steps are neither labelled
//! nor rendered and do not count as online steps; they cost a state-simulator step and a teacher
//! evaluation each.

use evpilot_sim::{Env, EnvModel, Scenario};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::error::LearnError;
use crate::teacher::TeacherPolicy;

/// Starts a training episode drawn from `rng` and flies `teacher` for a number of steps drawn
/// uniformly from `0..=max_steps`; when an episode ends during the lead-in, a new one is drawn and the
/// count goes on. `max_steps = 0` gives the episode at its first step.
pub fn start_episode(
    model: &EnvModel,
    teacher: &mut TeacherPolicy,
    max_steps: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Env, LearnError> {
    let mut env = Env::new(model.clone(), Scenario::sample_training(model, rng));
    let steps = if max_steps == 0 { 0 } else { rng.random_range(0..=max_steps) };
    for _ in 0..steps {
        let action = teacher.action(env.observation());
        if env.step(action)?.done.is_some() {
            env.reset(Scenario::sample_training(model, rng));
        }
    }
    Ok(env)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::tests::tiny;
    use rand::SeedableRng;

    #[test]
    fn no_lead_in_is_the_first_step_and_a_lead_in_is_the_teachers_flight() {
        let (model, teacher, _) = tiny();
        let mut t = teacher.clone();
        let at_start = start_episode(&model, &mut t, 0, &mut ChaCha8Rng::seed_from_u64(5)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let fresh = Env::new(model.clone(), Scenario::sample_training(&model, &mut rng));
        assert_eq!((at_start.time_s(), at_start.observation()), (0.0, fresh.observation()));

        // Reference: the same scenario flown by the teacher with `Env::fly`; the lead-in ends on its
        // trajectory (the tiny teacher hovers, so no episode ends within 40 steps).
        let led = start_episode(&model, &mut t, 40, &mut ChaCha8Rng::seed_from_u64(9)).unwrap();
        let scenario = Scenario::sample_training(&model, &mut ChaCha8Rng::seed_from_u64(9));
        let flown = Env::new(model.clone(), scenario).fly(&mut teacher.clone()).unwrap();
        let k = (led.time_s() / model.quad.control_dt_s).round() as usize;
        assert!(k > 0 && k <= 40, "{k} lead-in steps");
        let at_end = evpilot_sim::trajectory::Sample::of(flown[k].t_s, led.quad(), flown[k].action, flown[k].reward);
        assert_eq!(at_end, flown[k]);
    }

    #[test]
    fn lead_ins_spread_the_starts_over_the_episode() {
        let (model, teacher, _) = tiny();
        let mut t = teacher.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let dt_s = model.quad.control_dt_s;
        let steps: Vec<u64> = (0..40)
            .map(|_| (start_episode(&model, &mut t, 100, &mut rng).unwrap().time_s() / dt_s).round() as u64)
            .collect();
        assert!(steps.iter().all(|&s| s <= 100), "{steps:?}");
        assert!(steps.iter().filter(|&&s| s < 50).count() >= 8, "early starts: {steps:?}");
        assert!(steps.iter().filter(|&&s| s >= 50).count() >= 8, "late starts: {steps:?}");
    }
}
