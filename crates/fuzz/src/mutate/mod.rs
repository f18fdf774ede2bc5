//! Mutations of one file of a case, by format: each format-aware mutator knows the layout
//! (headers, chunks, tokens) and falls back to the format-blind ones of [`bytes`] for input
//! that no longer has it. One time in four a format-blind mutation is used anyway: the
//! format-aware ones keep a file well formed, which is not all a parser meets.

pub mod bytes;
pub mod container;
pub mod jpeg;
pub mod json;
pub mod npy;
pub mod png;
pub mod text;

use crate::choices::Choices;

/// A mutated file is cut to this size: the largest seed is well under it, and a parser's
/// cost should be judged on inputs of the size it meets.
pub const MAX_FILE_BYTES: usize = 4 << 20;

/// How a file is laid out, which decides its mutations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Raw records (velodyne `.bin`, `.pcd.bin`, `problems.bin`, burnpack).
    Binary,
    /// Line- and token-oriented text (`calib.txt`, poses, TOML, intrinsics).
    Text,
    /// JSON documents.
    Json,
    /// NumPy `.npy`.
    Npy,
    /// PNG images.
    Png,
    /// JPEG images.
    Jpeg,
    /// safetensors.
    Safetensors,
    /// PyTorch `.pth` (ZIP or legacy pickle).
    Pth,
}

/// One mutation of `data` (a file of `format`); `donor` is another input to splice with.
pub fn mutate(c: &mut Choices, format: Format, data: &mut Vec<u8>, donor: Option<&[u8]>) {
    if c.chance(1, 4) {
        bytes::mutate(c, data, donor);
    } else {
        match format {
            Format::Binary => bytes::mutate(c, data, donor),
            Format::Text => text::mutate(c, data),
            Format::Json => json::mutate(c, data),
            Format::Npy => npy::mutate(c, data, donor),
            Format::Png => png::mutate(c, data, donor),
            Format::Jpeg => jpeg::mutate(c, data, donor),
            Format::Safetensors => container::mutate_safetensors(c, data, donor),
            Format::Pth => container::mutate_pth(c, data, donor),
        }
    }
    data.truncate(MAX_FILE_BYTES);
}
