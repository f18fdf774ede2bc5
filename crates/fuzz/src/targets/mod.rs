//! The registry of fuzz targets: one per parser of the workspace, each with its seeds, the
//! layout of its files, its allocation bound and the call of the project's real loader.

mod data;
mod geometry;
mod model;
mod train;

use std::fmt::Display;
use std::path::Path;

use crate::choices::ChoiceBytes;
use crate::mutate::{self, Format};

/// One file of a seed or a case.
#[derive(Debug, Clone)]
pub struct SeedFile {
    /// The path inside the case folder (`v1.0-mini/sample.json`).
    pub name: String,
    /// Its layout, which decides its mutations.
    pub format: Format,
    /// Whether the mutations may touch it (the images and scans beside the nuScenes tables
    /// only let the loader run to its end).
    pub mutable: bool,
    pub bytes: Vec<u8>,
}

/// A seed: the files of one valid (or deliberately foreign) input.
#[derive(Debug, Clone)]
pub struct Seed {
    /// Where it came from (`shared/data/...` or `built-in: ...`).
    pub origin: String,
    pub files: Vec<SeedFile>,
    /// Whether the parser must accept the seed as it is (checked by the CI test; a foreign
    /// format such as a KITTI raw `calib_cam_to_cam.txt` fed to the odometry reader is not).
    pub expect_ok: bool,
}

impl Seed {
    /// A seed of one mutable file that the parser must accept.
    pub fn one(origin: impl Into<String>, name: &str, format: Format, bytes: Vec<u8>) -> Self {
        Self {
            origin: origin.into(),
            files: vec![SeedFile { name: name.into(), format, mutable: true, bytes }],
            expect_ok: true,
        }
    }

    /// The same seed, which the parser may reject.
    pub fn foreign(mut self) -> Self {
        self.expect_ok = false;
        self
    }

    /// Total bytes of its files.
    pub fn len(&self) -> usize {
        self.files.iter().map(|f| f.bytes.len()).sum()
    }

    /// Whether it has no bytes at all.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// How much a case may allocate: `per_input_byte · (bytes of the case's files) + base`, for
/// both the peak of live bytes and the largest single request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AllocBound {
    pub per_input_byte: usize,
    pub base: usize,
}

impl AllocBound {
    /// The bound for an input of `input_bytes`.
    pub fn for_input(&self, input_bytes: usize) -> usize {
        self.per_input_byte.saturating_mul(input_bytes).saturating_add(self.base)
    }
}

/// Raw float records decoded into point vectors: the file read (1×), the decoded points and
/// reflectances (1×), their voxel keys, groups and index map in down-sampling (≈ 5×), a
/// Fortran-order copy for npy (1×), all below 16× (a record of 16 input bytes costs ~112).
pub const RECORDS: AllocBound = AllocBound { per_input_byte: 16, base: 256 << 10 };

/// Text and JSON parsed into structures: a 2-byte token can become a 24-byte `String` or an
/// 8-byte float in a `Vec` that doubles as it grows, a TOML key a map entry of ~100 bytes, so
/// 64× covers the parsed form, the text copy, and the error message; the base covers the
/// parsers' fixed buffers and the defaults a config fills in.
pub const TEXT: AllocBound = AllocBound { per_input_byte: 64, base: 1 << 20 };

/// Decoded PNG: the loader accepts at most [`cfi2p_data::rgb::MAX_PNG_BYTES_PER_FILE_BYTE`]
/// decoded bytes a file byte (deflate's ratio at one bit a pixel); the decoder's buffer, the RGB
/// conversion and the decoder's row buffers are at most three such images. The base covers the
/// decoder's tables and window.
pub const PNG: AllocBound =
    AllocBound { per_input_byte: 3 * cfi2p_data::rgb::MAX_PNG_BYTES_PER_FILE_BYTE, base: 4 << 20 };

/// Decoded JPEG: as [`PNG`] with [`cfi2p_data::rgb::MAX_JPEG_BYTES_PER_FILE_BYTE`] (a bit per
/// 8×8 block at least); the component planes, the colour conversion and the RGB copy are at
/// most three images.
pub const JPEG: AllocBound =
    AllocBound { per_input_byte: 3 * cfi2p_data::rgb::MAX_JPEG_BYTES_PER_FILE_BYTE, base: 4 << 20 };

/// Weight containers: every tensor is copied out of the file once by the reader and once into
/// our `StateDict` / tensor data (their sum cannot exceed the file), the file is read (or
/// mapped) once, pickles hold small objects; 8× with a base for the zip reader's buffers.
pub const CONTAINER: AllocBound = AllocBound { per_input_byte: 8, base: 4 << 20 };

/// What a run of the parser says about a case, other than `Ok`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Verdict {
    /// The parser returned an error: what the fuzzer wants for bad input.
    Rejected(String),
    /// A property of the result that must hold does not (a config that does not parse back
    /// after saving): a bug as much as a panic.
    Broken(String),
}

/// An error as a rejection.
pub fn rejected(e: impl Display) -> Verdict {
    Verdict::Rejected(e.to_string())
}

/// The call of the project's parser on a case folder.
pub type RunFn = fn(&Path) -> Result<(), Verdict>;

/// One parser under test.
#[derive(Debug, Clone)]
pub struct Target {
    /// The name used by `--target` and in the crash folder.
    pub name: &'static str,
    /// What it feeds, to which function.
    pub feeds: &'static str,
    pub seeds: Vec<Seed>,
    pub alloc: AllocBound,
    pub run: RunFn,
}

/// A file of one case, ready to be written into the case folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CaseFile {
    pub name: String,
    pub bytes: Vec<u8>,
}

impl Target {
    /// The files of seed `index` as they are.
    pub fn seed_case(&self, index: usize) -> Vec<CaseFile> {
        self.seeds[index]
            .files
            .iter()
            .map(|f| CaseFile { name: f.name.clone(), bytes: f.bytes.clone() })
            .collect()
    }

    /// The case of `case_seed`: a seed, then 1 (half the cases), 2, 4 or 8 mutations of its
    /// mutable files, splicing with the same file of another seed. One mutation keeps most of
    /// a file intact, so that the parser gets deep; stacked ones reach odd combinations.
    pub fn generate(&self, case_seed: u64) -> Vec<CaseFile> {
        let choice_bytes = ChoiceBytes::from_seed(case_seed);
        let mut c = choice_bytes.choices();
        let seed = c.below(self.seeds.len());
        let mut files = self.seeds[seed].files.clone();
        let mutable: Vec<usize> = (0..files.len()).filter(|&i| files[i].mutable).collect();
        if !mutable.is_empty() {
            let rounds = if c.chance(1, 2) { 1 } else { 2usize << c.below(3) };
            for _ in 0..rounds {
                let i = *c.pick(&mutable);
                let other = &self.seeds[c.below(self.seeds.len())];
                let donor = other.files.iter().find(|f| f.name == files[i].name);
                let file = &mut files[i];
                mutate::mutate(&mut c, file.format, &mut file.bytes, donor.map(|f| &f.bytes[..]));
            }
        }
        files.into_iter().map(|f| CaseFile { name: f.name, bytes: f.bytes }).collect()
    }
}

/// Every target, seeded from `shared` where it is given (else from the built-in seeds only).
pub fn registry(shared: Option<&Path>) -> Vec<Target> {
    let mut targets = data::targets(shared);
    targets.extend(geometry::targets(shared));
    targets.extend(model::targets(shared));
    targets.extend(train::targets(shared));
    targets
}
