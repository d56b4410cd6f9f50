//! Training for evpilot.
//!
//! Owns the networks, the PPO state teacher, evaluation on the paper's test forests, and (later) the
//! offline event dataset, offline training and online approximate imitation learning. It is the only
//! library crate that links LibTorch (through tch); weights leave it as safetensors so that nothing
//! downstream needs LibTorch. It never renders inside the online phase.

pub mod action_noise;
pub mod adam;
pub mod approx_pilot;
pub mod bar_chart;
pub mod checkpoint;
pub mod curve;
pub mod dagger;
pub mod dataset;
pub mod error;
pub mod eval;
pub mod event_pilot;
pub mod lead_in;
#[cfg(feature = "hdf5")]
pub mod m3ed;
pub mod mlp;
pub mod normalize;
pub mod offline;
pub mod online;
pub mod phases;
pub mod ppo;
pub mod real;
pub mod round_state;
pub mod sequences;
pub mod sgdr;
pub mod signed_rank;
pub mod student;
pub mod student_model;
pub mod task;
pub mod teacher;
pub mod teacher_train;

pub use error::LearnError;

/// Runs `f` with LibTorch's global generator seeded to `seed`, holding a process-wide lock so that
/// concurrent initialisations (tests run in parallel threads) cannot interleave their draws.
pub fn with_torch_seed<T>(seed: u64, f: impl FnOnce() -> T) -> T {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = LOCK.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    tch::manual_seed(seed as i64);
    f()
}
