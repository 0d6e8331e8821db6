//! Thin pyo3 bindings over ipfn-core, exposed as `ipfn_fast._core`.
//!
//! Python (`ipfn_fast.ops`) coerces inputs to C-contiguous float32 / int64; here shapes are
//! checked again, the GIL is released around every kernel, and `IpfnError` becomes
//! `ValueError`. Rust panics surface as `pyo3_runtime.PanicException`, never an abort.
use pyo3::prelude::*;

mod convert;
mod edge;
mod graph;
mod lzf;
mod metrics;
mod ops;
mod outliers;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    ops::register(m)?;
    graph::register(m)?;
    edge::register(m)?;
    metrics::register(m)?;
    outliers::register(m)?;
    lzf::register(m)?;
    Ok(())
}
