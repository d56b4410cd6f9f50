//! The byte link to the flight controller: a serial port or a UDP socket, written whole frames at a
//! time and read without blocking.

use std::io::{ErrorKind, Read, Write};
use std::net::UdpSocket;
use std::time::Duration;

use crate::config::{FcConfig, TransportKind};
use crate::{CompanionError, io_error};

/// An open link.
pub enum Transport {
    /// A serial port.
    Serial {
        /// The device path.
        port_name: String,
        /// The port.
        port: Box<dyn serialport::SerialPort>,
    },
    /// A UDP socket sending to one remote.
    Udp {
        /// The socket (non-blocking).
        socket: UdpSocket,
        /// The flight controller's address.
        remote: String,
    },
}

impl Transport {
    /// Opens the link `[fc]` describes.
    pub fn open(cfg: &FcConfig) -> Result<Self, CompanionError> {
        match cfg.transport {
            TransportKind::Serial => {
                let port_name = cfg.port.clone().unwrap_or_default();
                let port = serialport::new(&port_name, cfg.baud)
                    .timeout(Duration::ZERO)
                    .open()
                    .map_err(|source| CompanionError::Serial { port: port_name.clone(), source })?;
                Ok(Self::Serial { port_name, port })
            }
            TransportKind::Udp => {
                let bind = cfg.bind.clone().unwrap_or_default();
                let socket = UdpSocket::bind(&bind).map_err(io_error(format!("binding the FC socket {bind}")))?;
                socket.set_nonblocking(true).map_err(io_error("FC socket"))?;
                Ok(Self::Udp { socket, remote: cfg.remote.clone().unwrap_or_default() })
            }
        }
    }

    /// Sends `bytes`.
    pub fn send(&mut self, bytes: &[u8]) -> Result<(), CompanionError> {
        match self {
            Self::Serial { port_name, port } => {
                port.write_all(bytes).map_err(io_error(format!("writing to {port_name}")))?;
                port.flush().map_err(io_error(format!("flushing {port_name}")))
            }
            Self::Udp { socket, remote } => {
                socket.send_to(bytes, remote.as_str()).map_err(io_error(format!("sending to {remote}")))?;
                Ok(())
            }
        }
    }

    /// Reads what has arrived into `buf` without waiting; returns the byte count (0: nothing).
    pub fn receive(&mut self, buf: &mut [u8]) -> Result<usize, CompanionError> {
        let r = match self {
            Self::Serial { port, .. } => port.read(buf),
            Self::Udp { socket, .. } => socket.recv(buf),
        };
        match r {
            Ok(n) => Ok(n),
            // Nothing yet; or (UDP) the flight controller's port was closed when we last sent, which the
            // link timeout handles.
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted | ErrorKind::ConnectionRefused
                ) =>
            {
                Ok(0)
            }
            Err(e) => Err(io_error("reading from the flight controller")(e)),
        }
    }
}
