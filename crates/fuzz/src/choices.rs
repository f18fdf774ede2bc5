//! The source of every random choice of a case: [`arbitrary::Unstructured`] over bytes drawn
//! from the case seed, with infallible helpers (an exhausted buffer yields the lowest choice,
//! as `Unstructured` does, so a case never fails to generate).

use arbitrary::Unstructured;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Bytes of choice data a case draws: far more than the few dozen choices of its mutations
/// use, so the buffer is not exhausted in practice.
pub const CHOICE_BYTES: usize = 16 * 1024;

/// The owned choice bytes of one case.
#[derive(Debug, Clone)]
pub struct ChoiceBytes(Vec<u8>);

impl ChoiceBytes {
    /// The bytes of the case with this seed (PCG-64, so identical on every platform).
    pub fn from_seed(seed: u64) -> Self {
        let mut rng = Pcg64::seed_from_u64(seed);
        let mut bytes = vec![0u8; CHOICE_BYTES];
        rng.fill_bytes(&mut bytes);
        Self(bytes)
    }

    /// A reader over them.
    pub fn choices(&self) -> Choices<'_> {
        Choices(Unstructured::new(&self.0))
    }
}

/// Infallible choices over an [`Unstructured`].
#[derive(Debug)]
pub struct Choices<'a>(Unstructured<'a>);

impl Choices<'_> {
    /// A value in `lo..=hi`.
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        if hi <= lo {
            return lo;
        }
        self.0.int_in_range(lo..=hi).unwrap_or(lo)
    }

    /// A value in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 { 0 } else { self.range(0, n - 1) }
    }

    /// One of `items` (which must not be empty).
    pub fn pick<'b, T>(&mut self, items: &'b [T]) -> &'b T {
        &items[self.below(items.len())]
    }

    /// True with probability `num / den`.
    pub fn chance(&mut self, num: u32, den: u32) -> bool {
        self.0.ratio(num, den).unwrap_or(false)
    }

    /// An arbitrary byte.
    pub fn byte(&mut self) -> u8 {
        self.0.arbitrary::<u8>().unwrap_or(0)
    }

    /// An arbitrary `u64`.
    pub fn u64(&mut self) -> u64 {
        self.0.arbitrary::<u64>().unwrap_or(0)
    }

    /// `n` arbitrary bytes (fewer when the buffer runs out).
    pub fn bytes(&mut self, n: usize) -> Vec<u8> {
        let n = n.min(self.0.len());
        self.0.bytes(n).map(<[u8]>::to_vec).unwrap_or_default()
    }

    /// An index into `0..len` biased to the ends (where headers and truncations live) one time
    /// in four.
    pub fn position(&mut self, len: usize) -> usize {
        if len == 0 {
            return 0;
        }
        if self.chance(1, 4) {
            let edge = self.below(len.min(16));
            if self.chance(1, 2) { edge } else { len - 1 - edge }
        } else {
            self.below(len)
        }
    }
}
