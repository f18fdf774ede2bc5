//! Dense f32 products on host slices for the chunked kernels, on the `gemm` crate (flex's own
//! matmul library), one thread a call: the callers split the work over token chunks.
//!
//! Its AVX-512 microkernels (chosen at run time; AVX2 elsewhere) ran the MLP's six chunk
//! products (128 × 64 × 1024 and their transposes) at 275–345 GFLOP/s on two Zen 5 cores
//! where `matrixmultiply` through nalgebra ran 145–170.

/// Row and column strides of an operand, in elements: `(n, 1)` reads an `m × n` row-major
/// matrix, `(1, m)` its transpose in place.
pub(crate) type Strides = (usize, usize);

/// The number of elements a `rows × cols` operand with `strides` spans (0 when empty).
fn extent(rows: usize, cols: usize, (rs, cs): Strides) -> usize {
    if rows == 0 || cols == 0 { 0 } else { (rows - 1) * rs + (cols - 1) * cs + 1 }
}

/// `C[m, n] = A[m, k] · B[k, n] + beta · C`, C row-major in `c[..m·n]`, A and B read with
/// their strides (so transposed operands need no copy). `beta = 0` ignores C's old content
/// (NaNs included).
///
/// # Panics
/// When a slice is shorter than its operand's extent.
pub(crate) fn gemm(
    [m, k, n]: [usize; 3],
    a: &[f32],
    sa: Strides,
    b: &[f32],
    sb: Strides,
    beta: f32,
    c: &mut [f32],
) {
    assert!(a.len() >= extent(m, k, sa), "gemm: A ({m} × {k}, {sa:?}) overruns {}", a.len());
    assert!(b.len() >= extent(k, n, sb), "gemm: B ({k} × {n}, {sb:?}) overruns {}", b.len());
    assert!(c.len() >= m * n, "gemm: C ({m} × {n}) overruns {}", c.len());
    let c = &mut c[..m * n];
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // an empty sum: only beta · C remains
        c.iter_mut().for_each(|v| *v = if beta == 0.0 { 0.0 } else { beta * *v });
        return;
    }
    let stride = |s: usize| isize::try_from(s).expect("gemm: stride beyond isize");
    let (n_i, [rsa, csa, rsb, csb]) = (stride(n), [sa.0, sa.1, sb.0, sb.1].map(stride));
    // SAFETY: `gemm::gemm` reads A at `i·rsa + p·csa` for i < m, p < k, B at `p·rsb + j·csb`
    // for p < k, j < n, and reads and writes C at `i·n + j`: every such offset is below the
    // extents asserted above, so all accesses stay inside the three slices. C is a unique
    // borrow, so it aliases neither operand, and the call runs on this thread only
    // (`Parallelism::None`), finishing before the borrows end. Its arguments run
    // (m, n, k, dst, dst_cs, dst_rs, read_dst, lhs, lhs_cs, lhs_rs, rhs, rhs_cs, rhs_rs,
    // alpha = the factor of C, beta = the factor of A·B, conjugations, parallelism).
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n_i,
            beta != 0.0,
            a.as_ptr(),
            csa,
            rsa,
            b.as_ptr(),
            csb,
            rsb,
            beta,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// f32 sums of ≤ 37 products of values in [-1, 1] against f64 sums.
    const TOLERANCE: f64 = 1e-5;

    fn values(len: usize, seed: usize) -> Vec<f32> {
        (0..len).map(|i| ((i * 7919 + seed * 104_729) % 2001) as f32 / 1000.0 - 1.0).collect()
    }

    /// Every layout the kernels use, against an f64 triple loop, with beta 0 (over NaNs) and 1.
    #[test]
    fn strided_products_equal_a_triple_loop() {
        let [m, k, n] = [13, 37, 22];
        for transpose_a in [false, true] {
            for transpose_b in [false, true] {
                let (a, b) = (values(m * k, 1), values(k * n, 2));
                let sa = if transpose_a { (1, m) } else { (k, 1) };
                let sb = if transpose_b { (1, k) } else { (n, 1) };
                for beta in [0.0, 1.0] {
                    let old = values(m * n, 3);
                    let mut c = if beta == 0.0 { vec![f32::NAN; m * n] } else { old.clone() };
                    c.extend([7.0; 5]); // past m·n: must stay
                    gemm([m, k, n], &a, sa, &b, sb, beta, &mut c);
                    for i in 0..m {
                        for j in 0..n {
                            let mut want = f64::from(beta) * f64::from(old[i * n + j]);
                            for p in 0..k {
                                let av = a[i * sa.0 + p * sa.1];
                                want += f64::from(av) * f64::from(b[p * sb.0 + j * sb.1]);
                            }
                            let got = f64::from(c[i * n + j]);
                            assert!((got - want).abs() < TOLERANCE, "{i},{j}: {got} vs {want}");
                        }
                    }
                    assert_eq!(c[m * n..], [7.0; 5]);
                }
            }
        }
    }

    #[test]
    fn an_empty_inner_dimension_leaves_beta_c() {
        let mut c = vec![2.0f32; 6];
        gemm([2, 0, 3], &[], (0, 1), &[], (3, 1), 1.0, &mut c);
        assert_eq!(c, vec![2.0; 6]);
        gemm([2, 0, 3], &[], (0, 1), &[], (3, 1), 0.0, &mut c);
        assert_eq!(c, vec![0.0; 6]);
    }

    #[test]
    #[should_panic(expected = "overruns")]
    fn a_short_operand_is_refused() {
        let mut c = vec![0f32; 4];
        gemm([2, 3, 2], &[1.0; 5], (3, 1), &[1.0; 6], (2, 1), 0.0, &mut c);
    }
}
