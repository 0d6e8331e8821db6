//! Evaluation metrics: squared nearest-neighbour distances (Chamfer distance) and exact
//! point-triangle squared distances in both directions (point-to-mesh distance, P2M).
//!
//! All kernels work in `f64` and in the caller's units; the unit-sphere normalisation of the
//! evaluation protocol (SPEC section 5) is applied by [`chamfer_distance`] and
//! [`point_mesh_distance`], or by the caller before using the raw kernels.
//!
//! Point-triangle distances follow Ericson, *Real-Time Collision Detection*, 5.1.5
//! (closest point on triangle). PyTorch3D >= 0.7 treats a triangle whose area is below
//! `min_triangle_area` as degenerate and measures only to its three edges; the same rule is
//! available here through `min_triangle_area` (0 = exact distances).
use crate::error::{IpfnError, Result};
use crate::pool::with_threads;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::Vector3;
use rayon::prelude::*;

type V3 = Vector3<f64>;

/// Largest number of triangles in one BVH leaf; small leaves keep the exact tests few.
const BVH_LEAF_SIZE: usize = 4;

fn invalid(msg: String) -> IpfnError {
    IpfnError::InvalidArgument(msg)
}

/// Checks that a flat coordinate buffer holds finite `(n, 3)` values and views it as points.
fn as_points(name: &str, flat: &[f64]) -> Result<Vec<[f64; 3]>> {
    if !flat.len().is_multiple_of(3) {
        return Err(invalid(format!(
            "{name} must have shape (n, 3); got a buffer of {} values",
            flat.len()
        )));
    }
    if let Some(pos) = flat.iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!(
            "{name} must be finite; row {} holds NaN or Inf",
            pos / 3
        )));
    }
    Ok(flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// A triangle with its degeneracy decided once, before any distance query.
#[derive(Clone, Copy, Debug)]
struct Triangle {
    a: V3,
    b: V3,
    c: V3,
    /// Measure only to the edges (PyTorch3D's rule for small or collinear triangles).
    edges_only: bool,
}

impl Triangle {
    fn new(a: V3, b: V3, c: V3, min_triangle_area: f64) -> Self {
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

    fn centroid(&self) -> V3 {
        (self.a + self.b + self.c) / 3.0
    }

    fn sq_dist(&self, p: &V3) -> f64 {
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

/// Squared distance between a point and the triangle `(a, b, c)`; `min_triangle_area` as in
/// the module docs. Exposed for tests and for callers with a handful of triangles.
pub fn point_triangle_sq_dist(p: [f64; 3], tri: [[f64; 3]; 3], min_triangle_area: f64) -> f64 {
    let t = Triangle::new(
        V3::from(tri[0]),
        V3::from(tri[1]),
        V3::from(tri[2]),
        min_triangle_area,
    );
    t.sq_dist(&V3::from(p))
}

fn build_triangles(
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

#[derive(Clone, Copy, Debug)]
struct BvhNode {
    lo: V3,
    hi: V3,
    /// Leaf: first index into `order`; inner: index of the left child (right = left + 1).
    first: usize,
    /// Leaf: number of triangles; inner: 0.
    count: usize,
}

/// Bounding-volume hierarchy (axis-aligned boxes, median split) over triangles.
struct Bvh {
    nodes: Vec<BvhNode>,
    order: Vec<usize>,
}

fn box_of(tris: &[Triangle], idx: &[usize]) -> (V3, V3) {
    let mut lo = V3::repeat(f64::INFINITY);
    let mut hi = V3::repeat(f64::NEG_INFINITY);
    for &i in idx {
        for v in [&tris[i].a, &tris[i].b, &tris[i].c] {
            lo = lo.inf(v);
            hi = hi.sup(v);
        }
    }
    (lo, hi)
}

fn box_sq_dist(p: &V3, lo: &V3, hi: &V3) -> f64 {
    let mut d = 0.0;
    for k in 0..3 {
        let e = (lo[k] - p[k]).max(0.0).max(p[k] - hi[k]);
        d += e * e;
    }
    d
}

impl Bvh {
    fn new(tris: &[Triangle]) -> Self {
        let centroids: Vec<V3> = tris.iter().map(Triangle::centroid).collect();
        let mut order: Vec<usize> = (0..tris.len()).collect();
        let mut nodes = Vec::with_capacity(2 * tris.len() / BVH_LEAF_SIZE + 2);
        nodes.push(BvhNode {
            lo: V3::zeros(),
            hi: V3::zeros(),
            first: 0,
            count: 0,
        });
        // Explicit stack: (node index, start, end) so deep meshes cannot overflow the stack.
        let mut stack = vec![(0usize, 0usize, tris.len())];
        while let Some((node, start, end)) = stack.pop() {
            let (lo, hi) = box_of(tris, &order[start..end]);
            nodes[node].lo = lo;
            nodes[node].hi = hi;
            if end - start <= BVH_LEAF_SIZE {
                nodes[node].first = start;
                nodes[node].count = end - start;
                continue;
            }
            let mut clo = V3::repeat(f64::INFINITY);
            let mut chi = V3::repeat(f64::NEG_INFINITY);
            for &i in &order[start..end] {
                clo = clo.inf(&centroids[i]);
                chi = chi.sup(&centroids[i]);
            }
            let axis = (chi - clo).imax();
            let mid = (end - start) / 2;
            order[start..end].select_nth_unstable_by(mid, |&x, &y| {
                centroids[x][axis].total_cmp(&centroids[y][axis])
            });
            let left = nodes.len();
            let blank = BvhNode {
                lo: V3::zeros(),
                hi: V3::zeros(),
                first: 0,
                count: 0,
            };
            nodes.push(blank);
            nodes.push(blank);
            nodes[node].first = left;
            nodes[node].count = 0;
            stack.push((left, start, start + mid));
            stack.push((left + 1, start + mid, end));
        }
        Bvh { nodes, order }
    }

    /// Squared distance from `p` to the nearest triangle, by best-first descent with pruning.
    fn nearest_sq_dist(&self, tris: &[Triangle], p: &V3) -> f64 {
        let mut best = f64::INFINITY;
        let mut stack: Vec<(usize, f64)> = Vec::with_capacity(64);
        stack.push((0, box_sq_dist(p, &self.nodes[0].lo, &self.nodes[0].hi)));
        while let Some((ni, bound)) = stack.pop() {
            if bound >= best {
                continue;
            }
            let node = &self.nodes[ni];
            if node.count > 0 {
                for &t in &self.order[node.first..node.first + node.count] {
                    best = best.min(tris[t].sq_dist(p));
                }
                continue;
            }
            let (l, r) = (node.first, node.first + 1);
            let dl = box_sq_dist(p, &self.nodes[l].lo, &self.nodes[l].hi);
            let dr = box_sq_dist(p, &self.nodes[r].lo, &self.nodes[r].hi);
            // Push the farther child first so the nearer one is explored first.
            let (near, dn, far, df) = if dl <= dr {
                (l, dl, r, dr)
            } else {
                (r, dr, l, dl)
            };
            if df < best {
                stack.push((far, df));
            }
            if dn < best {
                stack.push((near, dn));
            }
        }
        best
    }
}

/// For each point of `src` (flat `(n, 3)`), the squared distance to its nearest point in
/// `dst` (flat `(m, 3)`), in the input units squared.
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

/// For each point (flat `(n, 3)`), the squared distance to the nearest triangle of the mesh
/// (`vertices` flat `(v, 3)`, `faces` flat `(f, 3)` vertex indices).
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

/// For each triangle, the squared distance to the nearest point of `points`.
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

/// Unit-sphere transform of a cloud (SPEC section 1): center = midpoint of the axis-aligned
/// bounding box, scale = largest distance of a point from that center.
pub fn unit_sphere_transform(points: &[f64]) -> Result<([f64; 3], f64)> {
    let pts = as_points("points", points)?;
    if pts.is_empty() {
        return Err(invalid("points must hold at least one point".into()));
    }
    let mut lo = V3::repeat(f64::INFINITY);
    let mut hi = V3::repeat(f64::NEG_INFINITY);
    for p in &pts {
        let v = V3::from(*p);
        lo = lo.inf(&v);
        hi = hi.sup(&v);
    }
    let center = (lo + hi) * 0.5;
    let scale = pts
        .iter()
        .map(|p| (V3::from(*p) - center).norm())
        .fold(0.0, f64::max);
    Ok(([center.x, center.y, center.z], scale))
}

fn normalise(points: &[f64], center: [f64; 3], scale: f64) -> Vec<f64> {
    // A single point (or all points equal) has scale 0; leave the cloud unscaled then.
    let s = if scale > 0.0 { scale } else { 1.0 };
    points
        .chunks_exact(3)
        .flat_map(|c| (0..3).map(move |k| (c[k] - center[k]) / s))
        .collect()
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Chamfer distance of SPEC section 5: both clouds normalised by the ground-truth cloud's
/// unit-sphere transform; mean squared nearest distance pred->gt plus gt->pred.
pub fn chamfer_distance(pred: &[f64], gt: &[f64], num_threads: i64) -> Result<f64> {
    if pred.is_empty() {
        return Err(invalid("pred must hold at least one point".into()));
    }
    let (center, scale) = unit_sphere_transform(gt)?;
    let pred_n = normalise(pred, center, scale);
    let gt_n = normalise(gt, center, scale);
    let a = nn_sq_dists(&pred_n, &gt_n, num_threads)?;
    let b = nn_sq_dists(&gt_n, &pred_n, num_threads)?;
    Ok(mean(&a) + mean(&b))
}

/// Bidirectional point-to-mesh distance of SPEC section 5, with mesh and points normalised by
/// the mesh vertices' unit-sphere transform: mean over points of the squared distance to the
/// nearest triangle plus mean over triangles of the squared distance to the nearest point.
pub fn point_mesh_distance(
    points: &[f64],
    vertices: &[f64],
    faces: &[i64],
    min_triangle_area: f64,
    num_threads: i64,
) -> Result<f64> {
    if points.is_empty() {
        return Err(invalid("points must hold at least one point".into()));
    }
    let (center, scale) = unit_sphere_transform(vertices)?;
    let pts = normalise(points, center, scale);
    let verts = normalise(vertices, center, scale);
    let p2f = point_to_triangle_sq_dists(&pts, &verts, faces, min_triangle_area, num_threads)?;
    let f2p = triangle_to_point_sq_dists(&verts, faces, &pts, min_triangle_area, num_threads)?;
    Ok(mean(&p2f) + mean(&f2p))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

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
        assert!(nn_sq_dists(&[0.0, 1.0], &[0.0; 3], 1).is_err());
        assert!(nn_sq_dists(&[f64::NAN, 0.0, 0.0], &[0.0; 3], 1).is_err());
        assert!(point_to_triangle_sq_dists(&[0.0; 3], &[0.0; 9], &[0, 1, 3], 0.0, 1).is_err());
        assert!(point_to_triangle_sq_dists(&[0.0; 3], &[0.0; 9], &[0, 1, 2], -1.0, 1).is_err());
        assert!(chamfer_distance(&[], &[0.0; 3], 1).is_err());
    }

    #[test]
    fn chamfer_of_identical_clouds_is_zero() {
        let pts = [0.0, 0.0, 0.0, 1.0, 2.0, 3.0, -1.0, 0.5, 0.25];
        assert_eq!(chamfer_distance(&pts, &pts, 1).unwrap(), 0.0);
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
