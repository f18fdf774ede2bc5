//! Fuzzing of every file parser of the workspace, on stable Rust (issue 13 §2).
//!
//! A [`targets::Target`] is one parser: its seed inputs (read from `shared/` samples where they
//! exist, cut down to a few KiB so that a case takes milliseconds, plus built-in seeds), the
//! kinds of its files, and a function that runs the project's real loader on a folder holding
//! one case. A case is the seed files after a few mutations ([`mutate`]): bit flips,
//! interesting values, truncation, chunk edits, splicing, and format-aware edits of text
//! numbers and keys, npy headers, JSON values, PNG chunks (CRC fixed), JPEG markers,
//! safetensors headers and the pickle inside `.pth` zips. Every choice comes from an
//! [`arbitrary::Unstructured`] over bytes drawn from the case seed, so a seed alone replays a
//! case.
//!
//! The [`harness`] runs each case on its own thread with panics caught, a time bound and the
//! counting allocator of [`alloc`] (peak live bytes and the largest request of the case, held
//! against a bound relative to the input size). Crashes, hangs and over-allocations are written
//! to `<crash dir>/<target>/<seed>/` with the input files.
//!
//! `tests/fuzz_ci.rs` runs a bounded number of cases per target; the `cfi2p-fuzz` binary (and
//! `scripts/fuzz-campaign.sh`) runs a long campaign and prints [`report::table`].

pub mod alloc;
pub mod choices;
pub mod crc32;
pub mod harness;
pub mod mutate;
pub mod report;
pub mod seeds;
pub mod targets;

pub use alloc::CountingAlloc;
pub use harness::{Finding, FindingKind, Plan, TargetReport, run_target};
pub use targets::{Target, registry};
