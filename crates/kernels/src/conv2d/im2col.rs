//! The kernel: unfolding one sample's input into the matrix of its convolution windows.

use rayon::prelude::*;

/// The window geometry of an undilated 2-D convolution.
pub(super) struct Im2col {
    pub(super) input: [usize; 2],
    pub(super) kernel: [usize; 2],
    pub(super) stride: [usize; 2],
    pub(super) pad: [usize; 2],
    pub(super) output: [usize; 2],
}

impl Im2col {
    /// `cols[(ci, ky, kx), (oy, ox)] = x[ci, oy·sh + ky − pt, ox·sw + kx − pl]` (0 outside), for
    /// one sample `x: [Cin, H, W]`; rows in the weight's `(cin, ky, kx)` order.
    pub(super) fn cols(&self, x: &[f32], cin: usize) -> Vec<f32> {
        let ([h, w], [kh, kw], [sh, sw], [pt, pl], [ho, wo]) =
            (self.input, self.kernel, self.stride, self.pad, self.output);
        let mut cols = vec![0f32; cin * kh * kw * ho * wo];
        cols.par_chunks_mut((ho * wo).max(1)).enumerate().for_each(|(r, dst)| {
            let (ci, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
            let plane = &x[ci * h * w..(ci + 1) * h * w];
            // the output columns whose input column ox·sw + kx − pl lies in 0..w
            let ox_lo = pl.saturating_sub(kx).div_ceil(sw);
            let ox_hi = (w + pl).saturating_sub(kx).div_ceil(sw).min(wo);
            for oy in 0..ho {
                let Some(iy) = (oy * sh + ky).checked_sub(pt).filter(|&iy| iy < h) else {
                    continue; // a padding row: stays 0
                };
                let src = &plane[iy * w..(iy + 1) * w];
                let row = &mut dst[oy * wo..(oy + 1) * wo];
                if ox_lo >= ox_hi {
                    continue;
                }
                let ix_lo = ox_lo * sw + kx - pl;
                if sw == 1 {
                    row[ox_lo..ox_hi].copy_from_slice(&src[ix_lo..ix_lo + (ox_hi - ox_lo)]);
                } else {
                    for (o, v) in row[ox_lo..ox_hi].iter_mut().zip(src[ix_lo..].iter().step_by(sw))
                    {
                        *o = *v;
                    }
                }
            }
        });
        cols
    }
}
