//! The refractory period in closed form, for the band generator: a pixel's crossings within one frame
//! interval are equally spaced in time (log intensity is interpolated linearly between frames, and the
//! crossed levels are equally spaced), so which of them survive a refractory period after the pixel's
//! last event is arithmetic, not a loop over events. The same rule as the ESIM-style reference: an
//! event is dropped when it comes less than the period after the last kept one, and the reference level
//! moves through it all the same.

/// A pixel's crossings within one frame interval.
#[derive(Clone, Copy, Debug)]
pub(super) struct Crossings {
    /// How many levels were crossed.
    pub count: u32,
    /// Log-intensity distance from the previous frame to the first crossed level (≥ 0).
    pub lead_log: f64,
    /// Log-intensity distance between consecutive crossed levels (the threshold, > 0).
    pub spacing_log: f64,
    /// Log-intensity change over the interval, absolute (> 0 when `count > 0`).
    pub span_log: f64,
}

impl Crossings {
    /// How many crossings survive a refractory period of `period_us` in an interval from `t_prev_us` to
    /// `t_prev_us + dt_us`, given the pixel's last kept event at `last_event_us` (−∞ for none), which
    /// is moved to the last survivor.
    #[inline(always)]
    pub fn kept(self, t_prev_us: f64, dt_us: f64, period_us: f64, last_event_us: &mut f64) -> u32 {
        if self.count == 0 {
            return 0;
        }
        let first_us = t_prev_us + self.lead_log / self.span_log * dt_us;
        let gap_us = self.spacing_log / self.span_log * dt_us;
        // Crossings still within the period after the last event, then one kept every `stride`.
        let skipped = ((*last_event_us + period_us - first_us) / gap_us).ceil().max(0.0);
        let count = f64::from(self.count);
        if skipped >= count {
            return 0;
        }
        let stride = (period_us / gap_us).ceil().max(1.0);
        let kept = 1.0 + ((count - 1.0 - skipped) / stride).floor();
        *last_event_us = first_us + (skipped + (kept - 1.0) * stride) * gap_us;
        kept as u32
    }
}

#[cfg(test)]
mod tests {
    use super::Crossings;

    /// The greedy rule, event by event: the reference's loop.
    fn greedy(c: Crossings, t_prev: f64, dt: f64, period: f64, last: &mut f64) -> u32 {
        let mut kept = 0;
        for j in 0..c.count {
            let t = t_prev + (c.lead_log + f64::from(j) * c.spacing_log) / c.span_log * dt;
            if t - *last >= period {
                kept += 1;
                *last = t;
            }
        }
        kept
    }

    #[test]
    fn closed_form_equals_the_event_by_event_rule() {
        let mut cases = 0;
        for count in 0..40u32 {
            for (lead, spacing, span) in [(0.05, 0.1, 1.25), (0.001, 0.2, 0.9), (0.13, 0.17, 7.0)] {
                for period in [0.0, 1.0, 37.0, 250.0, 999.0] {
                    for last in [f64::NEG_INFINITY, -300.0, 10.0, 500.0] {
                        let c = Crossings { count, lead_log: lead, spacing_log: spacing, span_log: span };
                        let (mut a, mut b) = (last, last);
                        assert_eq!(
                            c.kept(0.0, 1000.0, period, &mut a),
                            greedy(c, 0.0, 1000.0, period, &mut b),
                            "{c:?} period {period} last {last}"
                        );
                        assert!((a - b).abs() < 1e-9 || a == b, "last event {a} vs {b}");
                        cases += 1;
                    }
                }
            }
        }
        assert_eq!(cases, 40 * 3 * 5 * 4);
    }
}
