//! A counting global allocator: the system allocator with the live bytes, their peak and the
//! largest single request tracked, so the harness can hold each case to an allocation bound.
//!
//! Declare it in the binary or test that runs the harness:
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOC: cfi2p_fuzz::CountingAlloc = cfi2p_fuzz::CountingAlloc;
//! ```
//!
//! The counters are process-wide (a parser may allocate on rayon's threads too), so cases run
//! one at a time. A request the machine could not survive is refused (a null pointer):
//! fallible callers (`try_reserve`) get an error, which the harness still counts as an
//! over-allocation; infallible ones abort the process, and the line written here first names
//! the case so it can be replayed.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering::Relaxed};

/// A single request above this is refused: no parser of a few-MiB input needs 1 GiB at once,
/// and a corrupt size field asks for far more (the machine has ~23 GiB, shared).
pub const MAX_SINGLE_REQUEST: usize = 1 << 30;
/// Live bytes a case may add before further requests are refused (many smaller requests
/// would otherwise exhaust memory as surely as one huge one).
pub const MAX_CASE_LIVE: usize = 4 << 30;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
static LARGEST: AtomicUsize = AtomicUsize::new(0);
static BASE: AtomicUsize = AtomicUsize::new(0);
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static ARMED: AtomicBool = AtomicBool::new(false);
static REFUSED: AtomicBool = AtomicBool::new(false);
// the case in flight, for the line written before an abort (no allocation possible there)
static TARGET_PTR: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());
static TARGET_LEN: AtomicUsize = AtomicUsize::new(0);
static SEED: AtomicU64 = AtomicU64::new(0);

/// The system allocator, counted.
#[derive(Debug, Clone, Copy, Default)]
pub struct CountingAlloc;

/// What one case allocated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CaseStats {
    /// The most bytes live at once beyond those live when the case began.
    pub peak_bytes: usize,
    /// The largest single request (refused ones included).
    pub largest_request: usize,
    /// Whether a request was refused ([`MAX_SINGLE_REQUEST`], [`MAX_CASE_LIVE`]).
    pub refused: bool,
}

/// Starts the accounting of one case (`target`, `seed` name it if the process must abort).
pub fn begin_case(target: &'static str, seed: u64) {
    TARGET_PTR.store(target.as_ptr().cast_mut(), Relaxed);
    TARGET_LEN.store(target.len(), Relaxed);
    SEED.store(seed, Relaxed);
    let live = LIVE.load(Relaxed);
    BASE.store(live, Relaxed);
    PEAK.store(live, Relaxed);
    LARGEST.store(0, Relaxed);
    REFUSED.store(false, Relaxed);
    ARMED.store(true, Relaxed);
}

/// Ends the accounting begun by [`begin_case`].
pub fn end_case() -> CaseStats {
    ARMED.store(false, Relaxed);
    CaseStats {
        peak_bytes: PEAK.load(Relaxed).saturating_sub(BASE.load(Relaxed)),
        largest_request: LARGEST.load(Relaxed),
        refused: REFUSED.load(Relaxed),
    }
}

/// Whether [`CountingAlloc`] is the global allocator (else every count stays zero and no
/// over-allocation could be seen).
pub fn is_installed() -> bool {
    let before = ALLOCATIONS.load(Relaxed);
    let probe = std::hint::black_box(vec![0u8; 64]);
    drop(probe);
    ALLOCATIONS.load(Relaxed) > before
}

/// Bytes live now (all threads).
pub fn live_bytes() -> usize {
    LIVE.load(Relaxed)
}

/// Whether a request of `size` more bytes must be refused.
fn refuse(size: usize) -> bool {
    size > MAX_SINGLE_REQUEST
        || (ARMED.load(Relaxed)
            && LIVE.load(Relaxed).saturating_add(size)
                > BASE.load(Relaxed).saturating_add(MAX_CASE_LIVE))
}

/// Records a refused request and names the case on stderr (without allocating: formatting
/// integers into the unbuffered stderr needs no heap).
fn report_refusal(size: usize) {
    LARGEST.fetch_max(size, Relaxed);
    REFUSED.store(true, Relaxed);
    let (ptr, len) = (TARGET_PTR.load(Relaxed), TARGET_LEN.load(Relaxed));
    let target: &str = if ptr.is_null() {
        "-"
    } else {
        // SAFETY: `ptr`/`len` come from a `&'static str` stored by `begin_case`.
        #[allow(unsafe_code)]
        unsafe {
            std::str::from_utf8_unchecked(std::slice::from_raw_parts(ptr, len))
        }
    };
    let _ = writeln!(
        std::io::stderr(),
        "cfi2p-fuzz: refused a request of {size} bytes (limits: {MAX_SINGLE_REQUEST} at once, \
         {MAX_CASE_LIVE} live a case) in target {target}, case seed {:#018x}; replay with \
         `cfi2p-fuzz --target {target} --replay {:#018x}`",
        SEED.load(Relaxed),
        SEED.load(Relaxed),
    );
}

fn grew(size: usize) {
    ALLOCATIONS.fetch_add(1, Relaxed);
    let live = LIVE.fetch_add(size, Relaxed) + size;
    PEAK.fetch_max(live, Relaxed);
}

// SAFETY: every method forwards to `System` with the caller's layout and pointer unchanged;
// the counters are atomics and never unwind or allocate. Refusing returns null, which the
// `GlobalAlloc` contract allows.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let size = layout.size();
        if refuse(size) {
            report_refusal(size);
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's layout, as `GlobalAlloc::alloc` requires.
        let ptr = unsafe { System.alloc(layout) };
        if !ptr.is_null() {
            LARGEST.fetch_max(size, Relaxed);
            grew(size);
        }
        ptr
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let size = layout.size();
        if refuse(size) {
            report_refusal(size);
            return std::ptr::null_mut();
        }
        // SAFETY: as in `alloc`.
        let ptr = unsafe { System.alloc_zeroed(layout) };
        if !ptr.is_null() {
            LARGEST.fetch_max(size, Relaxed);
            grew(size);
        }
        ptr
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by this allocator (hence by `System`) with `layout`.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Relaxed);
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let old = layout.size();
        if new_size > old && refuse(new_size - old) || new_size > MAX_SINGLE_REQUEST {
            report_refusal(new_size);
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's pointer, layout and size, as `GlobalAlloc::realloc` requires.
        let new = unsafe { System.realloc(ptr, layout, new_size) };
        if !new.is_null() {
            LARGEST.fetch_max(new_size, Relaxed);
            if new_size >= old {
                grew(new_size - old);
            } else {
                LIVE.fetch_sub(old - new_size, Relaxed);
            }
        }
        new
    }
}
