//! Bindings of the point-cloud kernels: KD-tree, kNN, FPS, patches, weights, stitching.
use ipfn_core::kdtree::KdTree;
use ipfn_core::stitch as stitching;
use ipfn_core::{coherence, fps, knn, normals, weights};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2,
    PyReadonlyArray3, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::convert::{flat, points3, to_py};

type Idx2<'py> = Bound<'py, PyArray2<i64>>;
type Dist2<'py> = Bound<'py, PyArray2<f32>>;
type Idx1<'py> = Bound<'py, PyArray1<i64>>;
type Dist1<'py> = Bound<'py, PyArray1<f32>>;
type F64s<'py> = Bound<'py, PyArray1<f64>>;
type Points64<'py> = Bound<'py, PyArray2<f64>>;

fn matrix<'py, T: numpy::Element>(
    py: Python<'py>,
    v: Vec<T>,
    rows: usize,
    cols: usize,
) -> PyResult<Bound<'py, PyArray2<T>>> {
    v.into_pyarray(py).reshape([rows, cols])
}

/// A static KD-tree over `(N, 3)` float32 points, built once and queried many times.
#[pyclass(frozen, module = "ipfn_fast._core", name = "KDTree")]
pub struct PyKdTree {
    tree: KdTree,
}

#[pymethods]
impl PyKdTree {
    #[new]
    #[pyo3(signature = (points, num_threads=-1))]
    fn new(py: Python<'_>, points: PyReadonlyArray2<'_, f32>, num_threads: i64) -> PyResult<Self> {
        let pts = points3("points", &points)?;
        let tree = py
            .detach(|| knn::build_tree(pts, num_threads))
            .map_err(to_py)?;
        Ok(PyKdTree { tree })
    }

    /// query(queries (M, 3) float32, k, num_threads=-1) -> (indices (M, k) int64, sq_dists (M, k) float32)
    #[pyo3(signature = (queries, k, num_threads=-1))]
    fn query<'py>(
        &self,
        py: Python<'py>,
        queries: PyReadonlyArray2<'_, f32>,
        k: usize,
        num_threads: i64,
    ) -> PyResult<(Idx2<'py>, Dist2<'py>)> {
        let q = points3("queries", &queries)?;
        let (i, d) = py
            .detach(|| knn::knn(&self.tree, q, k, num_threads))
            .map_err(to_py)?;
        Ok((matrix(py, i, q.len(), k)?, matrix(py, d, q.len(), k)?))
    }

    /// nearest(queries (M, 3) float32, num_threads=-1) -> (indices (M,) int64, sq_dists (M,) float32)
    #[pyo3(signature = (queries, num_threads=-1))]
    fn nearest<'py>(
        &self,
        py: Python<'py>,
        queries: PyReadonlyArray2<'_, f32>,
        num_threads: i64,
    ) -> PyResult<(Idx1<'py>, Dist1<'py>)> {
        let q = points3("queries", &queries)?;
        let (i, d) = py
            .detach(|| knn::nearest(&self.tree, q, num_threads))
            .map_err(to_py)?;
        Ok((i.into_pyarray(py), d.into_pyarray(py)))
    }

    /// build_patches(points (N, 3) float32 — the tree's points, seed_indices (R,) int64,
    /// patch_size, num_threads=-1) -> (patch_indices (R, P) int64, sq_dists (R, P) float32)
    #[pyo3(signature = (points, seed_indices, patch_size, num_threads=-1))]
    fn build_patches<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArray2<'_, f32>,
        seed_indices: PyReadonlyArray1<'_, i64>,
        patch_size: usize,
        num_threads: i64,
    ) -> PyResult<(Idx2<'py>, Dist2<'py>)> {
        let pts = points3("points", &points)?;
        let seeds = flat("seed_indices", &seed_indices)?;
        let (i, d) = py
            .detach(|| knn::build_patches(&self.tree, pts, seeds, patch_size, num_threads))
            .map_err(to_py)?;
        Ok((
            matrix(py, i, seeds.len(), patch_size)?,
            matrix(py, d, seeds.len(), patch_size)?,
        ))
    }

    /// farthest_point_sampling(n, start=0) -> (n,) int64: exact FPS of the tree's points,
    /// the same sequence as the free `farthest_point_sampling`, without building a second
    /// tree. Serial (each step touches a few nodes), so there is no `num_threads`.
    #[pyo3(signature = (n, start=0))]
    fn farthest_point_sampling<'py>(
        &self,
        py: Python<'py>,
        n: usize,
        start: usize,
    ) -> PyResult<Bound<'py, PyArray1<i64>>> {
        let out = py
            .detach(|| fps::fps_on_tree(&self.tree, n, start))
            .map_err(to_py)?;
        Ok(out.into_pyarray(py))
    }

    /// Number of points in the tree.
    fn __len__(&self) -> usize {
        self.tree.len()
    }
}

/// farthest_point_sampling(points (N, 3) float32, n, start=0, num_threads=-1) -> (n,) int64
#[pyfunction]
#[pyo3(signature = (points, n, start=0, num_threads=-1))]
fn farthest_point_sampling<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'_, f32>,
    n: usize,
    start: usize,
    num_threads: i64,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let pts = points3("points", &points)?;
    let out = py
        .detach(|| fps::farthest_point_sampling(pts, n, start, num_threads))
        .map_err(to_py)?;
    Ok(out.into_pyarray(py))
}

/// project_on_normals(before (N, 3) float32, after (N, 3) float32, k, num_threads=-1)
///     -> (N, 3) float32: each move kept along the normal of `after` (PCA of k neighbours)
#[pyfunction]
#[pyo3(signature = (before, after, k, num_threads=-1))]
fn project_on_normals<'py>(
    py: Python<'py>,
    before: PyReadonlyArray2<'_, f32>,
    after: PyReadonlyArray2<'_, f32>,
    k: usize,
    num_threads: i64,
) -> PyResult<Dist2<'py>> {
    let b = points3("before", &before)?;
    let a = points3("after", &after)?;
    let out = py
        .detach(|| normals::project_on_normals(b, a, k, num_threads))
        .map_err(to_py)?;
    let n = out.len();
    matrix(py, out.into_iter().flatten().collect(), n, 3)
}

/// coherence_revert(before (N, 3) float64, after (N, 3) float64, k, num_threads=-1)
///     -> (N, 3) float64: each move shortened by the share of it that its k neighbours in
/// `after` make too (`ipfn_fast.pipeline.coherence_revert`); `after` back where N <= k
#[pyfunction]
#[pyo3(signature = (before, after, k, num_threads=-1))]
fn coherence_revert<'py>(
    py: Python<'py>,
    before: PyReadonlyArray2<'_, f64>,
    after: PyReadonlyArray2<'_, f64>,
    k: usize,
    num_threads: i64,
) -> PyResult<Points64<'py>> {
    // One message for both shapes: a mismatch is a property of the pair.
    if before.shape() != after.shape() || after.shape()[1] != 3 {
        let (b, a) = (before.shape(), after.shape());
        return Err(pyo3::exceptions::PyValueError::new_err(format!(
            "before ({}, {}) and after ({}, {}) must both be (N, 3) arrays of the same N",
            b[0], b[1], a[0], a[1]
        )));
    }
    if k < 1 {
        return Err(pyo3::exceptions::PyValueError::new_err(format!(
            "k must be >= 1, got {k}"
        )));
    }
    let b = points3("before", &before)?;
    let a = points3("after", &after)?;
    let out = py
        .detach(|| coherence::coherence_revert(b, a, k, num_threads))
        .map_err(to_py)?;
    let n = out.len();
    // The same buffer as (3N,): no copy of the output.
    matrix(py, out.into_flattened(), n, 3)
}

/// The `(Q, k)` neighbour arrays of the quadric fits as flat slices and `k`: one shape for
/// both, and `queries` rows when there are query points.
fn neighbour_arrays<'a>(
    idx: &'a PyReadonlyArray2<'_, i64>,
    d2: &'a PyReadonlyArray2<'_, f32>,
    queries: Option<usize>,
) -> PyResult<(&'a [i64], &'a [f32], usize)> {
    if idx.shape() != d2.shape() || queries.is_some_and(|q| idx.shape()[0] != q) {
        let rows = queries.map_or(String::new(), |q| format!(" with Q = {q} queries"));
        return Err(pyo3::exceptions::PyValueError::new_err(format!(
            "idx {:?} and d2 {:?} must be (Q, k) arrays of the same shape{rows}",
            idx.shape(),
            d2.shape()
        )));
    }
    Ok((flat("idx", idx)?, flat("d2", d2)?, idx.shape()[1]))
}

/// quadric_variances(points (N, 3) float32, idx (Q, k) int64, d2 (Q, k) float32, radius2,
///     min_neighbours, num_threads=-1) -> (Q,) float64: residual variances of quadric
/// height fits in each query's ball (`ipfn_fast.noise.estimate_noise`'s measurement)
#[pyfunction]
#[pyo3(signature = (points, idx, d2, radius2, min_neighbours, num_threads=-1))]
fn quadric_variances<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'_, f32>,
    idx: PyReadonlyArray2<'_, i64>,
    d2: PyReadonlyArray2<'_, f32>,
    radius2: f32,
    min_neighbours: usize,
    num_threads: i64,
) -> PyResult<Bound<'py, numpy::PyArray1<f64>>> {
    let p = points3("points", &points)?;
    let (i, d, k) = neighbour_arrays(&idx, &d2, None)?;
    let out = py
        .detach(|| normals::quadric_variances(p, i, d, k, radius2, min_neighbours, num_threads))
        .map_err(to_py)?;
    Ok(out.into_pyarray(py))
}

/// quadric_moments(points (N, 3) float32, idx (Q, k) int64, d2 (Q, k) float32, radius2,
///     min_neighbours, num_threads=-1) -> ((Q,) float64, (Q,) float64): the variances of
/// `quadric_variances` and the kurtosis m4 / m2^2 of the same fits' residuals (NaN where
/// they are all 0; about 3 for Gaussian noise, about 1 for two sheets in one ball)
#[pyfunction]
#[pyo3(signature = (points, idx, d2, radius2, min_neighbours, num_threads=-1))]
fn quadric_moments<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'_, f32>,
    idx: PyReadonlyArray2<'_, i64>,
    d2: PyReadonlyArray2<'_, f32>,
    radius2: f32,
    min_neighbours: usize,
    num_threads: i64,
) -> PyResult<(F64s<'py>, F64s<'py>)> {
    let p = points3("points", &points)?;
    let (i, d, k) = neighbour_arrays(&idx, &d2, None)?;
    let (var, kurt) = py
        .detach(|| normals::quadric_moments(p, i, d, k, radius2, min_neighbours, num_threads))
        .map_err(to_py)?;
    Ok((var.into_pyarray(py), kurt.into_pyarray(py)))
}

/// quadric_projections(points (N, 3) float32, queries (Q, 3) float32, idx (Q, k) int64,
///     d2 (Q, k) float32, radius2, min_neighbours, num_threads=-1)
///     -> ((Q, 3) float32, (Q,) float64): each query moved along the normal onto the quadric
/// fitted to its neighbours (the fits of `quadric_variances`), and the fits' variances
#[pyfunction]
#[pyo3(signature = (points, queries, idx, d2, radius2, min_neighbours, num_threads=-1))]
#[allow(clippy::too_many_arguments)]
fn quadric_projections<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'_, f32>,
    queries: PyReadonlyArray2<'_, f32>,
    idx: PyReadonlyArray2<'_, i64>,
    d2: PyReadonlyArray2<'_, f32>,
    radius2: f32,
    min_neighbours: usize,
    num_threads: i64,
) -> PyResult<(Dist2<'py>, Bound<'py, numpy::PyArray1<f64>>)> {
    let p = points3("points", &points)?;
    let q = points3("queries", &queries)?;
    let (i, d, k) = neighbour_arrays(&idx, &d2, Some(q.len()))?;
    let (moved, var) = py
        .detach(|| {
            normals::quadric_projections(p, q, i, d, k, radius2, min_neighbours, num_threads)
        })
        .map_err(to_py)?;
    let n = moved.len();
    Ok((
        matrix(py, moved.into_iter().flatten().collect(), n, 3)?,
        var.into_pyarray(py),
    ))
}

/// patch_weights(sq_dists (R, P) float32, support, num_threads=-1) -> (R, P) float32
#[pyfunction]
#[pyo3(signature = (sq_dists, support, num_threads=-1))]
fn patch_weights<'py>(
    py: Python<'py>,
    sq_dists: PyReadonlyArray2<'_, f32>,
    support: f32,
    num_threads: i64,
) -> PyResult<Dist2<'py>> {
    let (r, p) = (sq_dists.shape()[0], sq_dists.shape()[1]);
    let d = flat("sq_dists", &sq_dists)?;
    let w = py
        .detach(|| weights::patch_weights(d, p, support, num_threads))
        .map_err(to_py)?;
    matrix(py, w, r, p)
}

/// stitch(patch_indices (R, P) int64, weights (R, P) float32, patch_values (R, P, C) float32,
/// n_points, num_threads=-1) -> (values (N, C) float32, owner (N,) int64)
#[pyfunction]
#[pyo3(signature = (patch_indices, weights, patch_values, n_points, num_threads=-1))]
fn stitch<'py>(
    py: Python<'py>,
    patch_indices: PyReadonlyArray2<'_, i64>,
    weights: PyReadonlyArray2<'_, f32>,
    patch_values: PyReadonlyArray3<'_, f32>,
    n_points: usize,
    num_threads: i64,
) -> PyResult<(Dist2<'py>, Bound<'py, PyArray1<i64>>)> {
    let s = patch_values.shape();
    let shape = (s[0], s[1], s[2]);
    if patch_indices.shape() != [s[0], s[1]] || weights.shape() != [s[0], s[1]] {
        return Err(pyo3::exceptions::PyValueError::new_err(format!(
            "patch_indices {:?} and weights {:?} must have shape (R, P) = ({}, {}) of patch_values",
            patch_indices.shape(),
            weights.shape(),
            s[0],
            s[1]
        )));
    }
    let idx = flat("patch_indices", &patch_indices)?;
    let w = flat("weights", &weights)?;
    let v = flat("patch_values", &patch_values)?;
    let (values, owner) = py
        .detach(|| stitching::stitch(idx, w, v, shape, n_points, num_threads))
        .map_err(to_py)?;
    Ok((
        matrix(py, values, n_points, shape.2)?,
        owner.into_pyarray(py),
    ))
}

/// batched_knn(points (B, P, D) float32, k, exclude_self=True, num_threads=-1) -> (B, P, k) int64
#[pyfunction]
#[pyo3(signature = (points, k, exclude_self=true, num_threads=-1))]
fn batched_knn<'py>(
    py: Python<'py>,
    points: PyReadonlyArray3<'_, f32>,
    k: usize,
    exclude_self: bool,
    num_threads: i64,
) -> PyResult<Bound<'py, PyArray3<i64>>> {
    let s = points.shape();
    let shape = (s[0], s[1], s[2]);
    let x = flat("points", &points)?;
    let out = py
        .detach(|| knn::batched_knn(x, shape, k, exclude_self, num_threads))
        .map_err(to_py)?;
    out.into_pyarray(py).reshape([shape.0, shape.1, k])
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyKdTree>()?;
    m.add_function(wrap_pyfunction!(farthest_point_sampling, m)?)?;
    m.add_function(wrap_pyfunction!(patch_weights, m)?)?;
    m.add_function(wrap_pyfunction!(stitch, m)?)?;
    m.add_function(wrap_pyfunction!(project_on_normals, m)?)?;
    m.add_function(wrap_pyfunction!(coherence_revert, m)?)?;
    m.add_function(wrap_pyfunction!(quadric_variances, m)?)?;
    m.add_function(wrap_pyfunction!(quadric_moments, m)?)?;
    m.add_function(wrap_pyfunction!(quadric_projections, m)?)?;
    m.add_function(wrap_pyfunction!(batched_knn, m)?)?;
    Ok(())
}
