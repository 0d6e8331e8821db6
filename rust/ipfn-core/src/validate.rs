//! Argument checks shared by the kernels; every error names the argument.
use crate::{IpfnError, Result};

pub(crate) fn invalid<T>(msg: String) -> Result<T> {
    Err(IpfnError::InvalidArgument(msg))
}

/// Check that `points` holds finite coordinates and is not empty.
pub fn check_points(name: &str, points: &[[f32; 3]]) -> Result<()> {
    check_rows(name, points, f32::is_finite)
}

/// Check that float64 `points` holds finite coordinates and is not empty.
pub fn check_points64(name: &str, points: &[[f64; 3]]) -> Result<()> {
    check_rows(name, points, f64::is_finite)
}

/// The shared body of the two checks above (`finite` is the element type's `is_finite`).
fn check_rows<T: Copy + std::fmt::Debug>(
    name: &str,
    points: &[[T; 3]],
    finite: impl Fn(T) -> bool,
) -> Result<()> {
    if points.is_empty() {
        return invalid(format!("{name} must not be empty, got shape (0, 3)"));
    }
    if let Some(i) = points.iter().position(|p| p.iter().any(|&c| !finite(c))) {
        return invalid(format!(
            "{name} must be finite, but row {i} is {:?}",
            points[i]
        ));
    }
    Ok(())
}

/// Check `1 <= k <= n`.
pub fn check_count(name: &str, k: usize, n: usize, what: &str) -> Result<()> {
    if k < 1 || k > n {
        return invalid(format!(
            "{name} must be between 1 and the number of {what} ({n}), got {k}"
        ));
    }
    Ok(())
}

/// Check every index lies in `0..n`.
pub fn check_indices(name: &str, indices: &[i64], n: usize) -> Result<()> {
    if let Some(&bad) = indices.iter().find(|&&i| i < 0 || i as u64 >= n as u64) {
        return invalid(format!("{name} must lie in [0, {n}), got index {bad}"));
    }
    Ok(())
}
