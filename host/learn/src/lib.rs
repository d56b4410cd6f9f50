//! Training for evpilot.
//!
//! Owns the networks, the PPO state teacher, evaluation on the paper's test forests, and (later) the
//! offline event dataset, offline training and online approximate imitation learning. It is the only
//! library crate that links LibTorch (through tch); weights leave it as safetensors so that nothing
//! downstream needs LibTorch. It never renders inside the online phase.

pub mod adam;
pub mod checkpoint;
pub mod error;
pub mod mlp;
pub mod normalize;
pub mod ppo;
pub mod sgdr;
pub mod task;
pub mod teacher;

pub use error::LearnError;
