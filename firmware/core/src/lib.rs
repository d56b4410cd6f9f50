//! `evpilot-core`: the contracts every other evpilot crate shares, in a `#![no_std]` crate that never
//! allocates and never panics, so that the simulator, the trainer, the exporter and the flight computer
//! agree bit for bit.
//!
//! It owns: the action scaling (how a policy's [-1, 1]⁴ output maps to collective thrust and body
//! rates); the event-stack contract (events → policy input tensor); the int8 requantisation rule, the
//! kernels, the weight blob with its interpreter over a caller's arena and the policy step; MSP framing with the
//! thrust/rates → Betaflight RC mapping; MAVLink 2 for PX4/ArduPilot; the failsafe state machine; the flight-log record format; and the companion's UDP wire formats.
//! It must never depend on another evpilot crate, use `alloc`, or contain a code path that panics.
#![no_std]
#![deny(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

pub mod action;
pub mod blob;
mod cpu;
pub mod event_stack;
pub mod failsafe;
pub mod flight_log;
pub mod kernels;
pub mod mav;
pub mod msp;
pub mod policy;
pub mod quant;
pub mod rc;
pub mod wire;

pub use action::{ActionScaling, CtbrCommand, NonFiniteAction};
