//! Exact squared distance from a point to a triangle (Ericson 5.1.5), with PyTorch3D's
//! edges-only rule for small or collinear triangles.
use super::{as_points, invalid, V3};
use crate::error::Result;

/// A triangle with its degeneracy decided once, before any distance query.
#[derive(Clone, Copy, Debug)]
pub(super) struct Triangle {
    pub(super) a: V3,
    pub(super) b: V3,
    pub(super) c: V3,
    /// Measure only to the edges (PyTorch3D's rule for small or collinear triangles).
    edges_only: bool,
}

impl Triangle {
    pub(super) fn new(a: V3, b: V3, c: V3, min_triangle_area: f64) -> Self {
        let ab = b - a;
        let ac = c - a;
        let cross = ab.cross(&ac).norm();
        let area = 0.5 * cross;
        // A (nearly) collinear triangle makes Ericson's barycentric denominator vanish; its
        // exact distance is the distance to its edges anyway, so route it there.
        let collinear = cross <= 1e-12 * ab.norm() * ac.norm() || cross == 0.0;
        Triangle {
            a,
            b,
            c,
            edges_only: collinear || area < min_triangle_area,
        }
    }

    pub(super) fn centroid(&self) -> V3 {
        (self.a + self.b + self.c) / 3.0
    }

    /// Squared distance from `p` to this triangle, in the input units squared.
    pub(super) fn sq_dist(&self, p: &V3) -> f64 {
        if self.edges_only {
            segment_sq_dist(p, &self.a, &self.b)
                .min(segment_sq_dist(p, &self.b, &self.c))
                .min(segment_sq_dist(p, &self.c, &self.a))
        } else {
            (closest_point_on_triangle(p, &self.a, &self.b, &self.c) - p).norm_squared()
        }
    }
}

/// Squared distance from `p` to the segment `[a, b]` (a point when `a == b`).
fn segment_sq_dist(p: &V3, a: &V3, b: &V3) -> f64 {
    let ab = b - a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 {
        ((p - a).dot(&ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (a + ab * t - p).norm_squared()
}

/// Ericson's closest point on a non-degenerate triangle `abc` to `p`, by Voronoi regions.
fn closest_point_on_triangle(p: &V3, a: &V3, b: &V3, c: &V3) -> V3 {
    let ab = b - a;
    let ac = c - a;
    let ap = p - a;
    let d1 = ab.dot(&ap);
    let d2 = ac.dot(&ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return *a;
    }
    let bp = p - b;
    let d3 = ab.dot(&bp);
    let d4 = ac.dot(&bp);
    if d3 >= 0.0 && d4 <= d3 {
        return *b;
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    let cp = p - c;
    let d5 = ab.dot(&cp);
    let d6 = ac.dot(&cp);
    if d6 >= 0.0 && d5 <= d6 {
        return *c;
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return b + (c - b) * w;
    }
    let denom = 1.0 / (va + vb + vc);
    a + ab * (vb * denom) + ac * (vc * denom)
}

/// The triangles of a mesh (`vertices` flat `(v, 3)`, `faces` flat `(f, 3)` vertex
/// indices), validated: finite vertices, at least one face, indices in range.
pub(super) fn build_triangles(
    vertices: &[f64],
    faces: &[i64],
    min_triangle_area: f64,
) -> Result<Vec<Triangle>> {
    let verts = as_points("vertices", vertices)?;
    if !faces.len().is_multiple_of(3) {
        return Err(invalid(format!(
            "faces must have shape (f, 3); got a buffer of {} values",
            faces.len()
        )));
    }
    if faces.is_empty() {
        return Err(invalid("faces must hold at least one triangle".into()));
    }
    if !(min_triangle_area >= 0.0 && min_triangle_area.is_finite()) {
        return Err(invalid(format!(
            "min_triangle_area must be finite and >= 0; got {min_triangle_area}"
        )));
    }
    let nv = verts.len() as i64;
    faces
        .chunks_exact(3)
        .enumerate()
        .map(|(i, f)| {
            if let Some(bad) = f.iter().find(|&&v| v < 0 || v >= nv) {
                return Err(invalid(format!(
                    "faces[{i}] refers to vertex {bad}, outside 0..{nv}"
                )));
            }
            let v = |k: usize| V3::from(verts[f[k] as usize]);
            Ok(Triangle::new(v(0), v(1), v(2), min_triangle_area))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Squared distance between a point and the triangle `(a, b, c)`.
    fn point_triangle_sq_dist(p: [f64; 3], tri: [[f64; 3]; 3], min_triangle_area: f64) -> f64 {
        let t = Triangle::new(
            V3::from(tri[0]),
            V3::from(tri[1]),
            V3::from(tri[2]),
            min_triangle_area,
        );
        t.sq_dist(&V3::from(p))
    }

    fn brute_triangle(p: [f64; 3], tri: [[f64; 3]; 3]) -> f64 {
        // Dense barycentric sampling: an upper bound that converges to the exact distance.
        let n = 200;
        let mut best = f64::INFINITY;
        for i in 0..=n {
            for j in 0..=(n - i) {
                let u = i as f64 / n as f64;
                let v = j as f64 / n as f64;
                let w = 1.0 - u - v;
                let q: Vec<f64> = (0..3)
                    .map(|k| u * tri[0][k] + v * tri[1][k] + w * tri[2][k])
                    .collect();
                let d: f64 = (0..3).map(|k| (q[k] - p[k]).powi(2)).sum();
                best = best.min(d);
            }
        }
        best
    }

    #[test]
    fn closest_point_regions() {
        let tri = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        // Above the face, beyond a vertex, beyond an edge.
        assert!((point_triangle_sq_dist([0.2, 0.2, 2.0], tri, 0.0) - 4.0).abs() < 1e-12);
        assert!((point_triangle_sq_dist([-1.0, -1.0, 0.0], tri, 0.0) - 2.0).abs() < 1e-12);
        assert!((point_triangle_sq_dist([1.0, 1.0, 0.0], tri, 0.0) - 0.5).abs() < 1e-12);
        // Degenerate rule: a point above the interior is measured to the nearest edge.
        let d = point_triangle_sq_dist([0.2, 0.25, 1.0], tri, 10.0);
        assert!((d - (1.0 + 0.2 * 0.2)).abs() < 1e-12);
    }

    #[test]
    fn collinear_triangle_is_a_segment() {
        let tri = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let d = point_triangle_sq_dist([1.5, 1.0, 0.0], tri, 0.0);
        assert!((d - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rejects_bad_meshes() {
        assert!(build_triangles(&[0.0; 9], &[0, 1, 3], 0.0).is_err());
        assert!(build_triangles(&[0.0; 9], &[0, 1, 2], -1.0).is_err());
        assert!(build_triangles(&[0.0; 9], &[], 0.0).is_err());
        assert!(build_triangles(&[0.0; 8], &[0, 1, 2], 0.0).is_err());
    }

    proptest! {
        #[test]
        fn ericson_matches_dense_sampling(
            p in prop::array::uniform3(-2.0f64..2.0),
            a in prop::array::uniform3(-1.0f64..1.0),
            b in prop::array::uniform3(-1.0f64..1.0),
            c in prop::array::uniform3(-1.0f64..1.0),
        ) {
            let exact = point_triangle_sq_dist(p, [a, b, c], 0.0);
            let sampled = brute_triangle(p, [a, b, c]);
            // Sampling only over-estimates, by at most about the grid spacing.
            prop_assert!(exact <= sampled + 1e-12);
            prop_assert!(sampled.sqrt() - exact.sqrt() <= 0.03);
        }
    }
}
