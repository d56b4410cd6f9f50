//! Events over UDP in `evpilot_core::wire`'s records. With a wall clock, the sender's timestamps are
//! shifted so that the first event received happens at its arrival; in lockstep they are the
//! companion's clock, and tick records say when each control window is complete. A datagram with
//! events, or an empty one, is the camera delivering; a datagram of ticks only is not.

use std::collections::VecDeque;
use std::net::UdpSocket;

use evpilot_core::event_stack::Event;
use evpilot_core::wire::{EVENT_RECORD_LEN, EventRecord, decode_event_record, encode_event_record};

use super::EventSource;
use crate::{CompanionError, io_error};

/// Largest datagram read.
const MAX_DATAGRAM: usize = 65_536;
/// Receive buffer asked of the kernel (it caps it at `net.core.rmem_max`): a busy period's events
/// must wait there until the loop reads them.
const RECEIVE_BUFFER: usize = 8 << 20;

/// Appends the records of `events` to `out`.
pub fn encode(events: &[Event], out: &mut Vec<u8>) {
    for e in events {
        out.extend_from_slice(&encode_event_record(&EventRecord::Event(*e, 1)));
    }
}

/// A bound, non-blocking UDP event source.
pub struct UdpEvents {
    socket: UdpSocket,
    buf: Vec<u8>,
    lockstep: bool,
    offset_us: Option<i64>,
    ticks: VecDeque<u64>,
    ended: bool,
    /// Datagrams whose length was not a multiple of the record length, or with unknown records.
    pub malformed: u64,
}

impl UdpEvents {
    /// Binds `addr`; `lockstep` takes the sender's clock as the companion's.
    pub fn bind(addr: &str, lockstep: bool) -> Result<Self, CompanionError> {
        let socket = UdpSocket::bind(addr).map_err(io_error(format!("binding the event socket {addr}")))?;
        socket.set_nonblocking(true).map_err(io_error("event socket"))?;
        let sock = socket2::SockRef::from(&socket);
        sock.set_recv_buffer_size(RECEIVE_BUFFER).map_err(io_error("sizing the event socket's buffer"))?;
        tracing::debug!(bytes = sock.recv_buffer_size().unwrap_or(0), "event socket receive buffer");
        let offset_us = lockstep.then_some(0);
        Ok(Self {
            socket,
            buf: vec![0; MAX_DATAGRAM],
            lockstep,
            offset_us,
            ticks: VecDeque::new(),
            ended: false,
            malformed: 0,
        })
    }

    /// The bound address.
    pub fn local_addr(&self) -> Result<std::net::SocketAddr, CompanionError> {
        self.socket.local_addr().map_err(io_error("event socket"))
    }
}

impl EventSource for UdpEvents {
    fn poll(&mut self, now_us: u64, out: &mut Vec<Event>) -> Result<bool, CompanionError> {
        let mut alive = false;
        loop {
            let n = match self.socket.recv(&mut self.buf) {
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(alive),
                Err(e) => return Err(io_error("receiving events")(e)),
            };
            if n % EVENT_RECORD_LEN != 0 {
                self.malformed += 1;
                continue;
            }
            // A datagram with events, or an empty one, shows the camera is alive; a tick alone is the
            // simulator's clock, not the camera.
            let mut camera = n == 0;
            for r in self.buf[..n].chunks_exact(EVENT_RECORD_LEN) {
                match decode_event_record(r) {
                    Some(EventRecord::Event(e, count)) => {
                        camera = true;
                        let offset = *self.offset_us.get_or_insert(now_us as i64 - e.t_us as i64);
                        let e = Event { t_us: (e.t_us as i64 + offset).max(0) as u64, ..e };
                        out.extend(std::iter::repeat_n(e, usize::from(count)));
                    }
                    Some(EventRecord::Tick(t_us)) if self.lockstep => self.ticks.push_back(t_us),
                    Some(EventRecord::Tick(_)) => {}
                    Some(EventRecord::End) => self.ended = true,
                    None => self.malformed += 1,
                }
            }
            alive |= camera;
        }
    }

    fn take_tick(&mut self) -> Option<u64> {
        self.ticks.pop_front()
    }

    fn ended(&self) -> bool {
        self.ended
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn receive(src: &mut UdpEvents, now_us: u64, until: impl Fn(&UdpEvents, &[Event]) -> bool) -> Vec<Event> {
        let mut out = Vec::new();
        for _ in 0..200 {
            src.poll(now_us, &mut out).unwrap();
            if until(src, &out) {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        out
    }

    #[test]
    fn datagrams_decode_and_malformed_ones_are_counted() {
        let mut src = UdpEvents::bind("127.0.0.1:0", false).unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let ev =
            [Event { x: 3, y: 4, t_us: 5_000, positive: true }, Event { x: 9, y: 1, t_us: 7_000, positive: false }];
        let mut bytes = Vec::new();
        encode(&ev, &mut bytes);
        let to = src.local_addr().unwrap();
        tx.send_to(&bytes, to).unwrap();
        tx.send_to(&bytes[..5], to).unwrap();
        let out = receive(&mut src, 100_000, |s, _| s.malformed == 1);
        assert_eq!(src.malformed, 1);
        assert_eq!(out.len(), 2);
        assert_eq!((out[0].x, out[0].y, out[0].positive, out[0].t_us), (3, 4, true, 100_000));
        assert_eq!((out[1].x, out[1].positive, out[1].t_us), (9, false, 102_000));
        assert_eq!(src.take_tick(), None);
    }

    #[test]
    fn lockstep_keeps_the_senders_clock_and_queues_ticks() {
        let mut src = UdpEvents::bind("127.0.0.1:0", true).unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut bytes = Vec::new();
        let e = Event { x: 1, y: 2, t_us: 15_000, positive: false };
        bytes.extend_from_slice(&encode_event_record(&EventRecord::Event(e, 3)));
        bytes.extend_from_slice(&encode_event_record(&EventRecord::Tick(20_000)));
        tx.send_to(&bytes, src.local_addr().unwrap()).unwrap();
        tx.send_to(&[], src.local_addr().unwrap()).unwrap();
        tx.send_to(&encode_event_record(&EventRecord::End), src.local_addr().unwrap()).unwrap();
        let out = receive(&mut src, 999_999, |s, o| !o.is_empty() && s.ended());
        assert_eq!(out, vec![e; 3], "the sender's clock; a count of 3 is three events");
        assert_eq!((src.take_tick(), src.take_tick()), (Some(20_000), None));
        assert!(src.ended());
    }
}
