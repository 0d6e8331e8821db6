//! Cached rayon thread pools, one per requested size, safe across `fork`.
//!
//! We never use rayon's global pool: after `fork` (PyTorch DataLoader workers) the child
//! inherits a pool whose worker threads do not exist, and the first parallel call would hang.
//! Each cached pool remembers the pid that created it; a child sees a different pid, leaks
//! the stale pools (dropping them would talk to threads that are gone) and builds new ones.
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use rayon::{ThreadPool, ThreadPoolBuilder};

struct PoolCache {
    pid: u32,
    pools: HashMap<usize, Arc<ThreadPool>>,
}

static CACHE: Mutex<Option<PoolCache>> = Mutex::new(None);

/// Number of worker threads for a `num_threads` knob: -1 (or any negative) = all cores,
/// 0 or 1 = serial, n = n threads.
pub fn resolve_threads(num_threads: i64) -> usize {
    if num_threads < 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        (num_threads as usize).max(1)
    }
}

fn pool_for(threads: usize) -> Arc<ThreadPool> {
    let pid = std::process::id();
    // A poisoned lock only means another call panicked while holding it; the map is still valid.
    let mut guard = CACHE.lock().unwrap_or_else(|e| e.into_inner());
    if guard.as_ref().is_some_and(|c| c.pid != pid) {
        // Forked child: the pools' threads live only in the parent.
        if let Some(stale) = guard.take() {
            std::mem::forget(stale);
        }
    }
    let cache = guard.get_or_insert_with(|| PoolCache {
        pid,
        pools: HashMap::new(),
    });
    cache
        .pools
        .entry(threads)
        .or_insert_with(|| {
            Arc::new(
                ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("ipfn-{i}"))
                    .build()
                    .expect("failed to spawn rayon worker threads"),
            )
        })
        .clone()
}

/// Run `f` inside a rayon pool of the size `num_threads` asks for (see [`resolve_threads`]).
/// Serial requests run on the calling thread: no pool, no thread hop.
pub fn with_threads<R: Send, F: FnOnce() -> R + Send>(num_threads: i64, f: F) -> R {
    let threads = resolve_threads(num_threads);
    if threads <= 1 {
        return with_serial(f);
    }
    pool_for(threads).install(f)
}

/// Run `f` on a one-thread pool so that nested rayon calls stay serial even when the
/// caller is not inside any pool (which would otherwise start rayon's global pool).
fn with_serial<R: Send, F: FnOnce() -> R + Send>(f: F) -> R {
    pool_for(1).install(f)
}
