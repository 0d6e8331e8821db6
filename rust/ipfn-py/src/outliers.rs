//! Bindings of `ipfn_core::outliers`: Open3D-exact statistical and radius outlier masks.
//!
//! Python (`ipfn_fast.outliers`) coerces points to C-contiguous float64 and checks the
//! parameters; here the shape is checked again and the GIL is released around the kernel.
use ipfn_core::outliers;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use crate::convert::{points3, to_py};

type Keep<'py> = Bound<'py, PyArray1<bool>>;

/// statistical_outliers(points (N, 3) float64, k, std_ratio, num_threads=-1)
/// -> (keep (N,) bool, mean_distances (N,) float64, threshold float)
#[pyfunction]
#[pyo3(signature = (points, k, std_ratio, num_threads=-1))]
fn statistical_outliers<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'_, f64>,
    k: usize,
    std_ratio: f64,
    num_threads: i64,
) -> PyResult<(Keep<'py>, Bound<'py, PyArray1<f64>>, f64)> {
    let pts = points3("points", &points)?;
    let res = py
        .detach(|| outliers::statistical_outliers(pts, k, std_ratio, num_threads))
        .map_err(to_py)?;
    Ok((
        res.keep.into_pyarray(py),
        res.mean_distances.into_pyarray(py),
        res.threshold,
    ))
}

/// radius_outliers(points (N, 3) float64, radius, min_points, num_threads=-1) -> keep (N,) bool
#[pyfunction]
#[pyo3(signature = (points, radius, min_points, num_threads=-1))]
fn radius_outliers<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'_, f64>,
    radius: f64,
    min_points: usize,
    num_threads: i64,
) -> PyResult<Keep<'py>> {
    let pts = points3("points", &points)?;
    let keep = py
        .detach(|| outliers::radius_outliers(pts, radius, min_points, num_threads))
        .map_err(to_py)?;
    Ok(keep.into_pyarray(py))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(statistical_outliers, m)?)?;
    m.add_function(wrap_pyfunction!(radius_outliers, m)?)?;
    Ok(())
}
