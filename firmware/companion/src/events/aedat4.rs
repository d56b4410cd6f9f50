//! AEDAT4 (iniVation DV) recordings: real-time replay through the `aedat` crate, and a writer for
//! recordings of our own (uncompressed, one event stream), e.g. of simulator flights for tests.
//!
//! Replay shifts the recording's timestamps so that its first event happens at the companion's
//! start (time 0), then hands out each event once the companion clock has passed it. With `repeat`, the
//! recording starts again after its last event.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use aedat::base::ioheader_generated::{self as io, IoheaderArgs};
use aedat::base::{Decoder, StreamContent};
use aedat::events_generated::{self as fb, EventPacketArgs};
use evpilot_core::event_stack::Event;

use super::EventSource;
use crate::{CompanionError, io_error};

/// AEDAT4 file magic.
const MAGIC: &[u8] = b"#!AER-DAT4.0\r\n";

fn aedat_error(path: &Path, message: impl ToString) -> CompanionError {
    CompanionError::Aedat { path: path.display().to_string(), message: message.to_string() }
}

/// A recording replayed against the companion clock.
pub struct Aedat4Replay {
    path: PathBuf,
    repeat: bool,
    decoder: Decoder,
    stream_id: u32,
    /// Decoded events of the current packet, recording time, and the next one to hand out.
    packet: Vec<Event>,
    next: usize,
    /// Companion time minus recording time, µs (set at the first event, moved on each repeat).
    offset_us: Option<i64>,
    /// Recording times of the first and the last event handed out.
    first_t_us: i64,
    last_t_us: i64,
    ended: bool,
}

impl Aedat4Replay {
    /// Opens `path` and checks that its event stream is `width` × `height` px.
    pub fn open(path: &Path, width: u16, height: u16, repeat: bool) -> Result<Self, CompanionError> {
        let decoder = Decoder::new_from_file(path).map_err(|e| aedat_error(path, e))?;
        let (&stream_id, stream) = decoder
            .id_to_stream
            .iter()
            .find(|(_, s)| matches!(s.content, StreamContent::Events))
            .ok_or_else(|| aedat_error(path, "no event stream"))?;
        if (stream.width, stream.height) != (width, height) {
            return Err(aedat_error(
                path,
                format!("events are {}×{} px, the configuration says {width}×{height}", stream.width, stream.height),
            ));
        }
        Ok(Self {
            path: path.to_path_buf(),
            repeat,
            decoder,
            stream_id,
            packet: Vec::new(),
            next: 0,
            offset_us: None,
            first_t_us: 0,
            last_t_us: 0,
            ended: false,
        })
    }

    /// Decodes the next event packet; `false` at the end of the file.
    fn read_packet(&mut self) -> Result<bool, CompanionError> {
        for packet in self.decoder.by_ref() {
            let packet = packet.map_err(|e| aedat_error(&self.path, e))?;
            if packet.stream_id != self.stream_id {
                continue;
            }
            let events = fb::size_prefixed_root_as_event_packet(&packet.buffer)
                .map_err(|e| aedat_error(&self.path, e))?
                .elements()
                .unwrap_or(&[]);
            self.packet.clear();
            self.packet.extend(events.iter().filter(|e| e.x() >= 0 && e.y() >= 0).map(|e| Event {
                x: e.x() as u16,
                y: e.y() as u16,
                t_us: e.t().max(0) as u64,
                positive: e.on(),
            }));
            self.next = 0;
            return Ok(true);
        }
        Ok(false)
    }

    fn rewind(&mut self) -> Result<(), CompanionError> {
        let width_height =
            self.decoder.id_to_stream.get(&self.stream_id).map(|s| (s.width, s.height)).unwrap_or_default();
        let again = Self::open(&self.path, width_height.0, width_height.1, true)?;
        let (offset, first, last) = (self.offset_us, self.first_t_us, self.last_t_us);
        *self = again;
        // The next pass's first event comes 1 µs after this pass's last one.
        self.offset_us = offset.map(|o| o + last - first + 1);
        self.first_t_us = first;
        Ok(())
    }
}

impl EventSource for Aedat4Replay {
    fn poll(&mut self, now_us: u64, out: &mut Vec<Event>) -> Result<bool, CompanionError> {
        let before = out.len();
        while !self.ended {
            if self.next >= self.packet.len() {
                if !self.read_packet()? {
                    if self.repeat && self.offset_us.is_some() {
                        self.rewind()?;
                        continue;
                    }
                    self.ended = true;
                    break;
                }
                continue;
            }
            let e = self.packet[self.next];
            let offset = match self.offset_us {
                Some(o) => o,
                None => {
                    self.first_t_us = e.t_us as i64;
                    *self.offset_us.insert(-(e.t_us as i64))
                }
            };
            let t = e.t_us as i64 + offset;
            if t > now_us as i64 {
                break;
            }
            out.push(Event { t_us: t.max(0) as u64, ..e });
            self.last_t_us = e.t_us as i64;
            self.next += 1;
        }
        // The recording is live until its end; then only what this poll handed out counts.
        Ok(!self.ended || out.len() > before)
    }
}

/// The DV description naming one event stream of `width` × `height` px.
fn description(width: u16, height: u16) -> String {
    format!(
        "<dv version=\"2.0\"><node name=\"outInfo\" path=\"/mainModule/output/\"><node name=\"0\" \
         path=\"/mainModule/output/0/\"><attr key=\"compression\" type=\"string\">NONE</attr><attr \
         key=\"originalModuleName\" type=\"string\">evpilot</attr><attr key=\"originalOutputName\" \
         type=\"string\">events</attr><attr key=\"typeDescription\" type=\"string\">Array of events \
         (polarity ON/OFF).</attr><attr key=\"typeIdentifier\" type=\"string\">EVTS</attr><node \
         name=\"info\" path=\"/mainModule/output/0/info/\"><attr key=\"sizeX\" \
         type=\"int\">{width}</attr><attr key=\"sizeY\" type=\"int\">{height}</attr><attr \
         key=\"source\" type=\"string\">evpilot</attr></node></node></node></dv>"
    )
}

/// Writes `events` (time-ordered) as an uncompressed AEDAT4 recording of one `width` × `height`
/// event stream, in packets spanning `packet_us` each.
pub fn write(path: &Path, width: u16, height: u16, events: &[Event], packet_us: u64) -> Result<(), CompanionError> {
    let file = File::create(path).map_err(io_error(format!("creating {}", path.display())))?;
    let mut w = BufWriter::new(file);
    let what = || format!("writing {}", path.display());
    w.write_all(MAGIC).map_err(io_error(what()))?;
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let text = fbb.create_string(&description(width, height));
    let header = io::Ioheader::create(
        &mut fbb,
        &IoheaderArgs { compression: io::Compression::None, file_data_position: -1, description: Some(text) },
    );
    io::finish_ioheader_buffer(&mut fbb, header);
    let bytes = fbb.finished_data();
    w.write_all(&(bytes.len() as u32).to_le_bytes()).map_err(io_error(what()))?;
    w.write_all(bytes).map_err(io_error(what()))?;
    let mut start = 0;
    while start < events.len() {
        let t_end = events[start].t_us + packet_us.max(1);
        let end = start + events[start..].partition_point(|e| e.t_us < t_end);
        let elements: Vec<fb::Event> = events[start..end]
            .iter()
            .map(|e| fb::Event::new(e.t_us as i64, e.x as i16, e.y as i16, e.positive))
            .collect();
        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let elements = fbb.create_vector(&elements);
        let packet = fb::EventPacket::create(&mut fbb, &EventPacketArgs { elements: Some(elements) });
        fb::finish_size_prefixed_event_packet_buffer(&mut fbb, packet);
        let bytes = fbb.finished_data();
        w.write_all(&0u32.to_le_bytes()).map_err(io_error(what()))?;
        w.write_all(&(bytes.len() as u32).to_le_bytes()).map_err(io_error(what()))?;
        w.write_all(bytes).map_err(io_error(what()))?;
        start = end;
    }
    w.flush().map_err(io_error(what()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn events() -> Vec<Event> {
        (0..5000u64)
            .map(|i| Event {
                x: (i % 48) as u16,
                y: (i / 48 % 36) as u16,
                t_us: 1_000_000 + i * 37,
                positive: i % 3 == 0,
            })
            .collect()
    }

    #[test]
    fn a_written_recording_replays_every_event_in_real_time() {
        let dir = std::env::temp_dir().join(format!("evpilot-aedat-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.aedat4");
        let ev = events();
        write(&path, 48, 36, &ev, 10_000).unwrap();
        assert!(Aedat4Replay::open(&path, 64, 36, false).is_err(), "wrong sensor size");
        let mut replay = Aedat4Replay::open(&path, 48, 36, false).unwrap();
        let mut out = Vec::new();
        replay.poll(500, &mut out).unwrap();
        assert_eq!(out.len(), 14, "the first event is pinned to time 0, one every 37 µs");
        assert_eq!((out[0].t_us, out[13].t_us), (0, 481));
        replay.poll(37 * 100, &mut out).unwrap();
        assert_eq!(out.len(), 101, "events are handed out when their time has come");
        replay.poll(10_000_000, &mut out).unwrap();
        assert_eq!(out.len(), ev.len());
        for (a, b) in out.iter().zip(&ev) {
            assert_eq!((a.x, a.y, a.positive, a.t_us + 1_000_000), (b.x, b.y, b.positive, b.t_us));
        }
        let mut repeat = Aedat4Replay::open(&path, 48, 36, true).unwrap();
        let mut out = Vec::new();
        repeat.poll(0, &mut out).unwrap();
        repeat.poll(400_000, &mut out).unwrap();
        assert!(out.len() > 2 * ev.len(), "{} events after two passes' time", out.len());
        assert!(out.windows(2).all(|w| w[0].t_us <= w[1].t_us), "time order across repeats");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
