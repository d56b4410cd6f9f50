//! The one policy interface used by evaluation, DAgger and SIL: observation in (the whole [`Env`], so a
//! state policy reads its observation and an event policy renders from the state), normalised action
//! out, and a reset of any recurrent state at each episode start.

use crate::env::Env;

/// A controller of one environment.
pub trait Policy {
    /// Clears recurrent state; called before every episode.
    fn reset(&mut self);
    /// The normalised action ([-1, 1]⁴: thrust, roll, pitch, yaw rate) for `env`'s current state.
    fn act(&mut self, env: &Env) -> [f32; 4];
}
