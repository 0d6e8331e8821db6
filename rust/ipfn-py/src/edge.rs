//! Binding of the fused EdgeConv's memory-bound kernels (`ipfn_core::edge`).
//!
//! Arrays are float32, or bfloat16 passed as their `int16` bit patterns (PyTorch:
//! `tensor.view(torch.int16).numpy()`); all arrays of one call share the precision. The
//! outputs are written in place (views of preallocated PyTorch buffers).
use ipfn_core::edge::{self as core_edge, Bf16, EdgeRows, Lane};
use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyReadwriteArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::convert::{flat, to_py};

#[derive(FromPyObject)]
enum Ro2<'py> {
    F32(PyReadonlyArray2<'py, f32>),
    Bf16(PyReadonlyArray2<'py, i16>),
}

#[derive(FromPyObject)]
enum Ro1<'py> {
    F32(PyReadonlyArray1<'py, f32>),
    Bf16(PyReadonlyArray1<'py, i16>),
}

#[derive(FromPyObject)]
enum Rw2<'py> {
    F32(PyReadwriteArray2<'py, f32>),
    Bf16(PyReadwriteArray2<'py, i16>),
}

fn mixed() -> PyErr {
    PyValueError::new_err(
        "per_point, the outputs (and bias) must all be float32 or all bfloat16 as int16 bit \
         patterns",
    )
}

fn as_bf16(x: &[i16]) -> &[Bf16] {
    // SAFETY: Bf16 is repr(transparent) over u16, which has i16's size and alignment.
    unsafe { std::slice::from_raw_parts(x.as_ptr().cast::<Bf16>(), x.len()) }
}

fn as_bf16_mut(x: &mut [i16]) -> &mut [Bf16] {
    // SAFETY: as in `as_bf16`; the borrow is unique.
    unsafe { std::slice::from_raw_parts_mut(x.as_mut_ptr().cast::<Bf16>(), x.len()) }
}

fn rw_slice<'a, T: numpy::Element>(
    name: &str,
    arr: &'a mut PyReadwriteArray2<'_, T>,
) -> PyResult<&'a mut [T]> {
    if !arr.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{name} must be C-contiguous"
        )));
    }
    arr.as_slice_mut()
        .map_err(|_| PyValueError::new_err(format!("{name} must be C-contiguous")))
}

fn width_of(per_point: &[usize]) -> PyResult<usize> {
    if !per_point[1].is_multiple_of(3) || per_point[1] == 0 {
        return Err(PyValueError::new_err(format!(
            "per_point must have 3 F columns ([centre | neighbour | node]), got {}",
            per_point[1]
        )));
    }
    Ok(per_point[1] / 3)
}

#[allow(clippy::too_many_arguments)]
fn relu_typed<T: Lane>(
    py: Python<'_>,
    pp: &[T],
    index: &[i64],
    width: usize,
    n: usize,
    k: usize,
    start: usize,
    stop: usize,
    edges: &mut [T],
    num_threads: i64,
) -> PyResult<()> {
    let rows = EdgeRows {
        width,
        n,
        k,
        start,
        stop,
    };
    py.detach(|| core_edge::edge_relu(pp, index, rows, edges, num_threads))
        .map_err(to_py)
}

/// edge_relu(per_point (R, 3F), index (R, k) int64, n, start, stop, edges (M, F),
/// num_threads=1) -> None
///
/// Rows ``start..stop`` of a fused EdgeConv's edge tensor, written into ``edges``
/// (``M = (stop - start) k`` rows): ``edges[(r - start) k + j] = ReLU(c_r + n_m)`` with
/// ``[c | n | node] = per_point`` and ``m = (r // n) n + index[r, j]`` (indices local to
/// patches of ``n`` points).
#[pyfunction]
#[pyo3(signature = (per_point, index, n, start, stop, edges, num_threads=1))]
#[allow(clippy::too_many_arguments)]
fn edge_relu(
    py: Python<'_>,
    per_point: Ro2<'_>,
    index: PyReadonlyArray2<'_, i64>,
    n: usize,
    start: usize,
    stop: usize,
    edges: Rw2<'_>,
    num_threads: i64,
) -> PyResult<()> {
    let k = index.shape()[1];
    let idx = flat("index", &index)?;
    match (per_point, edges) {
        (Ro2::F32(pp), Rw2::F32(mut out)) => {
            let width = width_of(pp.shape())?;
            check_width("edges", out.shape()[1], width)?;
            let pp = flat("per_point", &pp)?;
            let out = rw_slice("edges", &mut out)?;
            relu_typed(py, pp, idx, width, n, k, start, stop, out, num_threads)
        }
        (Ro2::Bf16(pp), Rw2::Bf16(mut out)) => {
            let width = width_of(pp.shape())?;
            check_width("edges", out.shape()[1], width)?;
            let pp = as_bf16(flat("per_point", &pp)?);
            let out = as_bf16_mut(rw_slice("edges", &mut out)?);
            relu_typed(py, pp, idx, width, n, k, start, stop, out, num_threads)
        }
        _ => Err(mixed()),
    }
}

fn check_width(name: &str, got: usize, width: usize) -> PyResult<()> {
    if got != width {
        return Err(PyValueError::new_err(format!(
            "{name} must have F = {width} columns (per_point has 3 F), got {got}"
        )));
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn max_typed<T: Lane>(
    py: Python<'_>,
    product: &[T],
    pp: &[T],
    bias: &[T],
    width: usize,
    n: usize,
    k: usize,
    start: usize,
    stop: usize,
    out: &mut [T],
    num_threads: i64,
) -> PyResult<()> {
    let rows = EdgeRows {
        width,
        n,
        k,
        start,
        stop,
    };
    py.detach(|| core_edge::edge_max(product, pp, bias, rows, out, num_threads))
        .map_err(to_py)
}

/// edge_max(product (M, F), per_point (R, 3F), bias (F,), k, n, start, stop, out (R, F),
/// num_threads=1) -> None
///
/// Rows ``start..stop`` of a fused EdgeConv's output, written into ``out``:
/// ``out[r] = ReLU(node_r) + ReLU(max_j product[(r - start) k + j] + bias)``.
#[pyfunction]
#[pyo3(signature = (product, per_point, bias, k, n, start, stop, out, num_threads=1))]
#[allow(clippy::too_many_arguments)]
fn edge_max(
    py: Python<'_>,
    product: Ro2<'_>,
    per_point: Ro2<'_>,
    bias: Ro1<'_>,
    k: usize,
    n: usize,
    start: usize,
    stop: usize,
    out: Rw2<'_>,
    num_threads: i64,
) -> PyResult<()> {
    match (product, per_point, bias, out) {
        (Ro2::F32(prod), Ro2::F32(pp), Ro1::F32(b), Rw2::F32(mut o)) => {
            let width = width_of(pp.shape())?;
            check_width("product", prod.shape()[1], width)?;
            check_width("out", o.shape()[1], width)?;
            let (prod, pp, b) = (
                flat("product", &prod)?,
                flat("per_point", &pp)?,
                flat("bias", &b)?,
            );
            let o = rw_slice("out", &mut o)?;
            max_typed(py, prod, pp, b, width, n, k, start, stop, o, num_threads)
        }
        (Ro2::Bf16(prod), Ro2::Bf16(pp), Ro1::Bf16(b), Rw2::Bf16(mut o)) => {
            let width = width_of(pp.shape())?;
            check_width("product", prod.shape()[1], width)?;
            check_width("out", o.shape()[1], width)?;
            let prod = as_bf16(flat("product", &prod)?);
            let pp = as_bf16(flat("per_point", &pp)?);
            let b = as_bf16(flat("bias", &b)?);
            let o = as_bf16_mut(rw_slice("out", &mut o)?);
            max_typed(py, prod, pp, b, width, n, k, start, stop, o, num_threads)
        }
        _ => Err(mixed()),
    }
}

/// edge_conv_bf16(per_point (R, 3F) int16, index (R, k) int64, packed (F / 2, 2 F) int16,
/// bias (F,) int16, n, out (R, F) int16, num_threads=1) -> None
///
/// The whole edge half of a bf16 fused EdgeConv in one pass (bf16 as int16 bit patterns):
/// ``out[r] = ReLU(node_r) + ReLU(max_j ReLU(c_r + n_m) @ W + bias)``, ``m = (r // n) n +
/// index[r, j]``, with ``packed[p, 2 o + t] = W[2 p + t, o]`` (``W`` is ``(F, F)``, applied as
/// ``edges @ W``). Native (AMX or AVX512-BF16) where ``fused_path(F, k) != "portable"``.
#[pyfunction]
#[pyo3(signature = (per_point, index, packed, bias, n, out, num_threads=1))]
#[allow(clippy::too_many_arguments)]
fn edge_conv_bf16(
    py: Python<'_>,
    per_point: PyReadonlyArray2<'_, i16>,
    index: PyReadonlyArray2<'_, i64>,
    packed: PyReadonlyArray2<'_, i16>,
    bias: PyReadonlyArray1<'_, i16>,
    n: usize,
    mut out: PyReadwriteArray2<'_, i16>,
    num_threads: i64,
) -> PyResult<()> {
    let width = width_of(per_point.shape())?;
    check_width("out", out.shape()[1], width)?;
    if packed.shape() != [width / 2, 2 * width] {
        return Err(PyValueError::new_err(format!(
            "packed must have shape (F / 2, 2 F) = ({}, {}), got {:?}",
            width / 2,
            2 * width,
            packed.shape()
        )));
    }
    let k = index.shape()[1];
    let idx = flat("index", &index)?;
    let pp = as_bf16(flat("per_point", &per_point)?);
    let w = as_bf16(flat("packed", &packed)?);
    let b = as_bf16(flat("bias", &bias)?);
    let o = as_bf16_mut(rw_slice("out", &mut out)?);
    py.detach(|| ipfn_core::edge_fused::edge_conv_bf16(pp, idx, w, b, n, k, o, num_threads))
        .map_err(to_py)
}

/// fused_path(width, k) -> str: how ``edge_conv_bf16`` runs a layer of ``width`` columns and
/// ``k`` neighbours on this CPU: ``"amx"`` (tiles), ``"avx512bf16"`` or ``"portable"`` (slow:
/// callers use the unfused kernels there).
#[pyfunction]
fn fused_path(width: usize, k: usize) -> &'static str {
    use ipfn_core::edge_fused::FusedPath;
    match ipfn_core::edge_fused::fused_path(width, k) {
        FusedPath::Amx => "amx",
        FusedPath::Avx512Bf16 => "avx512bf16",
        FusedPath::Portable => "portable",
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(edge_relu, m)?)?;
    m.add_function(wrap_pyfunction!(edge_max, m)?)?;
    m.add_function(wrap_pyfunction!(edge_conv_bf16, m)?)?;
    m.add_function(wrap_pyfunction!(fused_path, m)?)?;
    Ok(())
}
