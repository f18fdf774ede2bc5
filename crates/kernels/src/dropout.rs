//! Dropout for the fused training kernels: masks drawn row by row from a counter-based
//! generator, so a backward pass draws the same mask again instead of storing it, and rows
//! can be drawn in parallel in any order.

use burn::nn::Dropout;
use burn::prelude::*;
use burn::tensor::Distribution;

/// A dropout mask: each row's keep multipliers (`1/(1 − p)` or 0) drawn from SplitMix64
/// seeded by `seed` and the row's index, 32 bits per entry.
#[derive(Debug, Clone, Copy)]
pub(crate) struct DropMask {
    seed: u64,
    /// An entry is dropped when its 32 random bits are below this.
    threshold: u64,
    inv_keep: f32,
}

impl DropMask {
    /// A mask dropping with probability `prob` (0 keeps everything).
    pub(crate) fn new(prob: f64, seed: u64) -> Self {
        assert!((0.0..1.0).contains(&prob), "dropout probability {prob} outside [0, 1)");
        let threshold = (prob * 4_294_967_296.0).round() as u64;
        Self { seed, threshold, inv_keep: (1.0 / (1.0 - prob)) as f32 }
    }

    /// Whether every multiplier is 1 (probability 0: inference, or dropout off).
    #[inline(always)]
    pub(crate) fn keeps_all(&self) -> bool {
        self.threshold == 0
    }

    /// The multipliers of row `row` (`out.len()` entries).
    #[inline(always)]
    pub(crate) fn row(&self, row: u64, out: &mut [f32]) {
        if self.keeps_all() {
            out.fill(1.0);
            return;
        }
        let mut state = self.seed ^ row.wrapping_mul(0xD1B5_4A32_D192_ED03);
        let mut next = || {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        };
        let keep = |bits: u64| if bits >= self.threshold { self.inv_keep } else { 0.0 };
        let mut pairs = out.chunks_exact_mut(2);
        for pair in &mut pairs {
            let z = next();
            pair[0] = keep(z & 0xFFFF_FFFF);
            pair[1] = keep(z >> 32);
        }
        if let [last] = pairs.into_remainder() {
            *last = keep(next() & 0xFFFF_FFFF);
        }
    }
}

impl DropMask {
    /// The mask of `dropout` for one call on `device`: its probability when the layer is in
    /// training mode (0 otherwise), with a seed drawn from the device's generator, so that
    /// `device.seed` makes the masks reproducible as it does Burn's dropout.
    pub(crate) fn of(dropout: &Dropout, device: &Device) -> Self {
        let prob = if dropout.training.is_enabled() { dropout.prob } else { 0.0 };
        if prob == 0.0 {
            return Self::new(0.0, 0);
        }
        // 31 bits a draw: flex's integers are i32
        let bits =
            Tensor::<1, Int>::random([2], Distribution::Uniform(0.0, 2_147_483_647.0), device)
                .into_data()
                .convert::<i64>()
                .try_into_vec::<i64>()
                .expect("i64 draws");
        Self::new(prob, ((bits[0] as u64) << 31) ^ bits[1] as u64)
    }

    /// A second, independent mask of the same probability (another seed from this one's).
    pub(crate) fn next(&self) -> Self {
        Self { seed: self.seed.rotate_left(29) ^ 0x6A09_E667_F3BC_C908, ..*self }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dropout_mask_keeps_at_the_configured_rate_and_rescales() {
        let (p, s) = (0.1, 5_001);
        let mask = DropMask::new(p, 7);
        let mut rows = vec![vec![0f32; s]; 40];
        for (r, row) in rows.iter_mut().enumerate() {
            mask.row(r as u64, row);
        }
        let all: Vec<f32> = rows.concat();
        let dropped = all.iter().filter(|&&x| x == 0.0).count() as f64 / all.len() as f64;
        // 200 k draws: the standard deviation of the rate is 6.7e-4
        assert!((dropped - p).abs() < 4e-3, "dropped {dropped}");
        let kept = (1.0 / (1.0 - p)) as f32;
        assert!(all.iter().all(|&x| x == 0.0 || x == kept), "multipliers are 0 or 1/(1 − p)");
        assert_ne!(rows[0], rows[1], "rows draw their own masks");
        let mut again = vec![0f32; s];
        mask.row(3, &mut again);
        assert_eq!(again, rows[3], "a row's mask is the same when drawn again");
        DropMask::new(0.0, 7).row(0, &mut again);
        assert!(again.iter().all(|&x| x == 1.0), "no dropout keeps everything");
    }

    #[test]
    fn a_second_mask_is_independent_of_the_first() {
        let first = DropMask::new(0.5, 99);
        let (mut a, mut b) = (vec![0f32; 64], vec![0f32; 64]);
        first.row(0, &mut a);
        first.next().row(0, &mut b);
        assert_ne!(a, b);
    }
}
