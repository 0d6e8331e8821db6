//! Kernels against brute force (distances compared, not tie-prone indices, except where
//! the `(distance, index)` order makes indices unambiguous).
use ipfn_core::fps::{farthest_point_sampling, fps_brute};
use ipfn_core::kdtree::{sq_dist, KdTree};
use ipfn_core::knn::{batched_knn, build_patches, knn, knn_brute, nearest};
use ipfn_core::stitch::{stitch, stitch_blocked, stitch_direct_parts};
use ipfn_core::weights::patch_weights;
use proptest::prelude::*;

fn cloud(max_n: usize) -> impl Strategy<Value = Vec<[f32; 3]>> {
    // Coarse grid values make duplicates and distance ties common.
    prop::collection::vec(
        prop::array::uniform3((-8i32..8).prop_map(|v| v as f32 * 0.25)),
        1..max_n,
    )
}

fn smooth_cloud(max_n: usize) -> impl Strategy<Value = Vec<[f32; 3]>> {
    prop::collection::vec(prop::array::uniform3(-1.0f32..1.0), 1..max_n)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn knn_matches_brute(pts in cloud(300), q in smooth_cloud(20), k in 1usize..120, threads in 0i64..3) {
        let k = k.min(pts.len());
        let tree = KdTree::with_leaf_size(&pts, 4);
        let (idx, d) = knn(&tree, &q, k, threads).unwrap();
        for (m, qq) in q.iter().enumerate() {
            let (bi, bd) = knn_brute(&pts, qq, k);
            prop_assert_eq!(&d[m * k..(m + 1) * k], &bd[..]);
            // (distance, index) order makes indices exact too.
            let bi: Vec<i64> = bi.iter().map(|&i| i as i64).collect();
            prop_assert_eq!(&idx[m * k..(m + 1) * k], &bi[..]);
            for j in 0..k {
                prop_assert_eq!(sq_dist(&pts[idx[m * k + j] as usize], qq), d[m * k + j]);
            }
        }
    }

    #[test]
    fn nearest_matches_brute(pts in cloud(300), q in cloud(50)) {
        let tree = KdTree::with_leaf_size(&pts, 3);
        let (idx, d) = nearest(&tree, &q, -1).unwrap();
        for (m, qq) in q.iter().enumerate() {
            let (bi, bd) = knn_brute(&pts, qq, 1);
            prop_assert_eq!(d[m], bd[0]);
            prop_assert_eq!(idx[m], bi[0] as i64);
        }
    }

    #[test]
    fn fps_matches_brute(pts in cloud(400), n in 1usize..60, start in 0usize..400, threads in 0i64..3) {
        let n = n.min(pts.len());
        let start = start % pts.len();
        prop_assert_eq!(farthest_point_sampling(&pts, n, start, threads).unwrap(), fps_brute(&pts, n, start));
    }

    #[test]
    fn patches_seed_first(pts in cloud(200), p in 1usize..120) {
        let p = p.min(pts.len());
        let tree = KdTree::new(&pts);
        let seeds: Vec<i64> = (0..pts.len() as i64).step_by(7).collect();
        let (idx, d) = build_patches(&tree, &pts, &seeds, p, -1).unwrap();
        for (r, &s) in seeds.iter().enumerate() {
            let row = &idx[r * p..(r + 1) * p];
            prop_assert_eq!(row[0], s);
            prop_assert_eq!(d[r * p], 0.0);
            let (_, bd) = knn_brute(&pts, &pts[s as usize], p);
            prop_assert_eq!(&d[r * p..(r + 1) * p], &bd[..]);
            let mut uniq = row.to_vec();
            uniq.sort();
            uniq.dedup();
            prop_assert_eq!(uniq.len(), p);
        }
    }

    #[test]
    fn batched_knn_matches_brute(pts in cloud(60), k in 1usize..10, exclude in any::<bool>(), d in 2usize..5) {
        let p = pts.len().max(2);
        let b = 2;
        let mut flat: Vec<f32> = Vec::new();
        for bi in 0..b {
            for i in 0..p {
                for c in 0..d {
                    flat.push(pts[(i + bi) % pts.len()][c % 3] + c as f32);
                }
            }
        }
        let avail = if exclude { p - 1 } else { p };
        let k = k.min(avail);
        let out = batched_knn(&flat, (b, p, d), k, exclude, -1).unwrap();
        for bi in 0..b {
            let patch = &flat[bi * p * d..(bi + 1) * p * d];
            for i in 0..p {
                let q = &patch[i * d..(i + 1) * d];
                let dist = |j: usize| -> f32 { q.iter().zip(&patch[j * d..(j + 1) * d]).map(|(a, b)| (a - b) * (a - b)).sum() };
                let mut all: Vec<(f32, usize)> = (0..p).filter(|&j| !exclude || j != i).map(|j| (dist(j), j)).collect();
                all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let row = &out[(bi * p + i) * k..(bi * p + i + 1) * k];
                for j in 0..k {
                    prop_assert_eq!(dist(row[j] as usize), all[j].0);
                    prop_assert!(!exclude || row[j] as usize != i);
                }
            }
        }
    }

    #[test]
    fn stitch_matches_dense(n in 1usize..50, r in 1usize..8, p in 1usize..10, seed in any::<u64>()) {
        let p = p.min(n);
        let mut s = seed;
        let mut next = || { s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); (s >> 33) as usize };
        let idx: Vec<i64> = (0..r * p).map(|_| (next() % n) as i64).collect();
        let w: Vec<f32> = (0..r * p).map(|_| (next() % 4) as f32 * 0.25).collect();
        let vals: Vec<f32> = (0..r * p * 2).map(|_| next() as f32).collect();
        let (out, owner) = stitch(&idx, &w, &vals, (r, p, 2), n, 2).unwrap();
        let (out1, owner1) = stitch(&idx, &w, &vals, (r, p, 2), n, 1).unwrap();
        prop_assert_eq!(&out, &out1);
        prop_assert_eq!(&owner, &owner1);
        // Tiny blocks: the multi-block partition path on small inputs, every thread count.
        for (bits, threads) in [(1, 1), (2, 2), (3, 3), (5, 2)] {
            let (outb, ownerb) = stitch_blocked(&idx, &w, &vals, (r, p, 2), n, threads, bits).unwrap();
            prop_assert_eq!(&outb, &out);
            prop_assert_eq!(&ownerb, &owner);
        }
        // The direct path (bits 0) and its per-thread parts merged by max.
        let (outd, ownerd) = stitch_blocked(&idx, &w, &vals, (r, p, 2), n, 2, 0).unwrap();
        prop_assert_eq!(&outd, &out);
        prop_assert_eq!(&ownerd, &owner);
        for (min_part, threads) in [(1, 2), (1, 3), (2, 2)] {
            let (outp, ownerp) = stitch_direct_parts(&idx, &w, &vals, (r, p, 2), n, threads, min_part).unwrap();
            prop_assert_eq!(&outp, &out);
            prop_assert_eq!(&ownerp, &owner);
        }
        for i in 0..n {
            let mut best: Option<(f32, usize)> = None;
            for flat in 0..r * p {
                if idx[flat] as usize == i && best.is_none_or(|(bw, _)| w[flat] > bw) {
                    best = Some((w[flat], flat));
                }
            }
            match best {
                None => { prop_assert_eq!(owner[i], -1); prop_assert_eq!(&out[2 * i..2 * i + 2], &[0.0, 0.0]); }
                Some((_, flat)) => {
                    prop_assert_eq!(owner[i], (flat / p) as i64);
                    prop_assert_eq!(&out[2 * i..2 * i + 2], &vals[2 * flat..2 * flat + 2]);
                }
            }
        }
    }
}

#[test]
fn weights_formula() {
    let d = [0.0, 1.0, 4.0, 0.0, 0.0, 0.0];
    let w = patch_weights(&d, 3, 1.0 / 3.0, -1).unwrap();
    assert_eq!(w[0], 1.0);
    assert!((w[1] - (-9.0f32 / 4.0).exp()).abs() < 1e-6);
    assert!((w[2] - (-9.0f32).exp()).abs() < 1e-6);
    assert_eq!(&w[3..], &[1.0, 1.0, 1.0]);
}

#[test]
fn bad_arguments_are_errors() {
    let pts = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
    let tree = KdTree::new(&pts);
    assert!(knn(&tree, &pts, 3, 1).is_err());
    assert!(knn(&tree, &pts, 0, 1).is_err());
    assert!(knn(&tree, &[[f32::NAN, 0.0, 0.0]], 1, 1).is_err());
    assert!(farthest_point_sampling(&pts, 3, 0, 1).is_err());
    assert!(farthest_point_sampling(&pts, 1, 2, 1).is_err());
    assert!(build_patches(&tree, &pts, &[-1], 1, 1).is_err());
    assert!(build_patches(&tree, &pts, &[0], 3, 1).is_err());
    assert!(stitch(&[5], &[1.0], &[1.0], (1, 1, 1), 2, 1).is_err());
    assert!(stitch(&[0], &[f32::NAN], &[1.0], (1, 1, 1), 2, 1).is_err());
    assert!(stitch(&[-1], &[1.0], &[1.0], (1, 1, 1), 2, 1).is_err());
    assert!(stitch(&[0], &[1.0], &[f32::INFINITY], (1, 1, 1), 2, 1).is_err());
    assert!(stitch(&[0, 1], &[1.0, 1.0], &[1.0, f32::NAN], (1, 2, 1), 2, 2).is_err());
    // The blocked path (tiny blocks) validates the same way.
    assert!(stitch_blocked(&[5], &[1.0], &[1.0], (1, 1, 1), 2, 1, 1).is_err());
    assert!(stitch_blocked(&[0], &[f32::NAN], &[1.0], (1, 1, 1), 2, 1, 1).is_err());
    assert!(stitch_blocked(&[0, 1], &[1.0, 1.0], &[1.0, f32::NAN], (1, 2, 1), 2, 2, 1).is_err());
    assert!(stitch_blocked(&[0], &[1.0], &[1.0], (1, 1, 1), 2, 1, 17).is_err());
    assert!(patch_weights(&[-1.0], 1, 0.3, 1).is_err());
    assert!(batched_knn(&[0.0; 6], (1, 2, 3), 2, true, 1).is_err());
}

#[test]
fn large_k_patch_query() {
    // k = 1000 on a few thousand points: the workload of patch building.
    let mut s = 12345u64;
    let pts: Vec<[f32; 3]> = (0..5000)
        .map(|_| {
            let mut c = [0f32; 3];
            for v in &mut c {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                *v = ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0;
            }
            c
        })
        .collect();
    let tree = KdTree::new(&pts);
    let (_, d) = knn(&tree, &pts[..5], 1000, -1).unwrap();
    for m in 0..5 {
        let (_, bd) = knn_brute(&pts, &pts[m], 1000);
        assert_eq!(&d[m * 1000..(m + 1) * 1000], &bd[..]);
    }
}

/// Several partition chunks (more than 2^16 memberships) and blocks, against a serial scan.
#[test]
fn stitch_many_chunks_matches_scan() {
    let (n, r, p, c) = (5000usize, 300usize, 500usize, 3usize);
    let mut s = 7u64;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 33) as usize
    };
    // Leave the top points uncovered so that owner -1 appears too.
    let idx: Vec<i64> = (0..r * p).map(|_| (next() % (n - 100)) as i64).collect();
    let w: Vec<f32> = (0..r * p)
        .map(|_| (next() % 8) as f32 * 0.125 - 0.5)
        .collect();
    let vals: Vec<f32> = (0..r * p * c).map(|_| next() as f32).collect();
    let mut best: Vec<Option<(f32, usize)>> = vec![None; n];
    for flat in 0..r * p {
        let b = &mut best[idx[flat] as usize];
        if b.is_none_or(|(bw, _)| w[flat] > bw) {
            *b = Some((w[flat], flat));
        }
    }
    let mut expect_v = vec![0f32; n * c];
    let mut expect_o = vec![-1i64; n];
    for (i, b) in best.iter().enumerate() {
        if let Some((_, flat)) = *b {
            expect_o[i] = (flat / p) as i64;
            expect_v[i * c..(i + 1) * c].copy_from_slice(&vals[flat * c..(flat + 1) * c]);
        }
    }
    for (bits, threads) in [(16, 1), (16, 2), (4, 1), (4, 3), (9, 2)] {
        let (v, o) = stitch_blocked(&idx, &w, &vals, (r, p, c), n, threads, bits).unwrap();
        assert_eq!(o, expect_o, "bits {bits} threads {threads}");
        assert_eq!(v, expect_v, "bits {bits} threads {threads}");
    }
}
