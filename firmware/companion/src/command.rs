//! The commanded velocity over UDP: `evpilot_core::wire` command datagrams from a ground station or
//! a mission script; the newest one holds until the next.

use std::net::UdpSocket;

use evpilot_core::wire::decode_command;

use crate::{CompanionError, io_error};

/// A bound, non-blocking command socket.
pub struct UdpCommand {
    socket: UdpSocket,
    /// Datagrams of the wrong length or with non-finite values.
    pub malformed: u64,
}

impl UdpCommand {
    /// Binds `addr`.
    pub fn bind(addr: &str) -> Result<Self, CompanionError> {
        let socket = UdpSocket::bind(addr).map_err(io_error(format!("binding the command socket {addr}")))?;
        socket.set_nonblocking(true).map_err(io_error("command socket"))?;
        Ok(Self { socket, malformed: 0 })
    }

    /// The bound address.
    pub fn local_addr(&self) -> Result<std::net::SocketAddr, CompanionError> {
        self.socket.local_addr().map_err(io_error("command socket"))
    }

    /// The newest command waiting, if any.
    pub fn poll(&mut self) -> Result<Option<[f32; 3]>, CompanionError> {
        let mut buf = [0u8; 64];
        let mut newest = None;
        loop {
            match self.socket.recv(&mut buf) {
                Ok(n) => match decode_command(&buf[..n]) {
                    Some(c) => newest = Some(c),
                    None => self.malformed += 1,
                },
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(newest),
                Err(e) => return Err(io_error("receiving commands")(e)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evpilot_core::wire::encode_command;

    #[test]
    fn the_newest_command_wins_and_bad_ones_are_counted() {
        let mut rx = UdpCommand::bind("127.0.0.1:0").unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        let to = rx.local_addr().unwrap();
        tx.send_to(&encode_command(1, [3.0, 0.0, 0.0]), to).unwrap();
        tx.send_to(&encode_command(2, [4.0, 1.0, 0.0]), to).unwrap();
        tx.send_to(&[0u8; 7], to).unwrap();
        let mut got = None;
        for _ in 0..200 {
            got = rx.poll().unwrap().or(got);
            if rx.malformed == 1 {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert_eq!((got, rx.malformed), (Some([4.0, 1.0, 0.0]), 1));
        assert_eq!(rx.poll().unwrap(), None, "nothing new");
    }
}
