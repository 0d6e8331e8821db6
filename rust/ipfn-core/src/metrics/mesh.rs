//! Squared point-to-mesh distances in both directions (points -> nearest triangle and
//! triangles -> nearest point), the two halves of the P2M metric.
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;

use super::bvh::Bvh;
use super::triangle::build_triangles;
use super::{as_points, invalid, V3};
use crate::error::Result;
use crate::pool::with_threads;

/// For each point (flat `(n, 3)`), the squared distance to the nearest triangle of the mesh
/// (`vertices` flat `(v, 3)`, `faces` flat `(f, 3)` vertex indices): `(n)` values in the
/// input units squared.
pub fn point_to_triangle_sq_dists(
    points: &[f64],
    vertices: &[f64],
    faces: &[i64],
    min_triangle_area: f64,
    num_threads: i64,
) -> Result<Vec<f64>> {
    let pts = as_points("points", points)?;
    let tris = build_triangles(vertices, faces, min_triangle_area)?;
    let bvh = Bvh::new(&tris);
    Ok(with_threads(num_threads, || {
        pts.par_iter()
            .map(|p| bvh.nearest_sq_dist(&tris, &V3::from(*p)))
            .collect()
    }))
}

/// For each triangle, the squared distance to the nearest point of `points`: `(f)` values.
///
/// Candidates come from a KD-tree over the points: the point nearest to the centroid gives an
/// upper bound `d` on the answer, and every point within `d` of the triangle lies in the
/// sphere around the centroid of radius `circumradius + sqrt(d)`; only those are tested.
pub fn triangle_to_point_sq_dists(
    vertices: &[f64],
    faces: &[i64],
    points: &[f64],
    min_triangle_area: f64,
    num_threads: i64,
) -> Result<Vec<f64>> {
    let pts = as_points("points", points)?;
    if pts.is_empty() {
        return Err(invalid("points must hold at least one point".into()));
    }
    let tris = build_triangles(vertices, faces, min_triangle_area)?;
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&pts);
    Ok(with_threads(num_threads, || {
        tris.par_iter()
            .map(|t| {
                let c = t.centroid();
                let q = [c.x, c.y, c.z];
                let first = tree.nearest_one::<SquaredEuclidean>(&q);
                let mut best = t.sq_dist(&V3::from(pts[first.item as usize]));
                let radius = (t.a - c).norm().max((t.b - c).norm()).max((t.c - c).norm());
                let reach = radius + best.sqrt();
                // Slightly inflated so rounding never drops the true nearest point.
                let reach2 = reach * reach * (1.0 + 1e-9) + 1e-300;
                for nb in tree.within_unsorted::<SquaredEuclidean>(&q, reach2) {
                    best = best.min(t.sq_dist(&V3::from(pts[nb.item as usize])));
                }
                best
            })
            .collect()
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bvh_matches_linear_scan() {
        let mut verts = Vec::new();
        let mut faces = Vec::new();
        let mut s: u64 = 12345;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        };
        for i in 0..60 {
            for _ in 0..3 {
                verts.extend([rnd(), rnd(), rnd()]);
            }
            faces.extend([3 * i, 3 * i + 1, 3 * i + 2]);
        }
        let pts: Vec<f64> = (0..300).map(|_| rnd() * 1.5).collect();
        let fast = point_to_triangle_sq_dists(&pts, &verts, &faces, 0.0, 2).unwrap();
        let tris = build_triangles(&verts, &faces, 0.0).unwrap();
        for (p, f) in pts.chunks_exact(3).zip(&fast) {
            let v = V3::new(p[0], p[1], p[2]);
            let slow = tris
                .iter()
                .map(|t| t.sq_dist(&v))
                .fold(f64::INFINITY, f64::min);
            assert!((slow - f).abs() <= 1e-12 * slow.max(1e-12));
        }
        let back = triangle_to_point_sq_dists(&verts, &faces, &pts, 0.0, -1).unwrap();
        for (t, b) in tris.iter().zip(&back) {
            let slow = pts
                .chunks_exact(3)
                .map(|p| t.sq_dist(&V3::new(p[0], p[1], p[2])))
                .fold(f64::INFINITY, f64::min);
            assert!((slow - b).abs() <= 1e-12 * slow.max(1e-12));
        }
    }

    #[test]
    fn rejects_bad_input() {
        assert!(point_to_triangle_sq_dists(&[0.0; 3], &[0.0; 9], &[0, 1, 3], 0.0, 1).is_err());
        assert!(point_to_triangle_sq_dists(&[0.0; 3], &[0.0; 9], &[0, 1, 2], -1.0, 1).is_err());
        assert!(point_to_triangle_sq_dists(&[0.0; 2], &[0.0; 9], &[0, 1, 2], 0.0, 1).is_err());
        assert!(triangle_to_point_sq_dists(&[0.0; 9], &[0, 1, 2], &[], 0.0, 1).is_err());
    }
}
