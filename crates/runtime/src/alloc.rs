//! The global allocator of the binaries: mimalloc, told to keep freed pages mapped.
//!
//! A training step allocates and frees hundreds of tensor-sized blocks (84–168 MB each at
//! B = 8). glibc unmaps every block over 32 MiB on free, and mimalloc by default returns
//! pages to the OS after 1 s, so the next step page-faults and zeroes them again (a large
//! share of a coarse step; `crates/kernels/README.md` has the measurement). Linking this crate
//! sets the allocator; [`crate::start`]
//! calls [`keep_freed_pages`]. Resident memory then stays at the run's peak, which a training
//! or evaluation process reaches on its first step anyway.

/// The process's global allocator.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in the vendored mimalloc v3 `mimalloc.h` (libmimalloc-sys 0.1.49,
/// pinned in the workspace), which the Rust bindings do not name.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Never return freed pages to the OS (mimalloc `purge_delay = -1`).
#[allow(unsafe_code)]
pub fn keep_freed_pages() {
    // SAFETY: `mi_option_set` stores a value in mimalloc's global option table (an atomic
    // write); any option index below `_mi_option_last` is valid, and it may be called at any
    // time, before or after the first allocation.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[allow(unsafe_code)]
    #[test]
    fn purge_delay_is_switched_off() {
        keep_freed_pages();
        // SAFETY: reads the same global option table.
        let value = unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) };
        assert_eq!(value, -1);
        // the neighbours keep their defaults: index 15 is the one we meant, not a shifted one
        // (use_numa_nodes = 16 defaults to 0, eager_commit_delay = 14 is deprecated = 1)
        let numa = unsafe { libmimalloc_sys::mi_option_get(16) };
        assert_eq!(numa, 0);
    }
}
