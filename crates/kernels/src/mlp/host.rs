//! The host kernel: token chunks through two GEMMs with a vectorised GELU between them.

use burn::nn::Linear;
use burn::prelude::*;
use multiversion::multiversion;
use rayon::prelude::*;

use crate::gemm::gemm;
use crate::math::exp_non_positive;

/// Tokens per work item: the `[rows, hidden]` activation (512 KiB at hidden 1024) stays in
/// L2 between the two GEMMs instead of streaming an 80 MB tensor through memory twice.
const CHUNK_ROWS: usize = 128;

/// `fc2(GELU(fc1(x)))` fused on the host for inference on a CPU device: chunked over tokens,
/// AVX-512/FMA GEMMs ([`crate::gemm`]) and a vectorisable exact-form GELU.
///
/// Burn's GELU on flex is a scalar `erff` per element, which dominated the fine stage's
/// masked blocks.
///
/// # Shapes
/// - `x`: `[B, L, D]`
/// - output: `[B, L, D]`
pub(crate) fn mlp_gelu_host(x: Tensor<3>, fc1: &Linear, fc2: &Linear) -> Tensor<3> {
    let [b, l, d] = x.dims();
    let device = x.device();
    let host = |t: Tensor<2>| t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
    let host1 = |t: Tensor<1>| t.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32");
    let [d_in, hidden] = fc1.weight.dims();
    assert_eq!(d_in, d, "mlp_gelu_host: fc1 expects width {d_in}, input has {d}");
    assert_eq!(fc2.weight.dims(), [hidden, d], "mlp_gelu_host: fc2 must map {hidden} → {d}");
    // Burn's Linear weight is [in, out] row-major: the right factor of x · W
    let w1 = host(fc1.weight.val());
    let w2 = host(fc2.weight.val());
    let b1 = fc1.bias.as_ref().map_or_else(|| vec![0.0; hidden], |b| host1(b.val()));
    let b2 = fc2.bias.as_ref().map_or_else(|| vec![0.0; d], |b| host1(b.val()));
    let xs = host(x.reshape([b * l, d]));
    let mut out = vec![0f32; b * l * d];
    out.par_chunks_mut(CHUNK_ROWS * d).zip(xs.par_chunks(CHUNK_ROWS * d)).for_each(|(y, x)| {
        let rows = x.len() / d;
        let mut h = vec![0f32; rows * hidden];
        gemm([rows, d, hidden], x, (d, 1), &w1, (hidden, 1), 0.0, &mut h);
        for row in h.chunks_exact_mut(hidden) {
            gelu_bias_in_place(row, &b1);
        }
        gemm([rows, hidden, d], &h, (hidden, 1), &w2, (d, 1), 0.0, y);
        for row in y.chunks_exact_mut(d) {
            for (o, bias) in row.iter_mut().zip(&b2) {
                *o += bias;
            }
        }
    });
    Tensor::<2>::from_data(TensorData::new(out, [b * l, d]), &device).reshape([b, l, d])
}

/// `v ← GELU(v + bias)` over one token's hidden vector (a plain slice loop, so it vectorises),
/// compiled for AVX-512 and AVX2 besides the baseline, picked at run time.
#[multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512dq+avx512vl+avx2+fma",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn gelu_bias_in_place(v: &mut [f32], bias: &[f32]) {
    for (v, b) in v.iter_mut().zip(bias) {
        *v = gelu(*v + b);
    }
}

/// Exact-form GELU `x/2 · (1 + erf(x/√2))` with erf from Abramowitz–Stegun 7.1.26
/// (|error| ≤ 1.5e-7) and a branch-free exp, so the loop vectorises.
#[inline(always)]
pub(crate) fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline(always)]
pub(crate) fn erf(x: f32) -> f32 {
    const P: f32 = 0.327_591_1;
    const A: [f32; 5] = [0.254_829_6, -0.284_496_74, 1.421_413_8, -1.453_152_1, 1.061_405_4];
    let z = x.abs();
    let t = 1.0 / (1.0 + P * z);
    let poly = t * (A[0] + t * (A[1] + t * (A[2] + t * (A[3] + t * A[4]))));
    let e = 1.0 - poly * exp_non_positive(-z * z);
    e.copysign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Abramowitz–Stegun 7.1.26 is within 1.5e-7 in exact arithmetic; evaluating the
    /// polynomial and the exp in f32 adds a few ulps of 1.
    const ERF_TOLERANCE: f64 = 6e-7;
    /// A degree-6 Taylor polynomial on |r| ≤ ln2/2 plus f32 rounding.
    const EXP_RELATIVE_TOLERANCE: f64 = 1e-6;

    #[test]
    fn erf_and_exp_match_f64_references() {
        let mut worst_erf = 0f64;
        let mut worst_exp = 0f64;
        for i in -40000i32..=40000 {
            let x = i as f32 * 2.5e-4; // [-10, 10]
            worst_erf = worst_erf.max((f64::from(erf(x)) - reference_erf(f64::from(x))).abs());
            let y = -(i.abs() as f32) * 2e-3; // [-80, 0]
            let rel = (f64::from(exp_non_positive(y)) / f64::from(y).exp() - 1.0).abs();
            worst_exp = worst_exp.max(rel);
        }
        assert!(worst_erf < ERF_TOLERANCE, "erf error {worst_erf:e}");
        assert!(exp_non_positive(f32::NAN).is_nan(), "NaN must not be clamped away");
        assert_eq!(exp_non_positive(f32::NEG_INFINITY), exp_non_positive(-87.0));
        assert!(worst_exp < EXP_RELATIVE_TOLERANCE, "exp relative error {worst_exp:e}");
    }

    /// erf in f64 by its Taylor series (|x| < 3) or 1 − erfc continued fraction, only for tests.
    fn reference_erf(x: f64) -> f64 {
        let z = x.abs();
        let v = if z < 3.0 {
            let (mut term, mut sum, mut k) = (z, z, 0.0);
            while term.abs() > 1e-17 * sum.abs() {
                k += 1.0;
                term *= -z * z / k;
                sum += term / (2.0 * k + 1.0);
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            let mut f = 0.0;
            for k in (1..60).rev() {
                f = f64::from(k) / 2.0 / (z + f);
            }
            1.0 - (-z * z).exp() / std::f64::consts::PI.sqrt() / (z + f)
        };
        v.copysign(x)
    }
}
