//! The kernel: an ungrouped, undilated 2-D convolution as tiles of im2col rows and one GEMM
//! per tile, forward, input gradient and weight gradient, one sample at a time.
//!
//! Every GEMM is laid out the way `gemm`'s AVX-512 microkernels run fastest here (both operands
//! contiguous along `k`; a transposed operand along a long `k` runs at a seventh of the speed):
//! - the input goes to channels-last (`[H·W, Cin]`) once, so a window's row of the im2col
//!   matrix is `kh·kw` copies of `Cin` contiguous values, in `(ky, kx, ci)` order;
//! - the weight is permuted to the same order, `w_rows: [Cout, kh·kw·Cin]`;
//! - forward: `y[:, tile] = w_rows · colsᵀ`; weight gradient: `Σ g[:, tile] · cols`; input
//!   gradient: `dcols = g[:, tile]ᵀ · w_rows`, summed back into the windows' pixels (col2im as
//!   a gather per input row, so rows run in parallel without races).
//!
//! A tile is whole output rows, about [`TILE_PIXELS`] pixels, so the im2col buffer stays a few
//! MiB instead of `H·W·9·Cin` floats (189 MB for 64 channels at 160 × 512).

use burn::prelude::*;
use rayon::prelude::*;

use crate::flex::{flex, flex_from_vec, host_f32, inner};

/// Output pixels per tile: a 4096 × 576 im2col tile is 9 MiB, and a GEMM of 4096 columns
/// already runs at the speed of one of 81920 (205 against 209 GFLOP/s measured for the
/// forward's shape). Not tuned further.
const TILE_PIXELS: usize = 4096;

/// The shapes of one convolution.
#[derive(Debug, Clone, Copy)]
pub(super) struct Geometry {
    pub(super) cin: usize,
    pub(super) cout: usize,
    pub(super) input: [usize; 2],
    pub(super) kernel: [usize; 2],
    pub(super) stride: [usize; 2],
    /// Padding before the first row and column (the end padding only shows in `output`).
    pub(super) pad: [usize; 2],
    pub(super) output: [usize; 2],
}

impl Geometry {
    fn taps(&self) -> usize {
        self.kernel[0] * self.kernel[1]
    }

    /// Columns of the im2col matrix: `kh · kw · Cin`.
    fn k(&self) -> usize {
        self.taps() * self.cin
    }

    /// The output rows of each tile.
    fn tiles(&self) -> impl Iterator<Item = std::ops::Range<usize>> {
        let [ho, wo] = self.output;
        let rows = (TILE_PIXELS / wo.max(1)).max(1);
        (0..ho).step_by(rows).map(move |r| r..(r + rows).min(ho))
    }

    /// The input row and column of output `(oy, ox)`'s tap `(ky, kx)`, if inside the image.
    fn source(&self, [oy, ox]: [usize; 2], [ky, kx]: [usize; 2]) -> Option<[usize; 2]> {
        let iy = (oy * self.stride[0] + ky).checked_sub(self.pad[0])?;
        let ix = (ox * self.stride[1] + kx).checked_sub(self.pad[1])?;
        (iy < self.input[0] && ix < self.input[1]).then_some([iy, ix])
    }

    /// The im2col rows of the output rows `rows`, from a channels-last input `[H·W, Cin]`:
    /// `[rows · Wo, kh·kw·Cin]`, zeros for taps in the padding.
    fn cols(&self, x_last: &[f32], rows: std::ops::Range<usize>) -> Vec<f32> {
        let ([_, w], [kh, kw], [_, wo], cin, k) =
            (self.input, self.kernel, self.output, self.cin, self.k());
        let mut cols = vec![0f32; rows.len() * wo * k];
        cols.par_chunks_mut(wo * k).zip(rows).for_each(|(dst, oy)| {
            for (ox, row) in dst.chunks_exact_mut(k).enumerate() {
                for ky in 0..kh {
                    for kx in 0..kw {
                        if let Some([iy, ix]) = self.source([oy, ox], [ky, kx]) {
                            let src = (iy * w + ix) * cin;
                            let at = (ky * kw + kx) * cin;
                            row[at..at + cin].copy_from_slice(&x_last[src..src + cin]);
                        }
                    }
                }
            }
        });
        cols
    }

    /// Adds the window rows `dcols: [rows · Wo, K]` of the output rows `rows` into the
    /// channels-last input gradient `dx_last: [H·W, Cin]` (a gather per input row).
    fn col2im_add(&self, dcols: &[f32], rows: std::ops::Range<usize>, dx_last: &mut [f32]) {
        let ([h, w], [kh, kw], [sh, sw], [pt, pl], [_, wo], cin, k) =
            (self.input, self.kernel, self.stride, self.pad, self.output, self.cin, self.k());
        // the input rows this tile's windows touch
        let lo = (rows.start * sh).saturating_sub(pt);
        let hi = ((rows.end - 1) * sh + kh).saturating_sub(pt).min(h);
        if lo >= hi {
            return;
        }
        dx_last[lo * w * cin..hi * w * cin].par_chunks_mut(w * cin).enumerate().for_each(
            |(r, dst)| {
                let iy = lo + r;
                for ky in 0..kh {
                    let ny = iy + pt;
                    if ny < ky || (ny - ky) % sh != 0 {
                        continue;
                    }
                    let oy = (ny - ky) / sh;
                    if !rows.contains(&oy) {
                        continue;
                    }
                    for (ix, px) in dst.chunks_exact_mut(cin).enumerate() {
                        for kx in 0..kw {
                            let nx = ix + pl;
                            if nx < kx || (nx - kx) % sw != 0 {
                                continue;
                            }
                            let ox = (nx - kx) / sw;
                            if ox >= wo {
                                continue;
                            }
                            let at = ((oy - rows.start) * wo + ox) * k + (ky * kw + kx) * cin;
                            for (d, s) in px.iter_mut().zip(&dcols[at..at + cin]) {
                                *d += s;
                            }
                        }
                    }
                }
            },
        );
    }
}

/// `[C, P]` → `[P, C]` (channels-first plane to channels-last), in blocks of pixels so both
/// sides are read and written in cache lines.
fn channels_last(x: &[f32], c: usize, p: usize) -> Vec<f32> {
    const BLOCK: usize = 64;
    let mut out = vec![0f32; c * p];
    out.par_chunks_mut(BLOCK * c).enumerate().for_each(|(bi, dst)| {
        let p0 = bi * BLOCK;
        let n = dst.len() / c.max(1);
        for ci in 0..c {
            let src = &x[ci * p + p0..ci * p + p0 + n];
            for (j, v) in src.iter().enumerate() {
                dst[j * c + ci] = *v;
            }
        }
    });
    out
}

/// `[P, C]` → `[C, P]`, into `out`.
fn channels_first(x: &[f32], c: usize, p: usize, out: &mut [f32]) {
    const BLOCK: usize = 64;
    out.par_chunks_mut(p.max(1)).enumerate().for_each(|(ci, dst)| {
        for (b, chunk) in dst.chunks_mut(BLOCK).enumerate() {
            for (j, o) in chunk.iter_mut().enumerate() {
                *o = x[(b * BLOCK + j) * c + ci];
            }
        }
    });
}

fn matrix(values: Vec<f32>, rows: usize, cols: usize) -> Tensor<2> {
    inner(flex_from_vec(values, vec![rows, cols]))
}

/// Calls `f` on a matrix's values, without copying them when they are contiguous.
fn with_values<R>(t: Tensor<2>, f: impl FnOnce(&[f32]) -> R) -> R {
    f(host_f32(&crate::flex::contiguous(&flex(t))))
}

/// The weight `[Cout, Cin, kh, kw]` as `[Cout, kh·kw·Cin]` rows in the im2col order.
pub(super) fn weight_rows(weight: &[f32], g: &Geometry) -> Tensor<2> {
    let (taps, cin) = (g.taps(), g.cin);
    let mut rows = vec![0f32; g.cout * g.k()];
    for co in 0..g.cout {
        for ci in 0..cin {
            for t in 0..taps {
                rows[co * g.k() + t * cin + ci] = weight[(co * cin + ci) * taps + t];
            }
        }
    }
    matrix(rows, g.cout, g.k())
}

/// Forward: `x: [B, Cin, H, W]` (contiguous values) → `[B, Cout, Ho, Wo]` values, bias added.
pub(super) fn forward(
    x: &[f32],
    batch: usize,
    w_rows: &Tensor<2>,
    bias: &[f32],
    g: &Geometry,
) -> Vec<f32> {
    let ([h, w], [_, wo], cout) = (g.input, g.output, g.cout);
    let (p_in, p_out) = (h * w, g.output[0] * wo);
    let mut y = vec![0f32; batch * cout * p_out];
    for b in 0..batch {
        let x_last = channels_last(&x[b * g.cin * p_in..(b + 1) * g.cin * p_in], g.cin, p_in);
        let y_b = &mut y[b * cout * p_out..(b + 1) * cout * p_out];
        for rows in g.tiles() {
            let n = rows.len() * wo;
            let cols = matrix(g.cols(&x_last, rows.clone()), n, g.k());
            let at = rows.start * wo;
            with_values(w_rows.clone().matmul(cols.transpose()), |tile| {
                // tile: [Cout, n]
                y_b.par_chunks_mut(p_out).zip(tile.par_chunks(n)).zip(bias).for_each(
                    |((dst, src), &bias)| {
                        for (d, s) in dst[at..at + n].iter_mut().zip(src) {
                            *d = s + bias;
                        }
                    },
                );
            });
        }
    }
    y
}

/// The input gradient `[B, Cin, H, W]` and the weight gradient `[Cout, Cin, kh, kw]` of
/// [`forward`] for the output gradient `grad: [B·Cout, Ho·Wo]`.
pub(super) fn backward(
    x: &[f32],
    grad: Tensor<2>,
    batch: usize,
    w_rows: &Tensor<2>,
    g: &Geometry,
    want: [bool; 2],
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let [want_x, want_w] = want;
    let ([h, w], [_, wo], cin, cout) = (g.input, g.output, g.cin, g.cout);
    let p_in = h * w;
    let mut dx = want_x.then(|| vec![0f32; batch * cin * p_in]);
    let mut dw_rows: Option<Tensor<2>> = None;
    // the channels-last input and its im2col tiles are rebuilt here rather than kept from the
    // forward: kept, they would hold 9·Cin floats a pixel (189 MB for one 64-channel
    // convolution at 160 × 512) from the forward to the backward
    for b in 0..batch {
        let g_b = grad.clone().narrow(0, b * cout, cout); // [Cout, P_out]
        let x_last =
            want_w.then(|| channels_last(&x[b * cin * p_in..(b + 1) * cin * p_in], cin, p_in));
        let mut dx_last = want_x.then(|| vec![0f32; p_in * cin]);
        for rows in g.tiles() {
            let n = rows.len() * wo;
            let g_tile = g_b.clone().narrow(1, rows.start * wo, n); // [Cout, n]
            if let Some(x_last) = &x_last {
                let cols = matrix(g.cols(x_last, rows.clone()), n, g.k());
                let part = g_tile.clone().matmul(cols); // [Cout, K]
                dw_rows = Some(match dw_rows {
                    Some(acc) => acc + part,
                    None => part,
                });
            }
            if let Some(dx_last) = &mut dx_last {
                let dcols = g_tile.transpose().matmul(w_rows.clone()); // [n, K]
                with_values(dcols, |dcols| g.col2im_add(dcols, rows, dx_last));
            }
        }
        if let (Some(dx), Some(dx_last)) = (&mut dx, dx_last) {
            channels_first(&dx_last, cin, p_in, &mut dx[b * cin * p_in..(b + 1) * cin * p_in]);
        }
    }
    let dw = dw_rows.map(|rows| {
        let taps = g.taps();
        let rows = with_values(rows, <[f32]>::to_vec);
        let mut dw = vec![0f32; cout * cin * taps];
        for co in 0..cout {
            for ci in 0..cin {
                for t in 0..taps {
                    dw[(co * cin + ci) * taps + t] = rows[co * g.k() + t * cin + ci];
                }
            }
        }
        dw
    });
    (dx, dw)
}
