//! The CPU thread pool of our binaries: the main thread is one of rayon's workers.
//!
//! flex runs its kernels on rayon's global pool, by default one worker per core with the main
//! thread only waiting on them. The serial parts of a step (autodiff bookkeeping, small ops)
//! then run on a third thread while idle workers spin in `sched_yield`, and on two cores the
//! three compete: 225 k involuntary context switches in a 22 s benchmark run. With the main
//! thread as worker 0 the serial work runs where a worker would (270 switches), and the coarse
//! training step at B = 2 went from 9.0–9.2 to 7.9–8.0 s in interleaved runs. Each binary calls
//! [`main_thread_joins_pool`] first thing in `main` (the pool size stays rayon's:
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
    let builder = rayon::ThreadPoolBuilder::new();
    if pool_size() >= 2 { builder.use_current_thread() } else { builder }.build_global()
}

/// rayon's pool size: `RAYON_NUM_THREADS` when it is a positive number, else one per core.
fn pool_size() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}
