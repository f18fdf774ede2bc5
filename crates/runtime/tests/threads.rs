//! `main_thread_joins_pool` in a test binary of its own: it builds the process-wide pool.

use rayon::prelude::*;

#[test]
fn the_calling_thread_becomes_worker_zero_and_parallel_work_still_runs() {
    assert_eq!(rayon::current_thread_index(), None);
    cfi2p_runtime::threads::main_thread_joins_pool().expect("first build of the global pool");
    // worker 0 when the pool has two or more workers (a single worker is a thread of its own)
    let expected = (cfi2p_runtime::threads::pool_size() >= 2).then_some(0);
    assert_eq!(rayon::current_thread_index(), expected);
    let sum: u64 = (0..100_000u64).into_par_iter().map(|v| v * 2).sum();
    assert_eq!(sum, 99_999 * 100_000);
    assert!(cfi2p_runtime::threads::main_thread_joins_pool().is_err(), "the pool exists now");
}
