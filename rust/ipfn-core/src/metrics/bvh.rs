//! Bounding-volume hierarchy (axis-aligned boxes, median split) over triangles, for the
//! nearest-triangle query of every point.
use super::triangle::Triangle;
use super::V3;

/// Largest number of triangles in one BVH leaf; small leaves keep the exact tests few.
const BVH_LEAF_SIZE: usize = 4;

#[derive(Clone, Copy, Debug)]
struct BvhNode {
    lo: V3,
    hi: V3,
    /// Leaf: first index into `order`; inner: index of the left child (right = left + 1).
    first: usize,
    /// Leaf: number of triangles; inner: 0.
    count: usize,
}

const BLANK: BvhNode = BvhNode {
    lo: V3::new(0.0, 0.0, 0.0),
    hi: V3::new(0.0, 0.0, 0.0),
    first: 0,
    count: 0,
};

/// Bounding-volume hierarchy over a slice of triangles (which it indexes, not owns).
pub(super) struct Bvh {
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

/// Squared distance from `p` to the box `[lo, hi]` (0 inside): a lower bound for every
/// triangle in the box.
fn box_sq_dist(p: &V3, lo: &V3, hi: &V3) -> f64 {
    let mut d = 0.0;
    for k in 0..3 {
        let e = (lo[k] - p[k]).max(0.0).max(p[k] - hi[k]);
        d += e * e;
    }
    d
}

impl Bvh {
    pub(super) fn new(tris: &[Triangle]) -> Self {
        let centroids: Vec<V3> = tris.iter().map(Triangle::centroid).collect();
        let mut order: Vec<usize> = (0..tris.len()).collect();
        let mut nodes = Vec::with_capacity(2 * tris.len() / BVH_LEAF_SIZE + 2);
        nodes.push(BLANK);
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
            nodes.push(BLANK);
            nodes.push(BLANK);
            nodes[node].first = left;
            nodes[node].count = 0;
            stack.push((left, start, start + mid));
            stack.push((left + 1, start + mid, end));
        }
        Bvh { nodes, order }
    }

    /// Squared distance from `p` to the nearest of `tris` (the slice the tree was built
    /// on), by best-first descent with pruning.
    pub(super) fn nearest_sq_dist(&self, tris: &[Triangle], p: &V3) -> f64 {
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
