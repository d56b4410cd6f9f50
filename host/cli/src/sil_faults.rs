//! Fault injection for `evpilot sil`: the flags, the faults they make (seeded per forest), and the
//! report of the pass criteria (`evpilot_hil::fault_check`) over the flights.

use std::sync::Mutex;

use anyhow::{Result, bail};
use evpilot_hil::fault_check::{Expected, Verdict};
use evpilot_hil::link::LinkFaults;
use evpilot_hil::process::{EventDelay, ProcessFaults};
use serde::{Deserialize, Serialize};

/// Faults to inject (`evpilot sil`); each flight draws its random faults from `--fault-seed` and its
/// forest's seed.
#[derive(Debug, Default, clap::Args)]
pub struct FaultArgs {
    /// In-process: probability that a serial byte to the FC is lost.
    #[arg(long, default_value_t = 0.0)]
    pub drop_bytes: f64,
    /// In-process: probability that a serial byte to the FC arrives with a flipped bit.
    #[arg(long, default_value_t = 0.0)]
    pub corrupt_bytes: f64,
    /// Cut the serial link at this flight time, ms (the FC's signal-loss failsafe must engage).
    #[arg(long)]
    pub cut_link_at_ms: Option<u32>,
    /// `--process`: probability that an event datagram is lost.
    #[arg(long, default_value_t = 0.0)]
    pub drop_events: f64,
    /// `--process`: event datagrams late, as `FROM_MS,PERIODS,PROB` (from that flight time, each
    /// period's datagrams `PERIODS` control periods late with probability `PROB`: jitter below 1).
    #[arg(long, value_delimiter = ',', value_name = "FROM_MS,PERIODS,PROB")]
    pub delay_events: Vec<f64>,
    /// `--process`: stop sending the state at this flight time, ms.
    #[arg(long)]
    pub stop_state_at_ms: Option<u32>,
    /// `--process`: freeze the camera (no more events) at this flight time, ms.
    #[arg(long)]
    pub freeze_camera_at_ms: Option<u32>,
    /// Seed of the random faults, combined with each forest's seed.
    #[arg(long, default_value_t = 0)]
    pub fault_seed: u64,
}

impl FaultArgs {
    /// Whether any fault is asked for.
    pub fn any(&self) -> bool {
        self.link().is_some() || self.process_only()
    }

    fn process_only(&self) -> bool {
        self.drop_events > 0.0
            || !self.delay_events.is_empty()
            || self.stop_state_at_ms.is_some()
            || self.freeze_camera_at_ms.is_some()
    }

    fn link(&self) -> Option<LinkFaults> {
        let f =
            LinkFaults { drop_prob: self.drop_bytes, corrupt_prob: self.corrupt_bytes, cut_at_ms: self.cut_link_at_ms };
        (f != LinkFaults::default()).then_some(f)
    }

    /// Probabilities in [0, 1]; fault times after the start (at 0 the companion would never see its
    /// first state, and the loop would never start).
    fn check(&self) -> Result<()> {
        for (flag, p) in [
            ("--drop-bytes", self.drop_bytes),
            ("--corrupt-bytes", self.corrupt_bytes),
            ("--drop-events", self.drop_events),
        ] {
            if !(0.0..=1.0).contains(&p) {
                bail!("{flag} {p}: a probability in [0, 1]");
            }
        }
        let times = [
            ("--cut-link-at-ms", self.cut_link_at_ms),
            ("--stop-state-at-ms", self.stop_state_at_ms),
            ("--freeze-camera-at-ms", self.freeze_camera_at_ms),
        ];
        if let Some((flag, _)) = times.iter().find(|(_, t)| *t == Some(0)) {
            bail!("{flag} 0: a fault time after the start, ≥ 1 ms");
        }
        Ok(())
    }

    /// The in-process link's faults; refuses the process-level-only ones.
    pub fn in_process(&self) -> Result<LinkFaults> {
        self.check()?;
        if self.process_only() {
            bail!("--drop-events, --delay-events, --stop-state-at-ms and --freeze-camera-at-ms need --process");
        }
        Ok(self.link().unwrap_or_default())
    }

    /// The process-level loop's faults for the forest seeded `forest_seed`; refuses byte faults (the
    /// PTY carries every byte).
    pub fn process(&self, forest_seed: u64) -> Result<ProcessFaults> {
        self.check()?;
        if self.drop_bytes > 0.0 || self.corrupt_bytes > 0.0 {
            bail!("--drop-bytes and --corrupt-bytes are in-process faults (without --process)");
        }
        let delay_events = match self.delay_events[..] {
            [] => None,
            [from_ms, periods, prob] if from_ms >= 0.0 && periods >= 1.0 && (0.0..=1.0).contains(&prob) => {
                Some(EventDelay { from_ms: from_ms as u32, periods: periods as u32, prob })
            }
            _ => bail!("--delay-events FROM_MS,PERIODS,PROB: FROM_MS ≥ 0, PERIODS ≥ 1, PROB in [0, 1]"),
        };
        Ok(ProcessFaults {
            drop_events_prob: self.drop_events,
            freeze_camera_at_ms: self.freeze_camera_at_ms,
            stop_state_at_ms: self.stop_state_at_ms,
            cut_link_at_ms: self.cut_link_at_ms,
            delay_events,
            seed: forest_seed ^ self.fault_seed,
        })
    }

    /// The flags as given, for the report.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        let mut add = |on: bool, text: String| {
            if on {
                parts.push(text);
            }
        };
        add(self.drop_bytes > 0.0, format!("drop-bytes {}", self.drop_bytes));
        add(self.corrupt_bytes > 0.0, format!("corrupt-bytes {}", self.corrupt_bytes));
        add(self.cut_link_at_ms.is_some(), format!("cut-link-at-ms {}", self.cut_link_at_ms.unwrap_or(0)));
        add(self.drop_events > 0.0, format!("drop-events {}", self.drop_events));
        let delay: Vec<String> = self.delay_events.iter().map(f64::to_string).collect();
        add(!delay.is_empty(), format!("delay-events {}", delay.join(",")));
        add(self.stop_state_at_ms.is_some(), format!("stop-state-at-ms {}", self.stop_state_at_ms.unwrap_or(0)));
        add(
            self.freeze_camera_at_ms.is_some(),
            format!("freeze-camera-at-ms {}", self.freeze_camera_at_ms.unwrap_or(0)),
        );
        format!("{} (fault seed {})", parts.join(", "), self.fault_seed)
    }
}

/// The pass criteria over a run's flights (`summary.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FaultReport {
    /// The faults injected.
    pub faults: String,
    /// Flights judged that passed.
    pub passed: usize,
    /// Flights judged (the others ended before the fault's deadline without a failsafe).
    pub flights: usize,
    /// Flights that ended before the fault's deadline without a failsafe.
    pub ended_before: usize,
    /// Per flight: its forest index and verdict.
    pub verdicts: Vec<(usize, Verdict)>,
}

impl FaultReport {
    /// The report of the `verdicts` collected for the faults `args`.
    pub fn of(args: &FaultArgs, verdicts: Mutex<Vec<(usize, Verdict)>>) -> Self {
        let mut verdicts = verdicts.into_inner().unwrap_or_default();
        verdicts.sort_by_key(|(index, _)| *index);
        let reached = || verdicts.iter().filter(|(_, v)| v.reached);
        let (passed, flights) = (reached().filter(|(_, v)| v.passed).count(), reached().count());
        let ended_before = verdicts.len() - flights;
        Self { faults: args.describe(), passed, flights, ended_before, verdicts }
    }

    /// A few lines for the terminal.
    pub fn text(&self) -> String {
        let kind = |v: &Verdict| std::mem::discriminant(&v.expected);
        let mixed = self.verdicts.windows(2).any(|w| kind(&w[0].1) != kind(&w[1].1));
        let criterion = match self.verdicts.first().map(|(_, v)| v.expected) {
            _ if mixed => "per flight: a failsafe in time where the faults left an input stale, none elsewhere; \
                           each flight's in summary.json"
                .to_owned(),
            Some(Expected::Harmless) | None => "no failsafe engaged".to_owned(),
            Some(Expected::CompanionFailsafe { within_ms, .. }) => {
                format!("the companion's failsafe engaged within {within_ms} ms of the fault, the vehicle in the box")
            }
            Some(Expected::FcFailsafe { within_ms, .. }) => {
                format!("the FC's failsafe engaged within {within_ms} ms of the fault, the vehicle in the box")
            }
        };
        let mut delays: Vec<u32> = self.verdicts.iter().filter_map(|(_, v)| v.engaged_after_ms).collect();
        delays.sort_unstable();
        let delay = delays.get(delays.len() / 2).map_or(String::new(), |d| format!("; failsafe after a median {d} ms"));
        let failed: Vec<String> =
            self.verdicts.iter().filter(|(_, v)| v.reached && !v.passed).map(|(i, _)| i.to_string()).collect();
        let failed = if failed.is_empty() { String::new() } else { format!("; failed: forests {}", failed.join(", ")) };
        let before = match self.ended_before {
            0 => String::new(),
            n => format!("; {n} flights ended before the fault's deadline (not judged)"),
        };
        format!(
            "faults {}: {} of {} flights pass ({criterion}){delay}{failed}{before}\n",
            self.faults, self.passed, self.flights
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_make_faults_and_misplaced_ones_are_refused() {
        let a = FaultArgs { freeze_camera_at_ms: Some(500), fault_seed: 7, ..FaultArgs::default() };
        assert!(a.any());
        let f = a.process(3).unwrap();
        assert_eq!((f.freeze_camera_at_ms, f.seed), (Some(500), 3 ^ 7));
        assert!(a.in_process().is_err(), "a frozen camera needs the process-level loop");
        let b = FaultArgs { drop_bytes: 0.01, cut_link_at_ms: Some(2000), ..FaultArgs::default() };
        assert_eq!(b.in_process().unwrap(), LinkFaults { drop_prob: 0.01, corrupt_prob: 0.0, cut_at_ms: Some(2000) });
        assert!(b.process(1).is_err(), "byte faults are in-process");
        assert!(FaultArgs { drop_events: 1.5, ..FaultArgs::default() }.process(1).is_err());
        let d = FaultArgs { delay_events: vec![100.0, 3.0, 1.0], ..FaultArgs::default() };
        assert_eq!(d.process(1).unwrap().delay_events, Some(EventDelay { from_ms: 100, periods: 3, prob: 1.0 }));
        assert!(FaultArgs { delay_events: vec![100.0, 0.0, 1.0], ..FaultArgs::default() }.process(1).is_err());
        assert!(!FaultArgs::default().any());
        assert!(FaultArgs { stop_state_at_ms: Some(0), ..FaultArgs::default() }.process(1).is_err());
    }
}
