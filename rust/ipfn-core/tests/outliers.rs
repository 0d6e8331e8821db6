//! Outlier filters against a brute-force transcription of Open3D's two functions (the
//! Python tests compare with Open3D itself).
use ipfn_core::outliers::{radius_outliers, statistical_outliers};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};

fn d2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

/// Open3D's RemoveStatisticalOutliers, line by line: kNN includes the point itself, mean of
/// sqrt distances in ascending order, mean over N of positive means, Bessel std, strict test.
fn statistical_brute(p: &[[f64; 3]], k: usize, std_ratio: f64) -> (Vec<bool>, Vec<f64>) {
    let n = p.len();
    let kk = k.min(n);
    let avg: Vec<f64> = p
        .iter()
        .map(|q| {
            let mut d: Vec<f64> = p.iter().map(|x| d2(q, x)).collect();
            d.sort_by(f64::total_cmp);
            d[..kk].iter().fold(0.0, |a, &v| a + v.sqrt()) / kk as f64
        })
        .collect();
    let mut mean = 0.0;
    for &a in &avg {
        if a > 0.0 {
            mean += a;
        }
    }
    mean /= n as f64;
    let mut sq = 0.0;
    for &a in &avg {
        sq += if a > 0.0 {
            (a - mean) * (a - mean)
        } else {
            0.0
        };
    }
    let thr = mean + std_ratio * (sq / (n as f64 - 1.0)).sqrt();
    (avg.iter().map(|&a| a > 0.0 && a < thr).collect(), avg)
}

/// Open3D's RemoveRadiusOutliers: neighbours with d^2 < r^2, itself included, count > nb.
fn radius_brute(p: &[[f64; 3]], radius: f64, nb: usize) -> Vec<bool> {
    let r2 = radius * radius;
    p.iter()
        .map(|q| p.iter().filter(|x| d2(q, x) < r2).count() > nb)
        .collect()
}

fn random_cloud(n: usize, seed: u64, offset: [f64; 3], scale: f64) -> Vec<[f64; 3]> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| [0, 1, 2].map(|ax| offset[ax] + scale * rng.gen::<f64>()))
        .collect()
}

fn grid(side: usize, step: f64) -> Vec<[f64; 3]> {
    let mut out = Vec::new();
    for i in 0..side {
        for j in 0..side {
            for l in 0..side {
                out.push([i as f64 * step, j as f64 * step, l as f64 * step]);
            }
        }
    }
    out
}

fn check_both(p: &[[f64; 3]], k: usize, std_ratio: f64, radius: f64, nb: usize) {
    let (want, avg) = statistical_brute(p, k, std_ratio);
    for threads in [1, 2] {
        let got = statistical_outliers(p, k, std_ratio, threads).unwrap();
        assert_eq!(got.mean_distances, avg, "mean distances, k={k}");
        assert_eq!(got.keep, want, "statistical keep, k={k} std={std_ratio}");
        let got = radius_outliers(p, radius, nb, threads).unwrap();
        assert_eq!(
            got,
            radius_brute(p, radius, nb),
            "radius r={radius} nb={nb}"
        );
    }
}

#[test]
fn random_clouds_match_brute_force() {
    for (seed, n) in [(1u64, 50usize), (2, 400), (3, 1500)] {
        let p = random_cloud(n, seed, [0.0; 3], 1.0);
        check_both(&p, 20, 2.0, 0.1, 3);
        check_both(&p, 5, 0.5, 0.2, 10);
        check_both(&p, n + 7, 1.0, 0.05, 1); // k > N uses N
    }
}

#[test]
fn georeferenced_coordinates_are_exact() {
    // UTM-sized offsets with centimetre spacing: f32 alone rounds these to ~0.25-0.5 m.
    let p = random_cloud(2000, 7, [500_000.0, 4_000_000.0, 120.0], 3.0);
    check_both(&p, 20, 2.0, 0.25, 4);
    // Tiny and huge magnitudes (the local frame's power-of-two scale).
    let p = random_cloud(500, 8, [1e-20; 3], 1e-22);
    check_both(&p, 8, 1.0, 3e-23, 2);
    let p = random_cloud(500, 9, [-3e20, 0.0, 7e19], 1e18);
    check_both(&p, 8, 1.0, 2e17, 2);
}

#[test]
fn grids_and_exact_radius_ties() {
    // Gridded: many equal distances, and neighbours exactly at the radius (strict test).
    let p = grid(9, 0.1);
    check_both(&p, 20, 2.0, 0.1, 6);
    check_both(&p, 7, 0.3, 0.2, 18);
    let p = grid(8, 1.0);
    check_both(&p, 27, 1.0, 1.0, 6);
    check_both(&p, 27, 1.0, 2f64.sqrt(), 18);
}

#[test]
fn duplicates_follow_open3d() {
    // Every point repeated 1..6 times: points with >= k copies have mean 0 and are removed.
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let base = random_cloud(200, 12, [0.0; 3], 1.0);
    let mut p = Vec::new();
    for q in &base {
        for _ in 0..rng.gen_range(1..7) {
            p.push(*q);
        }
    }
    check_both(&p, 4, 2.0, 0.05, 3);
    check_both(&p, 20, 1.0, 0.1, 8);
    let got = statistical_outliers(&p, 4, 2.0, -1).unwrap();
    assert!(got
        .mean_distances
        .iter()
        .zip(&got.keep)
        .all(|(&m, &keep)| m > 0.0 || !keep));
}

#[test]
fn degenerate_clouds() {
    // One point: std = NaN, nothing kept; k = 1: every mean is 0, nothing kept.
    let one = [[1.0, 2.0, 3.0]];
    let got = statistical_outliers(&one, 20, 2.0, 1).unwrap();
    assert_eq!(got.keep, vec![false]);
    assert!(got.threshold.is_nan());
    let p = random_cloud(30, 3, [0.0; 3], 1.0);
    assert!(statistical_outliers(&p, 1, 2.0, 1)
        .unwrap()
        .keep
        .iter()
        .all(|&k| !k));
    // All means equal (std 0): the strict test removes all, as Open3D does.
    let two = [[0.0; 3], [1.0, 0.0, 0.0]];
    assert_eq!(
        statistical_outliers(&two, 2, 2.0, 1).unwrap().keep,
        vec![false, false]
    );
    // Identical points: radius counts them all.
    let same = vec![[5.0; 3]; 10];
    assert!(radius_outliers(&same, 1e-9, 9, 1)
        .unwrap()
        .iter()
        .all(|&k| k));
    assert!(radius_outliers(&same, 1e-9, 10, 1)
        .unwrap()
        .iter()
        .all(|&k| !k));
    assert!(statistical_outliers(&[], 5, 2.0, 1)
        .unwrap()
        .keep
        .is_empty());
    assert!(radius_outliers(&[], 1.0, 5, 1).unwrap().is_empty());
}

#[test]
fn bad_arguments_name_themselves() {
    let p = random_cloud(10, 1, [0.0; 3], 1.0);
    let msg = |r: ipfn_core::Result<_>| format!("{}", r.err().unwrap());
    assert!(msg(statistical_outliers(&p, 0, 2.0, 1).map(|_| ())).contains("k must"));
    for s in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(msg(statistical_outliers(&p, 3, s, 1).map(|_| ())).contains("std_ratio"));
    }
    for r in [0.0, -1.0, f64::NAN] {
        assert!(msg(radius_outliers(&p, r, 3, 1).map(|_| ())).contains("radius"));
    }
    assert!(msg(radius_outliers(&p, 1.0, 0, 1).map(|_| ())).contains("min_points"));
    let mut bad = p.clone();
    bad[4][1] = f64::NAN;
    assert!(msg(statistical_outliers(&bad, 3, 1.0, 1).map(|_| ())).contains("row 4"));
    assert!(msg(radius_outliers(&bad, 1.0, 1, 1).map(|_| ())).contains("row 4"));
}

fn coarse_cloud(max_n: usize) -> impl Strategy<Value = Vec<[f64; 3]>> {
    // Quarter steps: duplicates, exact ties and neighbours at exactly the radius.
    prop::collection::vec(
        prop::array::uniform3((-6i32..6).prop_map(|v| v as f64 * 0.25)),
        1..max_n,
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn coarse_clouds_match_brute(p in coarse_cloud(250), k in 1usize..40, s in 0.1f64..3.0,
                                 r in 1usize..6, nb in 1usize..12, threads in 0i64..3) {
        let (want, avg) = statistical_brute(&p, k, s);
        let got = statistical_outliers(&p, k, s, threads).unwrap();
        prop_assert_eq!(got.mean_distances, avg);
        prop_assert_eq!(got.keep, want);
        let radius = r as f64 * 0.25;
        prop_assert_eq!(radius_outliers(&p, radius, nb, threads).unwrap(),
                        radius_brute(&p, radius, nb));
    }
}
