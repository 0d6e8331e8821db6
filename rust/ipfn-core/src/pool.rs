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

/// Run `f` on a one-thread pool of the calling thread's own, so that nested rayon calls
/// stay serial even when the caller is not inside any pool (which would otherwise start
/// rayon's global pool). One pool per calling thread, not one per process: with a shared
/// one-thread pool, serial calls from different threads (the pipeline's batch workers, a
/// server's request threads) queued behind each other and never ran at the same time.
fn with_serial<R: Send, F: FnOnce() -> R + Send>(f: F) -> R {
    if rayon::current_thread_index().is_some() && rayon::current_num_threads() == 1 {
        return f(); // already on a one-thread pool (a nested call)
    }
    let pid = std::process::id();
    let pool = SERIAL.with(|cell| {
        let mut slot = cell.borrow_mut();
        if slot.as_ref().is_some_and(|(owner, _)| *owner != pid) {
            // Forked child: the pool's thread lives only in the parent.
            if let Some(stale) = slot.take() {
                std::mem::forget(stale);
            }
        }
        slot.get_or_insert_with(|| {
            let pool = ThreadPoolBuilder::new()
                .num_threads(1)
                .thread_name(|_| "ipfn-serial".to_string())
                .build()
                .expect("failed to spawn a rayon worker thread");
            (pid, Arc::new(pool))
        })
        .1
        .clone()
    });
    pool.install(f)
}

thread_local! {
    /// The calling thread's one-thread pool and the pid that built it.
    static SERIAL: std::cell::RefCell<Option<(u32, Arc<ThreadPool>)>> =
        const { std::cell::RefCell::new(None) };
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::time::{Duration, Instant};

    /// Serial calls from two threads must be able to run at the same time: each waits
    /// (up to 20 s) inside the call for the other to arrive. With one shared one-thread
    /// pool the second call could not start until the first returned.
    #[test]
    fn serial_calls_from_two_threads_overlap() {
        let inside = AtomicUsize::new(0);
        let both = std::thread::scope(|s| {
            let calls: Vec<_> = (0..2)
                .map(|_| {
                    s.spawn(|| {
                        with_threads(1, || {
                            inside.fetch_add(1, Ordering::SeqCst);
                            let deadline = Instant::now() + Duration::from_secs(20);
                            while inside.load(Ordering::SeqCst) < 2 && Instant::now() < deadline {
                                std::thread::yield_now();
                            }
                            inside.load(Ordering::SeqCst) == 2
                        })
                    })
                })
                .collect();
            calls
                .into_iter()
                .map(|c| c.join().unwrap())
                .collect::<Vec<_>>()
        });
        assert_eq!(both, vec![true, true]);
    }

    #[test]
    fn nested_serial_call_runs_inline() {
        let outer = with_threads(1, rayon::current_thread_index);
        let nested = with_threads(1, || with_threads(1, rayon::current_num_threads));
        assert_eq!(outer, Some(0));
        assert_eq!(nested, 1);
    }
}
