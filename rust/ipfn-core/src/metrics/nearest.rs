//! Squared point-to-point nearest distances, the building block of the Chamfer distance.
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::{as_points, invalid};
use crate::error::Result;
use crate::pool::with_threads;

/// For each point of `src` (flat `(n, 3)`), the squared distance to its nearest point in
/// `dst` (flat `(m, 3)`), in the input units squared: `(n)` values.
pub fn nn_sq_dists(src: &[f64], dst: &[f64], num_threads: i64) -> Result<Vec<f64>> {
    let src = as_points("src", src)?;
    let dst = as_points("dst", dst)?;
    if dst.is_empty() {
        return Err(invalid("dst must hold at least one point".into()));
    }
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&dst);
    Ok(with_threads(num_threads, || {
        src.par_iter()
            .map(|q| tree.nearest_one::<SquaredEuclidean>(q).distance)
            .collect()
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_input() {
        assert!(nn_sq_dists(&[0.0, 1.0], &[0.0; 3], 1).is_err());
        assert!(nn_sq_dists(&[f64::NAN, 0.0, 0.0], &[0.0; 3], 1).is_err());
        assert!(nn_sq_dists(&[0.0; 3], &[], 1).is_err());
    }

    #[test]
    fn identical_clouds_are_at_distance_zero() {
        let pts = [0.0, 0.0, 0.0, 1.0, 2.0, 3.0, -1.0, 0.5, 0.25];
        assert_eq!(nn_sq_dists(&pts, &pts, 1).unwrap(), vec![0.0; 3]);
        let other = [1.0, 0.0, 0.0];
        assert_eq!(nn_sq_dists(&other, &pts, 2).unwrap(), vec![1.0]);
    }
}
