//! Events over UDP: each datagram holds whole 16-byte records, little-endian
//! `t_us: u64, x: u16, y: u16, polarity: u8 (1 = ON), 3 padding bytes`, in time order. Timestamps are
//! the sender's; the first event received is pinned to the companion clock at its arrival.

use std::net::UdpSocket;

use evpilot_core::event_stack::Event;

use super::EventSource;
use crate::{CompanionError, io_error};

/// Bytes per event record.
pub const RECORD_LEN: usize = 16;
/// Largest datagram read.
const MAX_DATAGRAM: usize = 65_536;

/// Appends the records of `events` to `out` (at most `MAX_DATAGRAM / RECORD_LEN` per datagram).
pub fn encode(events: &[Event], out: &mut Vec<u8>) {
    for e in events {
        out.extend_from_slice(&e.t_us.to_le_bytes());
        out.extend_from_slice(&e.x.to_le_bytes());
        out.extend_from_slice(&e.y.to_le_bytes());
        out.extend_from_slice(&[u8::from(e.positive), 0, 0, 0]);
    }
}

/// A bound, non-blocking UDP event source.
pub struct UdpEvents {
    socket: UdpSocket,
    buf: Vec<u8>,
    offset_us: Option<i64>,
    /// Datagrams whose length was not a multiple of the record length.
    pub malformed: u64,
}

impl UdpEvents {
    /// Binds `addr`.
    pub fn bind(addr: &str) -> Result<Self, CompanionError> {
        let socket = UdpSocket::bind(addr).map_err(io_error(format!("binding the event socket {addr}")))?;
        socket.set_nonblocking(true).map_err(io_error("event socket"))?;
        Ok(Self { socket, buf: vec![0; MAX_DATAGRAM], offset_us: None, malformed: 0 })
    }

    /// The bound address.
    pub fn local_addr(&self) -> Result<std::net::SocketAddr, CompanionError> {
        self.socket.local_addr().map_err(io_error("event socket"))
    }
}

impl EventSource for UdpEvents {
    fn poll(&mut self, now_us: u64, out: &mut Vec<Event>) -> Result<(), CompanionError> {
        loop {
            let n = match self.socket.recv(&mut self.buf) {
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(()),
                Err(e) => return Err(io_error("receiving events")(e)),
            };
            if n % RECORD_LEN != 0 {
                self.malformed += 1;
                continue;
            }
            for r in self.buf[..n].chunks_exact(RECORD_LEN) {
                let t = u64::from_le_bytes([r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7]]) as i64;
                let offset = *self.offset_us.get_or_insert(now_us as i64 - t);
                out.push(Event {
                    t_us: (t + offset).max(0) as u64,
                    x: u16::from_le_bytes([r[8], r[9]]),
                    y: u16::from_le_bytes([r[10], r[11]]),
                    positive: r[12] == 1,
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datagrams_decode_and_malformed_ones_are_counted() {
        let mut src = UdpEvents::bind("127.0.0.1:0").unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let ev =
            [Event { x: 3, y: 4, t_us: 5_000, positive: true }, Event { x: 9, y: 1, t_us: 7_000, positive: false }];
        let mut bytes = Vec::new();
        encode(&ev, &mut bytes);
        let to = src.local_addr().unwrap();
        tx.send_to(&bytes, to).unwrap();
        tx.send_to(&bytes[..5], to).unwrap();
        let mut out = Vec::new();
        for _ in 0..100 {
            src.poll(100_000, &mut out).unwrap();
            if src.malformed == 1 {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert_eq!(src.malformed, 1);
        assert_eq!(out.len(), 2);
        assert_eq!((out[0].x, out[0].y, out[0].positive, out[0].t_us), (3, 4, true, 100_000));
        assert_eq!((out[1].x, out[1].positive, out[1].t_us), (9, false, 102_000));
    }
}
