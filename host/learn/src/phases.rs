//! Where a training loop's wall time went: seconds per named phase (lead-ins, rollouts, rendering,
//! updates, files), timed as consecutive laps, for the stage's summary and the report.

use std::time::Instant;

use serde::{Deserialize, Serialize};

/// Seconds per phase, in the order the phases were first timed.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Phases(pub Vec<(String, f64)>);

impl Phases {
    /// The sum over all phases, s.
    pub fn total_s(&self) -> f64 {
        self.0.iter().map(|(_, s)| s).sum()
    }

    /// One line such as `lead-in 0.25 s (8 %), update 2.93 s (81 %)` (empty when nothing was timed).
    pub fn line(&self) -> String {
        let total_s = self.total_s().max(f64::MIN_POSITIVE);
        let parts: Vec<String> =
            self.0.iter().map(|(name, s)| format!("{name} {s:.2} s ({:.0} %)", 100.0 * s / total_s)).collect();
        parts.join(", ")
    }
}

/// A running lap timer: the time of each lap, since the previous one (or the start), goes to the
/// phase the lap names, so the phases add up to the whole interval.
#[derive(Debug)]
pub struct Laps {
    phases: Phases,
    mark: Instant,
}

impl Laps {
    /// Starts timing at `start`.
    pub fn from(start: Instant) -> Self {
        Self { phases: Phases::default(), mark: start }
    }

    /// Ends the current lap, adding its time to `phase`.
    pub fn lap(&mut self, phase: &str) {
        let now = Instant::now();
        let s = (now - self.mark).as_secs_f64();
        self.mark = now;
        match self.phases.0.iter_mut().find(|(name, _)| name == phase) {
            Some((_, total_s)) => *total_s += s,
            None => self.phases.0.push((phase.to_owned(), s)),
        }
    }

    /// The phases timed so far.
    pub fn phases(self) -> Phases {
        self.phases
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn laps_add_up_per_phase_in_first_use_order() {
        let t0 = Instant::now();
        let mut laps = Laps::from(t0);
        for _ in 0..3 {
            std::thread::sleep(Duration::from_millis(2));
            laps.lap("update");
            laps.lap("files");
        }
        laps.lap("update");
        let end = laps.mark;
        let p = laps.phases();
        let names: Vec<&str> = p.0.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["update", "files"]);
        assert!(p.0[0].1 >= 0.006, "{p:?}");
        // Consecutive laps cover the whole interval, nothing counted twice.
        assert!((p.total_s() - (end - t0).as_secs_f64()).abs() < 1e-9, "{p:?}");
        assert!(p.line().starts_with("update ") && p.line().contains(" %), files "), "{}", p.line());
        assert_eq!(Phases::default().line(), "");
    }
}
