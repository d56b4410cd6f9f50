//! `evpilot-export`: turns trained networks into the fixed-point weight blob that `evpilot-core` runs.
//! It owns calibration, quantisation and the blob writer (and later the ONNX writer); it never links
//! libtorch (weights arrive as safetensors) and never writes a blob the core's parser would reject.

pub mod blob_writer;
pub mod graph;
pub mod lower;
pub mod onnx;
pub mod quantize;
pub mod split;
pub mod student;

pub use blob_writer::{BlobBuilder, BlobWriteError};
