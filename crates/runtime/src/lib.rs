//! The process set-up of the cfi2p binaries, kept out of the libraries: linking this crate
//! makes mimalloc the process's global allocator, and [`start`], called first in `main`, keeps
//! freed pages mapped and makes the main thread a worker of rayon's pool. [`main`] wraps a
//! binary's body: [`start`], then the body, and any error or panic as one line on stderr.
//!
//! Only the crates that build binaries (the train crate, benchmarks) depend on it; the model
//! and data libraries run on whatever allocator and pool their user sets up.

pub mod alloc;
pub mod cli;
pub mod threads;

pub use cli::{main, main_inference, run};

/// The one start-up call of every binary: [`alloc::keep_freed_pages`], then
/// [`threads::main_thread_joins_pool`].
///
/// # Errors
/// If rayon's global pool was already built (something used rayon before this call).
pub fn start() -> Result<(), rayon::ThreadPoolBuildError> {
    alloc::keep_freed_pages();
    threads::main_thread_joins_pool()
}

/// [`start`] for the inference binaries (evaluation, registration, export): freed pages go
/// back to the OS after [`alloc::INFERENCE_PURGE_DELAY_MS`] instead of staying mapped.
///
/// # Errors
/// As [`start`].
pub fn start_inference() -> Result<(), rayon::ThreadPoolBuildError> {
    start()?;
    alloc::return_freed_pages();
    Ok(())
}
