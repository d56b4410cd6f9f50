//! Live USB event cameras through `neuromorphic-drivers` (feature `live-camera`): iniVation
//! DVXplorer and Davis 346, Prophesee EVK4 and EVK3 HD and the cameras built on their sensors. The
//! driver's USB event loop fills a ring of buffers in its own thread; each poll converts the buffers
//! waiting into events. Camera timestamps are shifted so that the first event happens on arrival (as
//! the UDP source does); the two clocks are not resynchronised after that.

use std::sync::Arc;
use std::time::Duration;

use evpilot_core::event_stack::Event;
use nd::types::{Polarity, PolarityEvent};
use neuromorphic_drivers as nd;

use super::EventSource;
use crate::CompanionError;

/// An open camera.
pub struct LiveCamera {
    device: nd::Device,
    adapter: nd::Adapter,
    flag: nd::Flag<nd::Error, nd::UsbOverflow>,
    // Kept alive for the device's transfers.
    _event_loop: Arc<nd::UsbEventLoop>,
    clock: CameraClock,
    /// Buffers the driver dropped because the loop did not read them in time.
    pub dropped_buffers: u64,
}

fn driver_error(e: impl std::fmt::Display) -> CompanionError {
    CompanionError::Io { what: "live camera".into(), source: std::io::Error::other(e.to_string()) }
}

impl LiveCamera {
    /// Opens the camera with serial number `serial`, or the first one found, in its default
    /// configuration.
    pub fn open(serial: Option<&str>) -> Result<Self, CompanionError> {
        let hint = |what: &str, e: &dyn std::fmt::Display| {
            driver_error(format!(
                "{what}: {e} (is a supported camera plugged in, with access to its USB device? the \
                 driver's udev rules grant it)"
            ))
        };
        let (flag, event_loop) = nd::flag_and_event_loop().map_err(|e| hint("starting USB", &e))?;
        let identifier = serial.map_or(nd::Identifier::None, nd::Identifier::Serial);
        let device = nd::open(identifier, None, None, event_loop.clone(), flag.clone())
            .map_err(|e| hint("opening the camera", &e))?;
        tracing::info!(camera = device.name(), serial = %device.serial(), "live camera open");
        let adapter = device.create_adapter();
        Ok(Self { device, adapter, flag, _event_loop: event_loop, clock: CameraClock::default(), dropped_buffers: 0 })
    }
}

impl EventSource for LiveCamera {
    fn poll(&mut self, now_us: u64, out: &mut Vec<Event>) -> Result<bool, CompanionError> {
        self.flag.load_error().map_err(driver_error)?;
        let mut delivered = false;
        while let Some(buffer) = self.device.next_with_timeout(&Duration::ZERO) {
            delivered = true;
            convert(&mut self.adapter, buffer.slice, now_us, &mut self.clock, out);
        }
        self.dropped_buffers = self.device.dropped_packets();
        Ok(delivered)
    }
}

/// Camera time to the companion's clock.
#[derive(Clone, Copy, Debug, Default)]
struct CameraClock {
    offset_us: Option<i64>,
}

impl CameraClock {
    /// The companion time of camera time `t_us`, the first mapped event placed at `now_us`.
    fn map(&mut self, t_us: u64, now_us: u64) -> u64 {
        let offset = *self.offset_us.get_or_insert(now_us as i64 - t_us as i64);
        (t_us as i64 + offset).max(0) as u64
    }
}

/// Appends the polarity events encoded in `slice` (the camera's USB bytes) to `out`, on the
/// companion's clock; IMU, trigger and frame data are skipped.
fn convert(adapter: &mut nd::Adapter, slice: &[u8], now_us: u64, clock: &mut CameraClock, out: &mut Vec<Event>) {
    let mut push = |e: PolarityEvent<u64, u16, u16>| {
        // Copies out of the packed event before use.
        let (t, x, y, polarity) = (e.t, e.x, e.y, e.polarity);
        out.push(Event { x, y, t_us: clock.map(t, now_us), positive: polarity == Polarity::On });
    };
    match adapter {
        nd::Adapter::Evt3(a) => a.convert(slice, &mut push, |_| {}),
        nd::Adapter::Dvxplorer(a) => a.convert(slice, &mut push, |_| {}, |_| {}),
        nd::Adapter::Davis346(a) => a.convert(slice, &mut push, |_| {}, |_| {}, |_| {}),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One EVT3 word: a 4-bit type and 12 bits of payload.
    fn word(kind: u16, payload: u16) -> [u8; 2] {
        ((kind << 12) | (payload & 0x0FFF)).to_le_bytes()
    }

    #[test]
    fn evt3_bytes_become_events_on_the_companion_clock() {
        let mut adapter = nd::Adapter::from(nd::adapters::evt3::Adapter::from_dimensions(640, 480));
        // Time 0x001_234 µs (high 12 bits 0x001, low 0x234); row 17; an ON event at column 5, an OFF
        // one at column 600 (bit 11 of an X word is the polarity); 100 µs later, column 6 ON.
        let bytes: Vec<u8> = [
            word(0b1000, 0x001),
            word(0b0110, 0x234),
            word(0b0000, 17),
            word(0b0010, (1 << 11) | 5),
            word(0b0010, 600),
            word(0b0110, 0x234 + 100),
            word(0b0010, (1 << 11) | 6),
        ]
        .concat();
        let mut clock = CameraClock::default();
        let mut out = Vec::new();
        convert(&mut adapter, &bytes, 50_000, &mut clock, &mut out);
        let got: Vec<_> = out.iter().map(|e| (e.x, e.y, e.t_us, e.positive)).collect();
        // The first event happens at the poll's time; the next keep their camera spacing.
        assert_eq!(got, [(5, 17, 50_000, true), (600, 17, 50_000, false), (6, 17, 50_100, true)]);
        // Later buffers continue on the same clock.
        out.clear();
        convert(&mut adapter, &[word(0b0110, 0x234 + 900), word(0b0010, 7)].concat(), 90_000, &mut clock, &mut out);
        assert_eq!((out[0].x, out[0].t_us, out[0].positive), (7, 50_900, false));
    }
}
