//! Scalar building blocks of the host loops: branch-free exps that vectorise (f32 and f64),
//! and a lane-split reduction.

/// Whether flex's `relu` keeps `v` (and its `relu_backward` passes the gradient there):
/// positive or NaN.
#[inline(always)]
pub(crate) fn relu_passes(v: f32) -> bool {
    v.is_nan() || v > 0.0
}

/// `e^x` for x ≤ 0 (clamped below at −87, where it is below f32's normal range): 2^n · p(r)
/// with a degree-6 polynomial on |r| ≤ ln2/2 (relative error ~2e-7). NaN stays NaN.
#[inline(always)]
pub(crate) fn exp_non_positive(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // a select, not `f32::max`, which would turn NaN into the clamp value
    let x = if x < -87.0 { -87.0 } else { x };
    // round to nearest by the 1.5·2^23 trick: `f32::round` is a libm call without SSE4.1
    const ROUND: f32 = 12_582_912.0;
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // n as an integer from `shifted`'s bits (its binade has ulp 1, so the bits count n up
    // from ROUND's): `n as i32` saturates, which compiles to a scalar compare per lane
    let n_int = (shifted.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let scale = f32::from_bits((n_int.wrapping_add(127) as u32) << 23);
    p * scale
}

/// `e^x` in f64 for the log-domain Sinkhorn (arguments ≲ 0: log-plan entries), branch-free
/// so that it vectorises: 2^n · p(r) with the degree-12 Taylor polynomial on |r| ≤ ln2/2
/// (truncation ~2e-16 relative). Below −708 (under f64's normal range) it is 0, so −1e6-masked
/// entries carry no mass; above 709 it is inf. NaN stays NaN.
#[inline(always)]
pub(crate) fn exp_f64(x: f64) -> f64 {
    // fdlibm's split of ln 2: n·LN2_HI is exact for |n| < 2^11
    const LN2_HI: f64 = f64::from_bits(0x3FE6_2E42_FEE0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3DEA_39EF_3579_3C76);
    // round to nearest by the 1.5·2^52 trick (no libm call, vectorises)
    const ROUND: f64 = 6_755_399_441_055_744.0;
    // `clamp` keeps NaN (`max` / `min` would turn it into a bound)
    let xc = x.clamp(-708.0, 709.0);
    let shifted = xc * std::f64::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    // 1/k! for k = 12 down to 0, for Horner's scheme
    const COEFFS: [f64; 13] = [
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ];
    let p = COEFFS[1..].iter().fold(COEFFS[0], |p, &c| p * r + c);
    // n from `shifted`'s bits, as in `exp_non_positive` (no saturating cast)
    let n_int = (shifted.to_bits() as i64).wrapping_sub(ROUND.to_bits() as i64);
    let scale = f64::from_bits((n_int.wrapping_add(1023) as u64) << 52);
    if x < -708.0 {
        0.0
    } else if x > 709.0 {
        f64::INFINITY
    } else {
        p * scale
    }
}

/// A reduction `fold(init, f(acc, a_i, b_i))` in 16 independent lanes (so it vectorises),
/// the lanes and the tail then combined with `merge`.
#[inline(always)]
pub(crate) fn lanes(
    a: &[f32],
    b: &[f32],
    init: f32,
    f: impl Fn(f32, f32, f32) -> f32,
    merge: impl Fn(f32, f32) -> f32,
) -> f32 {
    const LANES: usize = 16;
    let mut acc = [init; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail = ca.remainder().iter().zip(cb.remainder()).fold(init, |t, (&x, &y)| f(t, x, y));
    for (x, y) in ca.zip(cb) {
        let (x, y): (&[f32; LANES], &[f32; LANES]) =
            (x.try_into().expect("exact chunk"), y.try_into().expect("exact chunk"));
        for i in 0..LANES {
            acc[i] = f(acc[i], x[i], y[i]);
        }
    }
    acc.into_iter().fold(tail, merge)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against std's correctly rounded-ish `exp`: the polynomial's truncation and the
    /// reduction's rounding stay within a few ulps.
    const EXP_F64_REL_TOL: f64 = 1e-15;

    #[test]
    fn exp_f64_matches_std_over_its_range() {
        for i in 0..=200_000 {
            let x = -708.0 + 709.0 * 2.0 * f64::from(i) / 200_000.0 - 0.5 * f64::from(i % 7);
            let x = x.clamp(-708.0, 709.0);
            let (ours, std) = (exp_f64(x), x.exp());
            assert!(((ours - std) / std).abs() < EXP_F64_REL_TOL, "x = {x}: {ours} vs {std}");
        }
        assert_eq!(exp_f64(-1e6), 0.0);
        assert_eq!(exp_f64(-708.5), 0.0);
        assert_eq!(exp_f64(0.0), 1.0);
        assert_eq!(exp_f64(1e6), f64::INFINITY);
        assert!(exp_f64(f64::NAN).is_nan());
    }

    /// The exponents read from the rounded value's bits are the saturating casts' on the
    /// whole clamped range, so both exps are bit for bit what they were with `as i32` / `as
    /// i64` (which kept them from vectorising).
    #[test]
    fn exponents_from_bits_equal_the_casts() {
        const ROUND_F32: f32 = 12_582_912.0;
        const ROUND_F64: f64 = 6_755_399_441_055_744.0;
        for i in 0..=400_000 {
            let x = -87.0 * i as f32 / 400_000.0;
            let shifted = x * std::f32::consts::LOG2_E + ROUND_F32;
            let from_bits = (shifted.to_bits() as i32).wrapping_sub(ROUND_F32.to_bits() as i32);
            assert_eq!(from_bits, (shifted - ROUND_F32) as i32, "f32 at x = {x}");
            let x = -708.0 + 1417.0 * f64::from(i) / 400_000.0;
            let shifted = x * std::f64::consts::LOG2_E + ROUND_F64;
            let from_bits = (shifted.to_bits() as i64).wrapping_sub(ROUND_F64.to_bits() as i64);
            assert_eq!(from_bits, (shifted - ROUND_F64) as i64, "f64 at x = {x}");
        }
        assert!(exp_non_positive(f32::NAN).is_nan());
        assert_eq!(exp_non_positive(0.0), 1.0);
        assert!(exp_non_positive(-1e6) < 1e-37);
    }
}
