//! Argmax stitching: each point takes its values from the patch where its weight is highest.
//!
//! One pass over the `R*P` memberships scatters a packed 64-bit key per point with an atomic
//! max: high 32 bits = the weight mapped to an order-preserving integer, low 32 bits =
//! `u32::MAX - (r*P + j)` so that equal weights go to the lowest patch (then column). Max is
//! commutative, so the result does not depend on the thread count or scheduling. A second
//! pass gathers each point's row. Time and memory O(N + R*P), never an R x N matrix.
use std::sync::atomic::{AtomicU64, Ordering};

use rayon::prelude::*;

use crate::pool::with_threads;
use crate::validate::{check_indices, invalid};
use crate::Result;

/// Order-preserving map of a non-NaN f32 onto u32.
#[inline(always)]
fn ordered_bits(w: f32) -> u32 {
    let b = w.to_bits();
    if b & 0x8000_0000 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// Stitch `(R, P, C)` patch values into `(N, C)` point values.
///
/// `patch_indices`, `weights`: `(R, P)`; returns `(values (N*C), owner (N))` where
/// `owner[i]` is the winning patch of point `i`, or -1 (values row 0) when `i` is in no patch.
pub fn stitch(
    patch_indices: &[i64],
    weights: &[f32],
    patch_values: &[f32],
    shape: (usize, usize, usize),
    n_points: usize,
    num_threads: i64,
) -> Result<(Vec<f32>, Vec<i64>)> {
    let (r, p, c) = shape;
    if r == 0 || p == 0 || c == 0 {
        return invalid(format!(
            "patch_values must be a non-empty (R, P, C) array, got ({r}, {p}, {c})"
        ));
    }
    if patch_indices.len() != r * p || weights.len() != r * p || patch_values.len() != r * p * c {
        return invalid(format!(
            "patch_indices ({}), weights ({}) and patch_values ({}) sizes disagree with (R, P, C) = ({r}, {p}, {c})",
            patch_indices.len(),
            weights.len(),
            patch_values.len()
        ));
    }
    if n_points == 0 {
        return invalid("n_points must be >= 1".into());
    }
    if r * p >= u32::MAX as usize {
        return invalid(format!("at most 2^32 - 2 patch memberships, got {}", r * p));
    }
    check_indices("patch_indices", patch_indices, n_points)?;
    if let Some(i) = weights.iter().position(|w| w.is_nan()) {
        return invalid(format!("weights must not be NaN (flat index {i})"));
    }
    let mut values = vec![0f32; n_points * c];
    let mut owner = vec![-1i64; n_points];
    with_threads(num_threads, || {
        // 0 = no patch: every real key is > 0 because ordered_bits of a non-NaN is > 0.
        let keys: Vec<AtomicU64> = (0..n_points)
            .into_par_iter()
            .map(|_| AtomicU64::new(0))
            .collect();
        patch_indices
            .par_iter()
            .zip(weights.par_iter())
            .enumerate()
            .with_min_len(4096)
            .for_each(|(flat, (&i, &w))| {
                let key = ((ordered_bits(w) as u64) << 32) | (u32::MAX - flat as u32) as u64;
                let slot = &keys[i as usize];
                // Most memberships lose: a plain load avoids the CAS loop for them.
                let mut cur = slot.load(Ordering::Relaxed);
                while key > cur {
                    match slot.compare_exchange_weak(cur, key, Ordering::Relaxed, Ordering::Relaxed)
                    {
                        Ok(_) => break,
                        Err(now) => cur = now,
                    }
                }
            });
        values
            .par_chunks_mut(c)
            .zip(owner.par_iter_mut())
            .zip(keys.par_iter())
            .with_min_len(1024)
            .for_each(|((row, own), key)| {
                let key = key.load(Ordering::Relaxed);
                if key != 0 {
                    let flat = (u32::MAX - key as u32) as usize;
                    *own = (flat / p) as i64;
                    row.copy_from_slice(&patch_values[flat * c..(flat + 1) * c]);
                }
            });
    });
    Ok((values, owner))
}
