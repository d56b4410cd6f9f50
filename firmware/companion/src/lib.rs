//! `evpilot-companion`: the program that flies an exported student on the companion computer (a
//! Jetson, aarch64 Linux). It owns the event sources (AEDAT4 replay, UDP), the vehicle-state sources
//! (MAVLink from the flight controller, UDP from an external positioning system), the command
//! source (configuration, UDP), the serial/UDP links, the deadline-monitored control loop around `evpilot-core`'s policy, failsafe and protocol
//! encoders, and the flight log. It must never redefine a contract `evpilot-core` owns (event stack,
//! action scaling, MSP/MAVLink framing, failsafe, log records), and it never allocates in the loop's
//! policy step.

pub mod command;
pub mod config;
pub mod control;
pub mod events;
pub mod flight_log;
pub mod state;
pub mod transport;
pub mod vehicle;

use thiserror::Error;

/// Why the companion cannot start or go on.
#[derive(Debug, Error)]
pub enum CompanionError {
    /// The configuration file does not parse.
    #[error("companion config: {0}")]
    Toml(String),
    /// A configuration value is out of range.
    #[error("companion config: `{field}` must be {allowed}")]
    Config {
        /// The field.
        field: String,
        /// What it may hold.
        allowed: String,
    },
    /// An I/O operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// A serial port could not be opened or used.
    #[error("serial port {port}: {source}")]
    Serial {
        /// The port.
        port: String,
        /// The error.
        #[source]
        source: serialport::Error,
    },
    /// An AEDAT4 recording could not be read.
    #[error("AEDAT4 {path}: {message}")]
    Aedat {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// The blob does not load or does not fit the configuration.
    #[error("model: {0}")]
    Model(String),
}

/// An I/O error with what was being done.
pub(crate) fn io_error(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> CompanionError {
    let what = what.into();
    move |source| CompanionError::Io { what, source }
}
