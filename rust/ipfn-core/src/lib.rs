//! Pure-Rust kernels of ipfn_fast (no pyo3): KD-tree kNN, farthest point sampling,
//! Gaussian patch weights, argmax stitching, the denoising policy's per-point steps (normal
//! projection, coherence revert), evaluation metrics, outlier removal and the LZF codec of
//! compressed PCD files.
//!
//! Conventions: points are `[f32; 3]` (`[f64; 3]` for metrics and outliers) in any units;
//! squared distances are in those units squared; indices are into the caller's point array.
//! Every kernel takes `num_threads` (-1 = all cores, 0 or 1 = serial) and gives the same
//! result for every thread count.
pub mod coherence;
pub mod edge;
pub mod edge_fused;
pub mod edge_train;
pub mod error;
pub mod feature_knn;
pub mod fps;
pub mod kdtree;
pub mod knn;
pub mod lzf;
pub mod metrics;
pub mod normals;
pub mod outliers;
pub mod pool;
pub mod stitch;
pub mod validate;
pub mod weights;

pub use error::{IpfnError, Result};
