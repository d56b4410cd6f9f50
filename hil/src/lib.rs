//! `evpilot-hil`: closes the loop the way the aircraft does — policy command → protocol bytes → a
//! simulated flight controller → the simulator's motors — so that what flies in SIL is what flies on
//! the drone. It owns the simulated flight controller, the (faulty) links and the closed-loop runner;
//! it never bypasses the byte-level protocol between the companion side and the flight controller.
//! Two modes: in-process ([`closed_loop`]) and process-level ([`process`], the real companion binary).

pub mod blob_pilot;
pub mod closed_loop;
pub mod fault_check;
pub mod fc;
pub mod fc_config;
pub mod link;
pub mod mav_fc;
pub mod process;
pub mod rate_pid;
pub mod sitl;
pub mod sitl_bridge;
pub mod sitl_fc;

use thiserror::Error;

/// A closed-loop flight that cannot go on.
#[derive(Debug, Error)]
pub enum HilError {
    /// The simulator refused a step.
    #[error(transparent)]
    Sim(#[from] evpilot_sim::SimError),
    /// The event camera failed.
    #[error(transparent)]
    Events(#[from] evpilot_sim::events::EventError),
    /// The policy could not produce an action.
    #[error("policy: {0}")]
    Policy(String),
    /// The companion process or its links failed (process-level loop).
    #[error("process-level loop: {0}")]
    Process(String),
    /// A flight-controller setting out of range (`[fc]` of the run config).
    #[error("config: {0}")]
    Config(String),
}
