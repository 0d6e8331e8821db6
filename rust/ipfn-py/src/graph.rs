//! Binding of the fused feature-space kNN graph (`ipfn_core::feature_knn`).
use ipfn_core::feature_knn as core_knn;
use numpy::{IntoPyArray, PyArray3, PyArrayMethods, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::convert::{flat, to_py};

/// feature_knn(features (B, N, F) float32, k, num_threads=-1) -> (B, N, k) int64
///
/// The k nearest other points of every point of each patch by squared Euclidean distance
/// in feature space, nearest first, ties to the lower index; the point itself is excluded
/// by index, NaN distances rank last.
#[pyfunction]
#[pyo3(signature = (features, k, num_threads=-1))]
fn feature_knn<'py>(
    py: Python<'py>,
    features: PyReadonlyArray3<'_, f32>,
    k: i64,
    num_threads: i64,
) -> PyResult<Bound<'py, PyArray3<i64>>> {
    let s = features.shape();
    let shape = (s[0], s[1], s[2]);
    if s.contains(&0) {
        return Err(PyValueError::new_err(format!(
            "features must be a non-empty (B, N, F) array, got {shape:?}"
        )));
    }
    if k < 1 || k as u64 >= shape.1 as u64 {
        return Err(PyValueError::new_err(format!(
            "k must be between 1 and the number of other points in a patch ({}), got {k}",
            shape.1.saturating_sub(1)
        )));
    }
    let k = k as usize;
    let x = flat("features", &features)?;
    let out = py
        .detach(|| core_knn::feature_knn(x, shape, k, num_threads))
        .map_err(to_py)?;
    out.into_pyarray(py).reshape([shape.0, shape.1, k])
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(feature_knn, m)?)?;
    Ok(())
}
