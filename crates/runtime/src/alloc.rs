//! The global allocator of the binaries: mimalloc, told to keep freed pages mapped in
//! training and to return them after a short delay in inference.
//!
//! A training step allocates and frees hundreds of tensor-sized blocks (84–168 MB each at
//! B = 8). glibc unmaps every block over 32 MiB on free, and mimalloc by default returns
//! pages to the OS after 1 s, so the next step page-faults and zeroes them again (a large
//! share of a coarse step; `crates/kernels/README.md` has the measurement). Linking this crate
//! sets the allocator; [`crate::start`]
//! calls [`keep_freed_pages`]. Resident memory then stays at the run's peak, which a training
//! process reaches on its first step anyway. An inference process (evaluation, registration:
//! [`crate::start_inference`]) returns freed pages after [`INFERENCE_PURGE_DELAY_MS`] instead,
//! which keeps its peak nearer what is live at no time cost we could measure.

/// The process's global allocator.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in the vendored mimalloc v3 `mimalloc.h` (libmimalloc-sys 0.1.49,
/// pinned in the workspace), which the Rust bindings do not name.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// How long an inference process keeps freed pages before returning them to the OS.
///
/// Kept forever (training's setting), most of the eval's peak RSS is memory freed and not
/// reused. The bench's eval (fixture weights, KITTI sample, 5 runs, each delay interleaved
/// with keeping the pages, 2026-12-21 22:05–22:16): kept 304–306 MiB; 50 ms 252–264 MiB but
/// 12–21 % slower (blocks fault in again); 200 ms 277–284 MiB in 1.08–1.15 s against
/// 1.07–1.28 s kept; 500 ms 285–294 MiB, time equal. Returning them at once: 207 MiB, 2× the
/// time.
pub const INFERENCE_PURGE_DELAY_MS: std::ffi::c_long = 200;

/// Never return freed pages to the OS (mimalloc `purge_delay = -1`): training.
pub fn keep_freed_pages() {
    set_purge_delay(-1);
}

/// Return freed pages to the OS [`INFERENCE_PURGE_DELAY_MS`] after they are freed: evaluation
/// and registration, whose peak is then close to what is live.
pub fn return_freed_pages() {
    set_purge_delay(INFERENCE_PURGE_DELAY_MS);
}

/// Return freed pages to the OS as soon as they are freed: slow (every large block faults in
/// again), for measuring what is live from the resident size (the bench's memory breakdown).
pub fn return_freed_pages_at_once() {
    set_purge_delay(0);
}

/// mimalloc's `purge_delay` in milliseconds (-1: never).
#[allow(unsafe_code)]
fn set_purge_delay(ms: std::ffi::c_long) {
    // SAFETY: `mi_option_set` stores a value in mimalloc's global option table (an atomic
    // write); any option index below `_mi_option_last` is valid, and it may be called at any
    // time, before or after the first allocation.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, ms) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[allow(unsafe_code)]
    #[test]
    fn purge_delay_is_switched_off_and_back_on() {
        // SAFETY: reads the same global option table.
        let get = || unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) };
        return_freed_pages();
        assert_eq!(get(), INFERENCE_PURGE_DELAY_MS);
        keep_freed_pages();
        let value = get();
        assert_eq!(value, -1);
        // the neighbours keep their defaults: index 15 is the one we meant, not a shifted one
        // (use_numa_nodes = 16 defaults to 0, eager_commit_delay = 14 is deprecated = 1)
        let numa = unsafe { libmimalloc_sys::mi_option_get(16) };
        assert_eq!(numa, 0);
    }
}
