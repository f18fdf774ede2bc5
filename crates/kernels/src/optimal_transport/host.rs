//! The host kernel: the same alternating scalings in the exp domain, in f64 (~15× faster than
//! 200 tensor log-sum-exps at the coarse and fine sizes).

use burn::prelude::*;

/// The host (f64, exp-domain) version of [`super::log_optimal_transport`]: the same alternating
/// row/column scaling with `a = e^u`, `b = e^v` on `K = exp(C − max C)`, and the output formed
/// from C as `C + u + v − norm` (so −1e6-masked entries stay ≈ −1e6 as in the log-domain
/// code). Returns `None` if a scaling under/overflows (scores spanning more than ~700), in
/// which case the caller uses the log-domain tensor version. No gradient.
///
/// # Shapes
/// - `scores`: `[B, m, n]`, `alpha`: `[1]`
/// - output: `[B, m + 1, n + 1]`
pub fn log_optimal_transport_host(
    scores: Tensor<3>,
    alpha: Tensor<1>,
    iters: usize,
) -> Option<Tensor<3>> {
    use rayon::prelude::*;
    let [b, m, n] = scores.dims();
    let device = scores.device();
    let alpha = f64::from(alpha.into_data().convert::<f32>().try_to_vec::<f32>().ok()?[0]);
    let s = scores.into_data().convert::<f32>().try_to_vec::<f32>().ok()?;
    let (m1, n1) = (m + 1, n + 1);
    let total = (m + n) as f64;
    let (mu_real, mu_bin) = (1.0 / total, n as f64 / total);
    let (nu_real, nu_bin) = (1.0 / total, m as f64 / total);
    let mut out = vec![0f32; b * m1 * n1];
    let ok = out.par_chunks_mut(m1 * n1).enumerate().map(|(item, out)| {
        let src = &s[item * m * n..(item + 1) * m * n];
        let c = |i: usize, j: usize| if i < m && j < n { f64::from(src[i * n + j]) } else { alpha };
        let shift = src.iter().map(|&v| f64::from(v)).fold(alpha, f64::max);
        let k: Vec<f64> = (0..m1 * n1).map(|r| (c(r / n1, r % n1) - shift).exp()).collect();
        let mut a = vec![1.0f64; m1];
        let mut bb = vec![1.0f64; n1];
        for _ in 0..iters {
            for i in 0..m1 {
                let row = &k[i * n1..(i + 1) * n1];
                let kb: f64 = row.iter().zip(&bb).map(|(x, y)| x * y).sum();
                a[i] = if i < m { mu_real } else { mu_bin } / kb;
            }
            let mut kta = vec![0f64; n1];
            for i in 0..m1 {
                let row = &k[i * n1..(i + 1) * n1];
                for (acc, x) in kta.iter_mut().zip(row) {
                    *acc += x * a[i];
                }
            }
            for j in 0..n1 {
                bb[j] = if j < n { nu_real } else { nu_bin } / kta[j];
            }
        }
        if !a.iter().chain(&bb).all(|v| v.is_finite() && *v > 0.0) {
            return false;
        }
        let (la, lb): (Vec<f64>, Vec<f64>) =
            (a.iter().map(|v| v.ln()).collect(), bb.iter().map(|v| v.ln()).collect());
        let log_total = total.ln();
        for i in 0..m1 {
            for j in 0..n1 {
                out[i * n1 + j] = (c(i, j) - shift + la[i] + lb[j] + log_total) as f32;
            }
        }
        true
    });
    if !ok.all(|x| x) {
        return None;
    }
    Some(Tensor::from_data(TensorData::new(out, [b, m1, n1]), &device))
}
