//! Event sources and the per-period stack: sources append `(x, y, t, p)` events on the companion's
//! clock (µs since start); [`EventWindow`] keeps the ones not yet used and fills the `evpilot-core`
//! event stack of the control period that just ended.

pub mod aedat4;
#[cfg(feature = "live-camera")]
pub mod live;
pub mod udp;

use evpilot_core::event_stack::{Event, EventStack, EventStackSpec, StackStats};

use crate::CompanionError;

/// Something that produces events.
pub trait EventSource {
    /// Appends the events that happened up to `now_us` (companion clock) to `out`, in time order;
    /// returns whether the source delivered anything (a live camera delivers packets even when the
    /// scene does not move).
    fn poll(&mut self, now_us: u64, out: &mut Vec<Event>) -> Result<bool, CompanionError>;

    /// In lockstep, the end time of the next complete control window, µs.
    fn take_tick(&mut self) -> Option<u64> {
        None
    }

    /// Whether the sender said the stream is over.
    fn ended(&self) -> bool {
        false
    }
}

/// Events waiting to be stacked, and the stack of the last period.
pub struct EventWindow {
    spec: EventStackSpec,
    pending: Vec<Event>,
    counts: Vec<u16>,
    last_arrival_us: Option<u64>,
    /// Since the last dating: whether the source delivered, and the newest event it delivered.
    delivered: bool,
    newest_delivered_us: Option<u64>,
}

impl EventWindow {
    /// An empty window for stacks of `spec`.
    pub fn new(spec: EventStackSpec) -> Self {
        Self {
            spec,
            pending: Vec::with_capacity(1 << 16),
            counts: vec![0; spec.len()],
            last_arrival_us: None,
            delivered: false,
            newest_delivered_us: None,
        }
    }

    /// Polls `source` at `now_us`; [`EventWindow::date_deliveries`] then says whether what came is
    /// fresh.
    pub fn poll(&mut self, source: &mut dyn EventSource, now_us: u64) -> Result<(), CompanionError> {
        let before = self.pending.len();
        if source.poll(now_us, &mut self.pending)? {
            self.delivered = true;
            let newest = self.pending[before..].iter().map(|e| e.t_us).max();
            self.newest_delivered_us = self.newest_delivered_us.max(newest);
        }
        Ok(())
    }

    /// Dates the deliveries since the last dating at `now_us` (in lockstep the tick: they belong to the
    /// window it closes). They make the camera fresh unless every event they held is older than one
    /// window: late data (a delayed packet) is not a live camera. A delivery without events (nothing
    /// moved) counts as fresh.
    pub fn date_deliveries(&mut self, now_us: u64) {
        let newest = self.newest_delivered_us.take();
        if std::mem::take(&mut self.delivered) && newest.is_none_or(|t| t + u64::from(self.spec.window_us) >= now_us) {
            self.last_arrival_us = Some(now_us);
        }
    }

    /// When the source last delivered fresh data, µs.
    pub fn last_arrival_us(&self) -> Option<u64> {
        self.last_arrival_us
    }

    /// Fills the stack of the window `[now_us − window, now_us)`, drops the events it used or that are
    /// older, and returns the counts with the stack's statistics.
    pub fn stack(&mut self, now_us: u64) -> (&[u16], StackStats) {
        let t0 = now_us.saturating_sub(u64::from(self.spec.window_us));
        let used = self.pending.partition_point(|e| e.t_us < now_us);
        let stats = match EventStack::new(self.spec, t0, &mut self.counts) {
            Ok(mut stack) => {
                stack.extend(&self.pending[..used]);
                stack.stats()
            }
            Err(_) => StackStats::default(),
        };
        self.pending.drain(..used);
        (&self.counts, stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Fixed(Vec<Event>);

    impl EventSource for Fixed {
        fn poll(&mut self, now_us: u64, out: &mut Vec<Event>) -> Result<bool, CompanionError> {
            let n = self.0.partition_point(|e| e.t_us <= now_us);
            out.extend(self.0.drain(..n));
            Ok(n > 0)
        }
    }

    #[test]
    fn each_period_stacks_its_own_events() {
        let spec = EventStackSpec { sensor_width: 6, sensor_height: 3, downsample: 3, bins: 2, window_us: 20_000 };
        let ev = |t_us, x, positive| Event { x, y: 1, t_us, positive };
        let mut src = Fixed(vec![ev(1_000, 0, true), ev(15_000, 4, false), ev(19_999, 4, false), ev(25_000, 0, true)]);
        let mut w = EventWindow::new(spec);
        w.poll(&mut src, 20_000).unwrap();
        w.date_deliveries(20_000);
        assert_eq!(w.last_arrival_us(), Some(20_000));
        let (counts, stats) = w.stack(20_000);
        assert_eq!(stats.accepted, 3);
        // Sensor pixel (0, 1) positive, first bin; (4, 1), stack pixel (1, 0), negative, second bin (HWC, channel = polarity × bins + bin).
        let (c0, c1) =
            (spec.index(0, 0, spec.channel(true, 0)).unwrap(), spec.index(4, 1, spec.channel(false, 1)).unwrap());
        assert_eq!((counts[c0], counts[c1]), (1, 2));
        assert_eq!(counts.iter().map(|&c| u32::from(c)).sum::<u32>(), 3);
        w.poll(&mut src, 40_000).unwrap();
        let (counts, stats) = w.stack(40_000);
        assert_eq!(stats.accepted, 1, "the 25 ms event, and none of the first period's again");
        assert_eq!(counts.iter().map(|&c| u32::from(c)).sum::<u32>(), 1);
    }

    #[test]
    fn late_deliveries_do_not_make_the_camera_fresh() {
        let spec = EventStackSpec { sensor_width: 6, sensor_height: 3, downsample: 3, bins: 2, window_us: 20_000 };
        let ev = |t_us| Event { x: 0, y: 0, t_us, positive: true };
        let mut w = EventWindow::new(spec);
        w.poll(&mut Fixed(vec![ev(15_000)]), 20_000).unwrap();
        w.date_deliveries(20_000);
        assert_eq!(w.last_arrival_us(), Some(20_000));
        assert_eq!(w.stack(20_000).1.accepted, 1);
        // The first period's events again, one period late: older than a window at 40 ms.
        w.poll(&mut Fixed(vec![ev(19_000)]), 40_000).unwrap();
        w.date_deliveries(40_000);
        assert_eq!(w.last_arrival_us(), Some(20_000), "late data leaves the camera's age growing");
        let (_, stats) = w.stack(40_000);
        assert_eq!((stats.accepted, stats.outside_window), (0, 1), "and is not stacked");
        // Fresh data (within the window before 60 ms), or an empty delivery, refreshes it.
        w.poll(&mut Fixed(vec![ev(45_000)]), 60_000).unwrap();
        w.date_deliveries(60_000);
        assert_eq!(w.last_arrival_us(), Some(60_000));
        struct Empty;
        impl EventSource for Empty {
            fn poll(&mut self, _: u64, _: &mut Vec<Event>) -> Result<bool, CompanionError> {
                Ok(true)
            }
        }
        w.poll(&mut Empty, 80_000).unwrap();
        w.date_deliveries(80_000);
        assert_eq!(w.last_arrival_us(), Some(80_000));
    }
}
