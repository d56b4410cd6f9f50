//! `evpilot-sim`: the headless forest simulator. It owns quadrotor dynamics (Flightmare-equivalent),
//! Poisson forests with a spatial grid, the teacher's exact distance-map sensor, the teacher reward,
//! single and vectorised environments, the paper's test forests and trajectory output.
//!
//! Model and data are kept apart as in MuJoCo: immutable models (`QuadModel`, `Forest`, `SimConfig`)
//! and mutable states, stepped by functions taking `(&Model, &mut State)`. It must never link libtorch,
//! never read the wall clock or an unseeded random source in a simulation path, and never give different
//! bytes for the same seed, whatever the thread count.

pub mod config;
pub mod controller;
pub mod distance_map;
pub mod dynamics;
pub mod env;
pub mod error;
pub mod events;
pub mod fast_math;
pub mod forest;
pub mod math;
pub mod nearby;
pub mod observation;
pub mod plot;
pub mod policy;
pub mod render;
pub mod reward;
pub mod testset;
pub mod trajectory;
pub mod vec_env;

pub use config::SimConfig;
pub use env::{DoneReason, Env, EnvModel, EpisodeStats, Scenario};
pub use error::{ConfigError, SimError};
pub use policy::Policy;
pub use vec_env::VecEnv;
