//! Bindings of `ipfn_core::metrics`: squared nearest-neighbour and point-triangle distances.
//!
//! Python (`ipfn_fast.metrics`) coerces inputs to C-contiguous float64 / int64 and applies
//! the unit-sphere normalisation; here shapes are checked again and the GIL is released
//! around every kernel.
use ipfn_core::metrics;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::convert::to_py;

/// Borrows an `(n, cols)` C-contiguous array as a flat slice, naming the argument on error.
fn flat<'a, T: numpy::Element>(
    name: &str,
    arr: &'a PyReadonlyArray2<'_, T>,
    cols: usize,
) -> PyResult<&'a [T]> {
    let shape = arr.shape();
    if shape[1] != cols {
        return Err(PyValueError::new_err(format!(
            "{name} must have shape (n, {cols}); got ({}, {})",
            shape[0], shape[1]
        )));
    }
    // Shared check: `as_slice` alone would also accept (and transpose) Fortran order.
    crate::convert::flat(name, arr)
}

/// nn_sq_dists(src, dst, num_threads=-1) -> (n,) float64: squared distance from each row of
/// `src` (n, 3) float64 to its nearest row of `dst` (m, 3) float64.
#[pyfunction]
#[pyo3(signature = (src, dst, num_threads=-1))]
fn nn_sq_dists<'py>(
    py: Python<'py>,
    src: PyReadonlyArray2<'py, f64>,
    dst: PyReadonlyArray2<'py, f64>,
    num_threads: i64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let s = flat("src", &src, 3)?;
    let d = flat("dst", &dst, 3)?;
    let out = py
        .detach(|| metrics::nn_sq_dists(s, d, num_threads))
        .map_err(to_py)?;
    Ok(out.into_pyarray(py))
}

/// point_to_triangle_sq_dists(points, vertices, faces, min_triangle_area=0.0, num_threads=-1)
/// -> (n,) float64: squared distance from each point to the nearest triangle.
#[pyfunction]
#[pyo3(signature = (points, vertices, faces, min_triangle_area=0.0, num_threads=-1))]
fn point_to_triangle_sq_dists<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    vertices: PyReadonlyArray2<'py, f64>,
    faces: PyReadonlyArray2<'py, i64>,
    min_triangle_area: f64,
    num_threads: i64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let p = flat("points", &points, 3)?;
    let v = flat("vertices", &vertices, 3)?;
    let f = flat("faces", &faces, 3)?;
    let out = py
        .detach(|| metrics::point_to_triangle_sq_dists(p, v, f, min_triangle_area, num_threads))
        .map_err(to_py)?;
    Ok(out.into_pyarray(py))
}

/// triangle_to_point_sq_dists(vertices, faces, points, min_triangle_area=0.0, num_threads=-1)
/// -> (f,) float64: squared distance from each triangle to the nearest point.
#[pyfunction]
#[pyo3(signature = (vertices, faces, points, min_triangle_area=0.0, num_threads=-1))]
fn triangle_to_point_sq_dists<'py>(
    py: Python<'py>,
    vertices: PyReadonlyArray2<'py, f64>,
    faces: PyReadonlyArray2<'py, i64>,
    points: PyReadonlyArray2<'py, f64>,
    min_triangle_area: f64,
    num_threads: i64,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let v = flat("vertices", &vertices, 3)?;
    let f = flat("faces", &faces, 3)?;
    let p = flat("points", &points, 3)?;
    let out = py
        .detach(|| metrics::triangle_to_point_sq_dists(v, f, p, min_triangle_area, num_threads))
        .map_err(to_py)?;
    Ok(out.into_pyarray(py))
}

/// Adds the metric kernels to `ipfn_fast._core`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(nn_sq_dists, m)?)?;
    m.add_function(wrap_pyfunction!(point_to_triangle_sq_dists, m)?)?;
    m.add_function(wrap_pyfunction!(triangle_to_point_sq_dists, m)?)?;
    Ok(())
}
