//! A rayon thread pool that survives `fork`.
//!
//! A process that forks after rayon's global pool has started leaves the child with a pool
//! whose threads do not exist: the child's first parallel call waits forever (Python data
//! loaders fork their workers by default on Linux). [`install`] runs work in a pool owned
//! by the current process: a child, seeing another process id, builds its own.

use std::sync::{Arc, Mutex, PoisonError};

use rayon::ThreadPool;

use crate::error::{CoreError, Result};

static POOL: Mutex<Option<(u32, Arc<ThreadPool>)>> = Mutex::new(None);

fn process_pool() -> Result<Arc<ThreadPool>> {
    let pid = std::process::id();
    let mut slot = POOL.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some((owner, pool)) = slot.as_ref() {
        if *owner == pid {
            return Ok(Arc::clone(pool));
        }
    }
    // the inherited pool (if any) has no threads here; never drop it, that would signal them
    if let Some((_, stale)) = slot.take() {
        std::mem::forget(stale);
    }
    // thread count: RAYON_NUM_THREADS if set, else the logical CPUs (rayon's default)
    let pool = rayon::ThreadPoolBuilder::new()
        .build()
        .map_err(|e| CoreError::invalid("thread pool", e.to_string()))?;
    let pool = Arc::new(pool);
    *slot = Some((pid, Arc::clone(&pool)));
    Ok(pool)
}

/// Run `work` (which may use rayon's parallel iterators) in this process's pool.
pub fn install<R: Send>(work: impl FnOnce() -> R + Send) -> Result<R> {
    Ok(process_pool()?.install(work))
}

#[cfg(test)]
mod tests {
    use rayon::prelude::*;

    #[test]
    fn runs_parallel_work() {
        let sum: u64 = super::install(|| (0..1000_u64).into_par_iter().sum()).unwrap();
        assert_eq!(sum, 499_500);
    }
}
