//! Errors of the learning crate.

use std::path::PathBuf;

/// What can go wrong while training, loading or evaluating.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    /// A LibTorch call failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// The simulator refused an input.
    #[error(transparent)]
    Sim(#[from] evpilot_sim::SimError),
    /// The event camera refused its input or settings.
    #[error("event camera: {0}")]
    Events(#[from] evpilot_sim::events::EventError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A checkpoint is not a readable safetensors file of the expected kind.
    #[error("checkpoint {path}: {why}")]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        why: String,
    },
    /// A dataset file is missing, torn or corrupted.
    #[error("dataset {path}: {why}")]
    Data {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        why: String,
    },
    /// A named tensor is missing.
    #[error("tensor `{0}` is missing")]
    MissingTensor(String),
    /// A tensor has the wrong number of elements.
    #[error("tensor `{name}` has {got} elements, expected {expected}")]
    Shape {
        /// Tensor name.
        name: String,
        /// Expected element count.
        expected: usize,
        /// Actual element count.
        got: usize,
    },
    /// The policy's observation size does not match the environment's.
    #[error("the policy takes {policy} observation values but the environment gives {env}")]
    ObservationSize {
        /// What the policy expects.
        policy: usize,
        /// What the environment gives.
        env: usize,
    },
    /// A hyperparameter is out of range.
    #[error("{field} = {value} is out of range: {allowed}")]
    Hyper {
        /// Field name.
        field: &'static str,
        /// The value, formatted.
        value: String,
        /// The allowed range.
        allowed: &'static str,
    },
    /// Training batches too small for the encoder's batch norm on these event stacks.
    #[error(
        "{field} = {batch} leaves the encoder's batch norm {} values per channel at its smallest feature map \
         ({}×{} on {}×{} event stacks), fewer than {min}: its gradients blow up; raise {field} or the camera \
         resolution",
        batch * map[0] * map[1], map[0], map[1], stack[0], stack[1]
    )]
    BatchNormValues {
        /// The config field that sets the batch.
        field: &'static str,
        /// Sequences per batch.
        batch: usize,
        /// The smallest feature map, height × width.
        map: [usize; 2],
        /// The event stack, height × width.
        stack: [usize; 2],
        /// The fewest values allowed.
        min: usize,
    },
    /// A parameter's gradient holds NaN or ±inf; the optimiser step was not taken.
    #[error(
        "training diverged at optimiser step {step}: the gradient of `{param}` is not finite \
         (the first such parameter in name order)"
    )]
    NonFiniteGradient {
        /// The optimiser step that was not taken (1 = the first).
        step: i64,
        /// The parameter's name in the var store.
        param: String,
    },
    /// Training produced a non-finite loss or weight.
    #[error("training diverged at update {update}: {what} is not finite")]
    Diverged {
        /// Update index.
        update: usize,
        /// What became non-finite.
        what: &'static str,
    },
}
