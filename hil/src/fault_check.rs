//! Pass criteria of injected faults. A disruptive fault (a frozen camera, stopped state, event
//! datagrams later than the stale limit, a cut link) must engage a failsafe in time and leave the
//! vehicle inside the box; a harmless one (lost or corrupted bytes, lost datagrams, one period of
//! jitter) must leave the flight to the policy, no failsafe engaged.
//!
//! "In time": within the stale limit (the companion's, for its inputs) or the signal-loss time (the
//! flight controller's, for the link) after the fault's onset, plus two control periods (one for the
//! period the fault starts in, one for the period the age passes the limit in).

use evpilot_core::failsafe::FailsafeConfig;
use evpilot_core::flight_log::{LogRecord, SetpointKind};
use evpilot_sim::DoneReason;
use serde::{Deserialize, Serialize};

use crate::closed_loop::ClosedLoopRun;
use crate::fc::FcMode;
use crate::fc_config::FcSettings;
use crate::link::LinkFaults;
use crate::mav_fc::MavFcMode;
use crate::process::{FcProtocol, ProcessFaults};

/// What a flight's faults should cause.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Expected {
    /// The policy flies on; no failsafe engages.
    Harmless,
    /// The companion's failsafe engages within `within_ms` of `at_ms` (flight time).
    CompanionFailsafe {
        /// Fault onset, ms.
        at_ms: u32,
        /// Allowed delay, ms.
        within_ms: u32,
    },
    /// The flight controller's own failsafe engages within `within_ms` of `at_ms`.
    FcFailsafe {
        /// Fault onset, ms.
        at_ms: u32,
        /// Allowed delay, ms.
        within_ms: u32,
    },
}

/// The verdict on one flight.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Verdict {
    /// What the faults should cause.
    pub expected: Expected,
    /// When a failsafe engaged after the expected fault's onset, ms (`None`: none engaged); for a
    /// harmless fault, when the first one engaged, from the start.
    pub engaged_after_ms: Option<u32>,
    /// The flight ended inside the box (not at a wall or the ceiling).
    pub in_box: bool,
    /// Whether the flight can be judged: a failsafe engaged after the fault's onset, or the flight
    /// lasted past the deadline.
    pub reached: bool,
    /// Whether the criterion holds (for a flight not judged: whether no failsafe engaged).
    pub passed: bool,
}

/// The expectation of the earliest fault among `candidates`; harmless if none.
fn earliest(candidates: impl IntoIterator<Item = Option<Expected>>) -> Expected {
    let onset = |e: &Expected| match *e {
        Expected::CompanionFailsafe { at_ms, .. } | Expected::FcFailsafe { at_ms, .. } => at_ms,
        Expected::Harmless => u32::MAX,
    };
    candidates.into_iter().flatten().min_by_key(onset).unwrap_or(Expected::Harmless)
}

impl Expected {
    /// What the process-level faults `f` should cause over `protocol`, with the companion's default
    /// failsafe (the harness's companion config) and the FC settings `fc`, at `period_ms`.
    pub fn of_process(f: &ProcessFaults, protocol: FcProtocol, fc: &FcSettings, period_ms: u32) -> Self {
        let stale = FailsafeConfig::default();
        let slack = period_ms.saturating_mul(2);
        let companion = |at_ms: u32, limit_ms: u32| Expected::CompanionFailsafe {
            at_ms,
            within_ms: limit_ms.saturating_add(slack),
        };
        let link_loss_ms = match protocol {
            FcProtocol::Msp => fc.rx_loss_ms,
            FcProtocol::Mavlink => fc.offboard_loss_ms,
        };
        // Late events belong to a past window and are rejected: with every period late, the camera
        // is as good as frozen. (Some periods late is jitter; enough of them in a row would trip the
        // failsafe and fail the criterion.)
        let late = f.delay_events.filter(|d| d.prob >= 1.0);
        earliest([
            f.freeze_camera_at_ms.map(|t| companion(t, stale.stale_events_ms)),
            f.stop_state_at_ms.map(|t| companion(t, stale.stale_state_ms)),
            late.map(|d| companion(d.from_ms, stale.stale_events_ms)),
            f.cut_link_at_ms.map(|t| Expected::FcFailsafe { at_ms: t, within_ms: link_loss_ms.saturating_add(slack) }),
        ])
    }

    /// What the in-process link faults `f` should cause with the FC settings `fc`, at `period_ms`.
    pub fn of_link(f: &LinkFaults, fc: &FcSettings, period_ms: u32) -> Self {
        let within_ms = fc.rx_loss_ms.saturating_add(period_ms.saturating_mul(2));
        earliest([f.cut_at_ms.map(|t| Expected::FcFailsafe { at_ms: t, within_ms })])
    }

    /// The verdict on `run` (and, in the process-level loop, the companion's log `records`, the
    /// MAVLink FC's modes, read when `run` has no MSP FC modes, and which steps had their events on
    /// time), at `period_ms`. A failsafe of any kind before the fault's onset fails a disruptive
    /// fault's flight; a harmless fault whose random losses left the camera stale for real expects
    /// the companion's failsafe from then on.
    pub fn judge(
        &self,
        run: &ClosedLoopRun,
        records: &[LogRecord],
        (mav_modes, events_on_time): (&[MavFcMode], &[bool]),
        period_ms: u32,
    ) -> Verdict {
        // Random losses and delays can leave the camera stale for real: a run of steps without an
        // event datagram on time as long as the stale limit calls for the companion's failsafe.
        let stale_ms = FailsafeConfig::default().stale_events_ms;
        let expected = match (*self, stale_run(events_on_time, stale_ms, period_ms)) {
            (Expected::Harmless, Some(start)) => Expected::CompanionFailsafe {
                at_ms: (start as u32).saturating_mul(period_ms),
                within_ms: stale_ms.saturating_add(period_ms.saturating_mul(2)),
            },
            (e, _) => e,
        };
        expected.judge_expected(run, records, mav_modes, period_ms)
    }

    fn judge_expected(
        &self,
        run: &ClosedLoopRun,
        records: &[LogRecord],
        mav_modes: &[MavFcMode],
        period_ms: u32,
    ) -> Verdict {
        let at = |k: usize| (k as u32).saturating_mul(period_ms);
        // When each failsafe engaged, flight time: a record's tick closes the window that ends at
        // `t_ms`; a mode is the FC's after step `k`.
        let companion: Vec<u32> = records
            .iter()
            .filter(|r| r.setpoint != SetpointKind::Policy)
            .map(|r| r.t_ms.saturating_sub(period_ms))
            .collect();
        let failsafe: Vec<bool> = if run.fc_modes.is_empty() {
            mav_modes.iter().map(|&m| m == MavFcMode::Land).collect()
        } else {
            run.fc_modes.iter().map(|&m| matches!(m, FcMode::FailsafeStage1 | FcMode::FailsafeStage2)).collect()
        };
        let fc: Vec<u32> = failsafe.iter().enumerate().filter(|&(_, &on)| on).map(|(k, _)| at(k)).collect();
        let in_box = !matches!(run.stats.done, Some(DoneReason::Wall | DoneReason::Ceiling));
        let flown_ms = at(run.samples.len());
        let first = companion.iter().chain(&fc).copied().min();
        let (engaged, at_ms, within_ms) = match *self {
            Expected::Harmless => {
                return Verdict {
                    expected: *self,
                    engaged_after_ms: first,
                    in_box,
                    reached: true,
                    passed: first.is_none(),
                };
            }
            Expected::CompanionFailsafe { at_ms, within_ms } => (&companion, at_ms, within_ms),
            Expected::FcFailsafe { at_ms, within_ms } => (&fc, at_ms, within_ms),
        };
        // A failsafe before the fault is a failure of its own.
        let early = first.is_some_and(|t| t < at_ms);
        let engaged_after_ms = engaged.iter().find(|&&t| t >= at_ms).map(|&t| t - at_ms);
        // A flight that ended before the fault's deadline without a failsafe cannot be judged: it
        // counts as harmless until its end.
        let reached = early || engaged_after_ms.is_some() || at_ms.saturating_add(within_ms) < flown_ms;
        let passed = if reached {
            !early && engaged_after_ms.is_some_and(|d| d <= within_ms) && in_box
        } else {
            first.is_none()
        };
        Verdict { expected: *self, engaged_after_ms, in_box, reached, passed }
    }
}

/// The first step of the first run of steps without events on time long enough for their age to
/// pass `stale_ms` (`stale_ms / period_ms + 1` steps), if any.
fn stale_run(on_time: &[bool], stale_ms: u32, period_ms: u32) -> Option<usize> {
    let need = (stale_ms / period_ms.max(1) + 1) as usize;
    let mut run = 0;
    for (k, &ok) in on_time.iter().enumerate() {
        run = if ok { 0 } else { run + 1 };
        if run == need {
            return Some(k + 1 - need);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::process::EventDelay;

    #[test]
    fn disruptive_faults_expect_a_failsafe_and_harmless_ones_none() {
        let fc = FcSettings::default();
        let p = |f: ProcessFaults| Expected::of_process(&f, FcProtocol::Msp, &fc, 20);
        assert_eq!(p(ProcessFaults::default()), Expected::Harmless);
        assert_eq!(p(ProcessFaults { drop_events_prob: 0.1, ..ProcessFaults::default() }), Expected::Harmless);
        let jitter = EventDelay { from_ms: 0, periods: 1, prob: 0.1 };
        assert_eq!(p(ProcessFaults { delay_events: Some(jitter), ..ProcessFaults::default() }), Expected::Harmless);
        let frozen = ProcessFaults { freeze_camera_at_ms: Some(500), ..ProcessFaults::default() };
        assert_eq!(p(frozen), Expected::CompanionFailsafe { at_ms: 500, within_ms: 100 });
        // The earliest fault decides: the cut link at 300 ms before the frozen camera at 500 ms.
        let both = ProcessFaults { cut_link_at_ms: Some(300), ..frozen };
        assert_eq!(p(both), Expected::FcFailsafe { at_ms: 300, within_ms: 190 });
        let every = EventDelay { from_ms: 300, periods: 1, prob: 1.0 };
        assert_eq!(
            p(ProcessFaults { delay_events: Some(every), ..ProcessFaults::default() }),
            Expected::CompanionFailsafe { at_ms: 300, within_ms: 100 },
            "every period one late: no fresh events at all"
        );
        let late = EventDelay { from_ms: 200, periods: 4, prob: 1.0 };
        assert_eq!(
            p(ProcessFaults { delay_events: Some(late), ..ProcessFaults::default() }),
            Expected::CompanionFailsafe { at_ms: 200, within_ms: 100 }
        );
        // Four steps in a row without events on time pass the 60 ms limit at 20 ms a step; three do not.
        assert_eq!(stale_run(&[true, false, false, false, true, false, false, false, false], 60, 20), Some(5));
        assert_eq!(stale_run(&[true, false, false, false, true], 60, 20), None);
        let lossy = LinkFaults { drop_prob: 0.01, corrupt_prob: 0.01, cut_at_ms: None };
        assert_eq!(Expected::of_link(&lossy, &fc, 20), Expected::Harmless);
    }
}
