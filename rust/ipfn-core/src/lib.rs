//! Pure-Rust kernels of ipfn_fast (no pyo3): KD-tree kNN, farthest point sampling,
//! Gaussian patch weights, argmax stitching and evaluation metrics.
pub mod error;

pub use error::{IpfnError, Result};
