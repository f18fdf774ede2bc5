//! The attention blocks' feed-forward network.
//!
//! - [`reference`]: Burn's linear layers and GELU;
//! - [`host`]: one fused, token-chunked host pass for inference on a CPU device (Burn's GELU on
//!   flex is a scalar `erff` per element: 40 % of the fine stage's masked blocks);
//! - `train` + `backward` (flex autodiff): the same chunks with both dropouts fused in, and a
//!   backward pass that recomputes each chunk's hidden activation instead of keeping it.

#[cfg(feature = "flex")]
mod backward;
pub mod host;
pub mod reference;
#[cfg(feature = "flex")]
mod train;

use burn::nn::{Dropout, Linear};
use burn::prelude::*;

use crate::target::Target;

/// `Drop(fc2(Drop(GELU(fc1(x)))))`, exact GELU.
///
/// # Shapes
/// - `x`: `[B, L, D]`
/// - output: `[B, L, D]`
pub fn mlp_gelu(x: Tensor<3>, fc1: &Linear, fc2: &Linear, dropout: &Dropout) -> Tensor<3> {
    match Target::of(&x.device()) {
        // inference: dropout is the identity
        #[cfg(feature = "host")]
        Target::HostInference => host::mlp_gelu_host(x, fc1, fc2),
        #[cfg(feature = "flex")]
        Target::FlexAutodiff => train::mlp_gelu_train(&x, fc1, fc2, dropout, None)
            .unwrap_or_else(|| reference::mlp_gelu(x, fc1, fc2, dropout)),
        _ => reference::mlp_gelu(x, fc1, fc2, dropout),
    }
}

/// [`mlp_gelu`] where only the tokens with `valid` true are wanted. The flex training kernel
/// computes those alone: the others' outputs are 0 and pass no gradient back (their upstream
/// gradient is taken as 0). Every other target computes all tokens, so inference keeps the
/// values the reference gives the masked ones (the parity fixtures record them).
///
/// For the fine stage's masked blocks, where 9 % of the pixel tokens and 71 % of the point
/// tokens of a KITTI step are padding: no valid token reads a masked one (masked queries and
/// keys are zeroed, masked scores filled), so skipping them changes no valid output and no
/// parameter gradient.
///
/// # Shapes
/// - `x`: `[B, L, D]`, `valid`: `[B, L]`
/// - output: `[B, L, D]`
pub fn mlp_gelu_valid(
    x: Tensor<3>,
    valid: &Tensor<2, Bool>,
    fc1: &Linear,
    fc2: &Linear,
    dropout: &Dropout,
) -> Tensor<3> {
    #[cfg(feature = "flex")]
    if matches!(Target::of(&x.device()), Target::FlexAutodiff)
        && let Some(out) = train::mlp_gelu_train(&x, fc1, fc2, dropout, Some(valid))
    {
        return out;
    }
    #[cfg(not(feature = "flex"))]
    let _ = valid; // every row is computed without the training kernel
    mlp_gelu(x, fc1, fc2, dropout)
}

#[cfg(test)]
mod tests {
    use burn::nn::{DropoutConfig, LinearConfig};
    use burn::tensor::{Distribution, Tolerance};

    use super::*;

    /// The training kernel against the composition: the A–S erf (1.5e-7) against `erff`, and
    /// f32 GEMM sums over the hidden width in another order.
    #[cfg(feature = "flex")]
    const TRAIN_TOLERANCE: f32 = 1e-4;

    #[cfg(feature = "flex")]
    fn rel(a: Tensor<3>, b: Tensor<3>) -> f32 {
        crate::testing::rel_diff(a, b)
    }

    #[cfg(feature = "flex")]
    fn layers(device: &Device, [d, hidden]: [usize; 2]) -> (Linear, Linear) {
        (LinearConfig::new(d, hidden).init(device), LinearConfig::new(hidden, d).init(device))
    }

    /// The linears' `(weight, bias)`, as the masked kernel takes them.
    #[cfg(feature = "flex")]
    fn params(fc1: &Linear, fc2: &Linear) -> [(Tensor<2>, Tensor<1>); 2] {
        let pair = |f: &Linear| (f.weight.val(), f.bias.as_ref().expect("bias").val());
        [pair(fc1), pair(fc2)]
    }

    /// The gradients of x and of every parameter agree between two outputs of the same layers.
    #[cfg(feature = "flex")]
    fn grads_agree(ours: Tensor<3>, reference: Tensor<3>, x: &Tensor<3>, fc: [&Linear; 2]) {
        let w = Tensor::<3>::random(ours.dims(), Distribution::Default, &ours.device());
        let g_ours = (ours * w.clone()).sum().backward();
        let g_ref = (reference * w).sum().backward();
        let d = crate::testing::rel_diff(x.grad(&g_ours).unwrap(), x.grad(&g_ref).unwrap());
        assert!(d < TRAIN_TOLERANCE, "dx {d}");
        for (i, f) in fc.iter().enumerate() {
            let (w, b) = (f.weight.val(), f.bias.as_ref().unwrap().val());
            let dw = crate::testing::rel_diff(w.grad(&g_ours).unwrap(), w.grad(&g_ref).unwrap());
            let db = crate::testing::rel_diff(b.grad(&g_ours).unwrap(), b.grad(&g_ref).unwrap());
            assert!(dw < TRAIN_TOLERANCE && db < TRAIN_TOLERANCE, "fc{}: dW {dw}, db {db}", i + 1);
        }
    }

    #[cfg(feature = "flex")]
    #[test]
    fn training_kernel_equals_the_reference_without_dropout() {
        let device = Device::flex().autodiff();
        // 3 · 133 tokens: three full chunks and a partial one, over more than one group
        let [b, l, d, hidden] = [3, 133, 8, 20];
        let (fc1, fc2) = layers(&device, [d, hidden]);
        let off = DropoutConfig::new(0.0).init();
        let x =
            Tensor::<3>::random([b, l, d], Distribution::Normal(0.0, 2.0), &device).require_grad();
        let ours = train::mlp_gelu_train(&x, &fc1, &fc2, &off, None).expect("flex autodiff");
        let reference = reference::mlp_gelu(x.clone(), &fc1, &fc2, &off);
        assert_eq!(ours.dims(), [b, l, d]);
        assert!(rel(ours.clone(), reference.clone()) < TRAIN_TOLERANCE);
        assert_eq!(rel(mlp_gelu(x.clone(), &fc1, &fc2, &off), ours.clone()), 0.0, "dispatched");
        grads_agree(ours, reference, &x, [&fc1, &fc2]);
    }

    #[cfg(feature = "flex")]
    #[test]
    fn training_kernel_equals_the_reference_with_its_dropout_masks() {
        use crate::dropout::DropMask;
        let device = Device::flex().autodiff();
        let [b, l, d, hidden] = [2, 70, 6, 11];
        let (fc1, fc2) = layers(&device, [d, hidden]);
        let x =
            Tensor::<3>::random([b, l, d], Distribution::Normal(0.0, 2.0), &device).require_grad();
        let masks = [DropMask::new(0.3, 21), DropMask::new(0.3, 21).next()];
        let ours = train::mlp_gelu_train_masked(&x, params(&fc1, &fc2), masks, all(b * l));
        // the composition with the same multipliers, token by token
        let keep = |mask: DropMask, width: usize| {
            let mut v = vec![0f32; b * l * width];
            for (row, out) in v.chunks_exact_mut(width).enumerate() {
                mask.row(row as u64, out);
            }
            Tensor::<3>::from_data(TensorData::new(v, [b, l, width]), &device)
        };
        let h = burn::tensor::activation::gelu(fc1.forward(x.clone())) * keep(masks[0], hidden);
        let reference = fc2.forward(h) * keep(masks[1], d);
        assert!(rel(ours.clone(), reference.clone()) < TRAIN_TOLERANCE);
        grads_agree(ours, reference, &x, [&fc1, &fc2]);
    }

    #[cfg(feature = "flex")]
    fn all(tokens: usize) -> train::Rows {
        train::Rows::All(tokens)
    }

    /// Token `i` of `[b, l]` is valid unless `i % 3 == 1` or it is in the last row's tail.
    #[cfg(feature = "flex")]
    fn some_valid([b, l]: [usize; 2], device: &Device) -> Tensor<2, Bool> {
        let flags: Vec<i64> =
            (0..b * l).map(|i| i64::from(i % 3 != 1 && i < b * l - l / 2)).collect();
        Tensor::<2, Int>::from_data(TensorData::new(flags, [b, l]), device).equal_elem(1)
    }

    #[cfg(feature = "flex")]
    #[test]
    fn valid_rows_equal_the_reference_and_the_others_are_zero_without_gradient() {
        let device = Device::flex().autodiff();
        // 2 · 150 tokens: the 187 valid ones span two chunks
        let [b, l, d, hidden] = [2, 150, 8, 20];
        let (fc1, fc2) = layers(&device, [d, hidden]);
        let off = DropoutConfig::new(0.0).init();
        let x =
            Tensor::<3>::random([b, l, d], Distribution::Normal(0.0, 2.0), &device).require_grad();
        let valid = some_valid([b, l], &device);
        let keep = valid.clone().float().unsqueeze_dim::<3>(2);
        let ours = mlp_gelu_valid(x.clone(), &valid, &fc1, &fc2, &off);
        let reference = reference::mlp_gelu(x.clone(), &fc1, &fc2, &off);
        assert_eq!(ours.dims(), [b, l, d]);
        let masked_abs = (ours.clone() * (keep.clone().neg() + 1.0)).abs().sum();
        assert_eq!(masked_abs.into_scalar::<f32>(), 0.0, "skipped rows are 0");
        assert!(
            rel(ours.clone() * keep.clone(), reference.clone() * keep.clone()) < TRAIN_TOLERANCE
        );
        // the gradients of a loss that reads the valid rows only
        grads_agree(ours * keep.clone(), reference * keep, &x, [&fc1, &fc2]);
    }

    #[cfg(feature = "flex")]
    #[test]
    fn a_token_gets_the_same_dropout_whether_or_not_others_are_skipped() {
        use crate::dropout::DropMask;
        let device = Device::flex().autodiff();
        let [b, l, d, hidden] = [3, 70, 6, 11];
        let (fc1, fc2) = layers(&device, [d, hidden]);
        let x = Tensor::<3>::random([b, l, d], Distribution::Default, &device).require_grad();
        let masks = [DropMask::new(0.3, 9), DropMask::new(0.3, 9).next()];
        let valid = some_valid([b, l], &device);
        let flags = valid.clone().int().into_data().convert::<i64>().try_to_vec::<i64>().unwrap();
        let listed = (0..(b * l) as u32).filter(|&i| flags[i as usize] != 0).collect();
        let some = train::mlp_gelu_train_masked(
            &x,
            params(&fc1, &fc2),
            masks,
            train::Rows::Listed(listed),
        );
        let every = train::mlp_gelu_train_masked(&x, params(&fc1, &fc2), masks, all(b * l));
        let keep = valid.float().unsqueeze_dim::<3>(2);
        assert!(rel(some * keep.clone(), every * keep) < TRAIN_TOLERANCE);
    }

    #[cfg(feature = "flex")]
    #[test]
    fn training_kernel_is_deterministic_whatever_the_scheduling() {
        use crate::dropout::DropMask;
        let device = Device::flex().autodiff();
        // 2400 tokens: 19 chunks, two to a group, so groups sum more than one chunk each
        let [b, l, d, hidden] = [4, 600, 8, 24];
        let (fc1, fc2) = layers(&device, [d, hidden]);
        let x = Tensor::<3>::random([b, l, d], Distribution::Default, &device).require_grad();
        let masks = [DropMask::new(0.2, 5), DropMask::new(0.2, 5).next()];
        let run = || {
            let y = train::mlp_gelu_train_masked(&x, params(&fc1, &fc2), masks, all(b * l));
            let g = y.clone().sum().backward();
            (y, fc1.weight.val().grad(&g).unwrap())
        };
        let (y1, g1) = run();
        let (y2, g2) = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap().install(run);
        assert_eq!(rel(y1, y2), 0.0);
        assert_eq!(crate::testing::rel_diff(g1, g2), 0.0, "fc1's weight gradient, 3 threads");
    }

    #[test]
    fn the_dispatcher_equals_the_reference() {
        let device = Device::flex();
        let [b, l, d, hidden] = [3, 133, 8, 20]; // l * b spans a partial chunk of the host kernel
        let fc1 = LinearConfig::new(d, hidden).init(&device);
        let fc2 = LinearConfig::new(hidden, d).init(&device);
        let off = DropoutConfig::new(0.0).init();
        let x = Tensor::<3>::random([b, l, d], Distribution::Normal(0.0, 2.0), &device);
        let reference = reference::mlp_gelu(x.clone(), &fc1, &fc2, &off).into_data();
        let ours = mlp_gelu(x.clone(), &fc1, &fc2, &off);
        assert_eq!(ours.dims(), [b, l, d]);
        ours.into_data().assert_approx_eq::<f32>(&reference, Tolerance::absolute(1e-5));
        // inference computes the masked tokens too
        let valid = Tensor::<2, Int>::zeros([b, l], &device).equal_elem(1);
        mlp_gelu_valid(x.clone(), &valid, &fc1, &fc2, &off)
            .into_data()
            .assert_approx_eq::<f32>(&reference, Tolerance::absolute(1e-5));
        #[cfg(feature = "host")]
        host::mlp_gelu_host(x, &fc1, &fc2)
            .into_data()
            .assert_approx_eq::<f32>(&reference, Tolerance::absolute(1e-5));
    }
}
