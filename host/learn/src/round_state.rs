//! The round-boundary resume point of the online stages (approximate IL, [`crate::online`], and the
//! DAgger baselines, [`crate::dagger`]): the student, Adam's moments and the counters a resumed run
//! continues from, in one checkpoint to which each stage adds its aggregated data. Every round draws
//! its randomness from (seed, round), so a run resumed at a round boundary repeats the uninterrupted
//! run exactly. A stage writes its resume point after its last round and otherwise after the first
//! round that ends [`CHECKPOINT_EVERY_S`] after the previous one ([`checkpoint_due`]).

use std::path::Path;
use std::time::Instant;

use crate::adam::Adam;
use crate::checkpoint::Checkpoint;
use crate::error::LearnError;
use crate::student_model::Student;

/// Least wall time between two resume checkpoints of an online stage, s. A DAgger baseline's holds
/// the aggregated event stacks (503 MB at the quick preset's 20,000 rows, about 3 s to write on the
/// development VM), so one per round would add a sixth to the baseline's time, and one per round of
/// approximate IL (8 MB of rows) took 1.8 s of its 10 s; a stopped run loses at most this and a round.
pub const CHECKPOINT_EVERY_S: f64 = 300.0;

/// Whether a stage writes its resume checkpoint after `rounds_done` of `rounds`, the previous one
/// having been written (or the stage started) at `saved`.
pub fn checkpoint_due(rounds_done: usize, rounds: usize, saved: Instant) -> bool {
    rounds_done == rounds || saved.elapsed().as_secs_f64() >= CHECKPOINT_EVERY_S
}

/// Counters of an online stage at a round boundary.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RoundState {
    /// Rounds done.
    pub round: usize,
    /// Environment steps flown.
    pub env_steps: u64,
    /// Moving average of the teacher–student action difference (`None` before the first round).
    pub action_mse_ema: Option<f64>,
    /// Wall time of the stage so far (over resumes), s.
    pub wall_s: f64,
}

impl RoundState {
    /// The resume checkpoint: `student`'s variables, `adam`'s moments and these counters.
    pub fn checkpoint(&self, student: &Student, adam: &Adam) -> Checkpoint {
        let mut c = student.checkpoint();
        for (name, t) in adam.state() {
            c.put_f32(name, t.size().iter().map(|&s| s as usize).collect(), crate::mlp::tensor_to_vec(&t));
        }
        let counters = [
            ("round", Some(self.round.to_string())),
            ("env_steps", Some(self.env_steps.to_string())),
            ("adam_steps", Some(adam.steps.to_string())),
            ("action_mse_ema", self.action_mse_ema.map(|e| e.to_string())),
            ("wall_s", Some(self.wall_s.to_string())),
        ];
        for (k, v) in counters {
            if let Some(v) = v {
                c.metadata.insert(k.into(), v);
            }
        }
        c
    }

    /// Restores `adam` from `ckpt` (read from `path`, written by [`RoundState::checkpoint`] for the
    /// same trained parameters) and returns the counters.
    pub fn restore(ckpt: &Checkpoint, path: &Path, adam: &mut Adam) -> Result<Self, LearnError> {
        adam.restore(ckpt.meta_parse(path, "adam_steps")?, |n| ckpt.f32s(n))?;
        Ok(Self {
            round: ckpt.meta_parse(path, "round")?,
            env_steps: ckpt.meta_parse(path, "env_steps")?,
            action_mse_ema: ckpt.metadata.get("action_mse_ema").and_then(|v| v.parse().ok()),
            wall_s: ckpt.meta_parse(path, "wall_s")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_checkpoint_is_due_after_the_last_round_or_the_interval() {
        let just_now = Instant::now();
        let long_ago = just_now.checked_sub(Duration::from_secs_f64(CHECKPOINT_EVERY_S + 1.0)).unwrap();
        assert!(!checkpoint_due(3, 60, just_now), "mid-run, just saved");
        assert!(checkpoint_due(60, 60, just_now), "the last round");
        assert!(checkpoint_due(3, 60, long_ago), "the interval passed");
    }
}
