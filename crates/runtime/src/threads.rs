//! The CPU thread pool of the binaries: the main thread is one of rayon's workers.
//!
//! flex runs its kernels on rayon's global pool, by default one worker per core with the main
//! thread only waiting on them. The serial parts of a step (autodiff bookkeeping, small ops)
//! then run on a third thread while idle workers spin in `sched_yield`, and on two cores the
//! three compete for the cores. With the main thread as worker 0 the serial work runs where a
//! worker would (`crates/kernels/README.md` has the measurement).
//! [`crate::start`] calls [`main_thread_joins_pool`] (the pool size stays rayon's:
//! `RAYON_NUM_THREADS`, else one per core).
//!
//! With a single worker the main thread stays out of the pool: it blocks on the training data
//! loader, whose rayon jobs would then have no worker left to run them (a deadlock).

/// Builds rayon's global pool with the calling thread as its worker 0 (when the pool has two
/// or more workers).
///
/// # Errors
/// If the global pool was already built (something used rayon before this call).
pub fn main_thread_joins_pool() -> Result<(), rayon::ThreadPoolBuildError> {
    builder(pool_size()).build_global()
}

/// rayon's pool size: `RAYON_NUM_THREADS` when it is a positive number, else one per core.
pub fn pool_size() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

fn builder(threads: usize) -> rayon::ThreadPoolBuilder {
    let builder = rayon::ThreadPoolBuilder::new().num_threads(threads);
    if threads >= 2 { builder.use_current_thread() } else { builder }
}

#[cfg(test)]
mod tests {
    use std::sync::mpsc;
    use std::time::Duration;

    use rayon::prelude::*;

    use super::*;

    #[test]
    fn a_single_worker_runs_jobs_while_the_building_thread_waits() {
        // the training loop's shape: the main thread waits on the loader, whose work is rayon's
        let pool = builder(1).build().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::scope(|scope| {
            scope.spawn(|| tx.send(pool.install(|| (0..1000u64).into_par_iter().sum::<u64>())));
            assert_eq!(rx.recv_timeout(Duration::from_secs(30)), Ok(499_500));
        });
    }
}
