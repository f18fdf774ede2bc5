//! Scalar building blocks of the host loops: a branch-free exp that vectorises, and a
//! lane-split reduction.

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
    let n = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let scale = f32::from_bits((((n as i32) + 127) as u32) << 23);
    p * scale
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
