//! Where a training loop's wall time went: seconds per named phase (lead-ins, rollouts, rendering,
//! updates, checkpoints), timed as consecutive laps, for the stage's summary and the report.

use std::time::Instant;

use serde::{Deserialize, Serialize};

/// Seconds per phase, in the order the phases were first timed.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Phases(pub Vec<(String, f64)>);

impl Phases {
    /// Adds the time from `since` until now to `phase` and returns now, the next lap's start.
    pub fn lap(&mut self, phase: &str, since: Instant) -> Instant {
        let now = Instant::now();
        let s = (now - since).as_secs_f64();
        match self.0.iter_mut().find(|(name, _)| name == phase) {
            Some((_, total_s)) => *total_s += s,
            None => self.0.push((phase.to_owned(), s)),
        }
        now
    }

    /// The seconds of `phase` (0 if never timed).
    pub fn get_s(&self, phase: &str) -> f64 {
        self.0.iter().find(|(name, _)| name == phase).map_or(0.0, |(_, s)| *s)
    }

    /// The sum over all phases, s.
    pub fn total_s(&self) -> f64 {
        self.0.iter().map(|(_, s)| s).sum()
    }

    /// One line such as `lead-in 0.25 s (8 %), update 2.93 s (81 %)`.
    pub fn line(&self) -> String {
        let total_s = self.total_s().max(f64::MIN_POSITIVE);
        let parts: Vec<String> =
            self.0.iter().map(|(name, s)| format!("{name} {s:.2} s ({:.0} %)", 100.0 * s / total_s)).collect();
        parts.join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn laps_add_up_per_phase_in_first_use_order() {
        let mut p = Phases::default();
        let t0 = Instant::now();
        let mut mark = t0;
        for _ in 0..3 {
            std::thread::sleep(Duration::from_millis(2));
            mark = p.lap("update", mark);
            mark = p.lap("checkpoint", mark);
        }
        mark = p.lap("update", mark);
        let names: Vec<&str> = p.0.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["update", "checkpoint"]);
        assert!(p.get_s("update") >= 0.006, "{p:?}");
        assert_eq!(p.get_s("render"), 0.0);
        // Consecutive laps cover the whole interval, nothing counted twice.
        assert!((p.total_s() - (mark - t0).as_secs_f64()).abs() < 1e-9, "{p:?}");
        assert!(p.line().starts_with("update ") && p.line().contains(" %), checkpoint "), "{}", p.line());
    }
}
