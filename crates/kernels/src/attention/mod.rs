//! Multi-head softmax attention on heads packed in the last dimension.
//!
//! - [`reference`]: the explicit composition (training: dropout on the probabilities) and
//!   Burn's fused op (inference elsewhere);
//! - [`host`]: the host kernel for inference on a CPU device. The fine stage's blocks have 8
//!   heads of width 8, where Burn's fused attention runs hundreds of tiny GEMMs per block;
//! - `train` + `backward` (flex autodiff): the same row passes with the dropout fused in, and
//!   a backward pass that recomputes the probabilities instead of keeping them.

#[cfg(feature = "flex")]
mod backward;
pub mod host;
pub mod reference;
#[cfg(feature = "flex")]
mod train;

use burn::nn::Dropout;
use burn::prelude::*;

use crate::target::Target;

/// `softmax(q_h k_hᵀ · scale) v_h` for each of `num_head` heads, with `dropout` on the
/// probabilities where it is active (training).
///
/// # Shapes
/// - `q`: `[B, L, H·hd]`, `k`, `v`: `[B, S, H·hd]`
/// - output: `[B, L, H·hd]`
pub fn attention(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    num_head: usize,
    scale: f64,
    dropout: &Dropout,
) -> Tensor<3> {
    let device = q.device();
    match Target::of(&device) {
        #[cfg(feature = "host")]
        Target::HostInference => host::attention_host(q, k, v, num_head, scale),
        #[cfg(feature = "flex")]
        Target::FlexAutodiff => {
            train::attention_train((&q, &k, &v), num_head, scale, dropout, None)
                .unwrap_or_else(|| reference::attention(q, k, v, num_head, scale, dropout))
        }
        _ if device.is_autodiff() => reference::attention(q, k, v, num_head, scale, dropout),
        // inference (dropout is the identity there)
        _ => reference::attention_fused(q, k, v, num_head, scale),
    }
}

/// The fine stage's `MaskAttention`: [`attention`] of `q ⊙ mask_q`, `k ⊙ mask_k` and
/// `v ⊙ mask_k` (true = valid): a masked key gets logit 0 and value 0, a masked query attends
/// uniformly.
///
/// The flex training kernel computes the valid query rows alone (the others come out 0 and
/// pass no gradient back: their upstream gradient is taken as 0) and reads the valid keys
/// alone (each masked one enters the softmax's sum as `exp(0 − max)`); in the fine stage no
/// valid token reads a masked one, so no valid output and no parameter gradient changes.
/// Every other target runs the composition, so inference keeps the masked rows' values (the
/// parity fixtures record them).
///
/// # Shapes
/// - `q`: `[B, L, H·hd]`, `mask_q`: `[B, L]`
/// - `k`, `v`: `[B, S, H·hd]`, `mask_k`: `[B, S]`
/// - output: `[B, L, H·hd]`
pub fn attention_masked(
    q: Tensor<3>,
    k: Tensor<3>,
    v: Tensor<3>,
    (mask_q, mask_k): (&Tensor<2, Bool>, &Tensor<2, Bool>),
    num_head: usize,
    scale: f64,
    dropout: &Dropout,
) -> Tensor<3> {
    #[cfg(feature = "flex")]
    if matches!(Target::of(&q.device()), Target::FlexAutodiff) {
        let masks = Some((mask_q, mask_k));
        if let Some(out) = train::attention_train((&q, &k, &v), num_head, scale, dropout, masks) {
            return out;
        }
    }
    let (q, k, v) = reference::mask_inputs((q, k, v), mask_q, mask_k);
    attention(q, k, v, num_head, scale, dropout)
}

#[cfg(test)]
mod tests {
    use burn::nn::DropoutConfig;
    use burn::tensor::Distribution;

    use super::*;

    /// f32 sums over ≤ 13 keys plus the polynomial exp (~2e-7 relative).
    const TOLERANCE: f32 = 1e-5;

    fn inputs(device: &Device) -> [Tensor<3>; 3] {
        let [b, l, s, d] = [3, 5, 13, 14];
        [
            Tensor::random([b, l, d], Distribution::Normal(0.0, 2.0), device),
            Tensor::random([b, s, d], Distribution::Normal(0.0, 2.0), device),
            Tensor::random([b, s, d], Distribution::Default, device),
        ]
    }

    fn max_abs(a: Tensor<3>, b: Tensor<3>) -> f32 {
        (a - b).abs().max().into_scalar::<f32>()
    }

    #[test]
    fn burn_fused_equals_the_reference() {
        let device = Device::flex();
        let [q, k, v] = inputs(&device);
        let off = DropoutConfig::new(0.0).init();
        let fused = reference::attention_fused(q.clone(), k.clone(), v.clone(), 2, 0.37);
        let explicit = reference::attention(q, k, v, 2, 0.37, &off);
        assert_eq!(fused.dims(), [3, 5, 14]);
        assert!(max_abs(fused, explicit) < TOLERANCE);
    }

    #[cfg(feature = "host")]
    #[test]
    fn host_kernel_equals_the_reference() {
        let device = Device::flex();
        let [q, k, v] = inputs(&device);
        let off = DropoutConfig::new(0.0).init();
        let ours = host::attention_host(q.clone(), k.clone(), v.clone(), 2, 0.37);
        let reference = reference::attention(q.clone(), k.clone(), v.clone(), 2, 0.37, &off);
        assert!(max_abs(ours, reference.clone()) < TOLERANCE);
        // and the dispatcher takes it on a CPU device without autodiff
        assert!(max_abs(attention(q, k, v, 2, 0.37, &off), reference) < TOLERANCE);
    }

    /// The training kernel's gradients against the composition's: f32 sums over ≤ 13 keys
    /// in another order, through the softmax's backward.
    #[cfg(feature = "flex")]
    const GRAD_TOLERANCE: f32 = 1e-4;

    #[cfg(feature = "flex")]
    fn tracked(device: &Device) -> [Tensor<3>; 3] {
        inputs(device).map(|t| t.require_grad())
    }

    /// The reference with the kernel's dropout multipliers applied to the probabilities.
    #[cfg(feature = "flex")]
    fn reference_with_mask(
        [q, k, v]: [Tensor<3>; 3],
        num_head: usize,
        scale: f64,
        mask: crate::dropout::DropMask,
    ) -> Tensor<3> {
        use reference::{merge_heads, split_heads};
        let [b, l, _] = q.dims();
        let s = k.dims()[1];
        let (q, k, v) =
            (split_heads(q, num_head), split_heads(k, num_head), split_heads(v, num_head));
        let mut keep = vec![0f32; b * num_head * l * s];
        for (row, out) in keep.chunks_exact_mut(s).enumerate() {
            mask.row(row as u64, out);
        }
        let keep = Tensor::<4>::from_data(TensorData::new(keep, [b, num_head, l, s]), &q.device());
        let p = burn::tensor::activation::softmax(q.matmul(k.swap_dims(2, 3)).mul_scalar(scale), 3);
        merge_heads((p * keep).matmul(v))
    }

    #[cfg(feature = "flex")]
    fn grads_agree(ours: Tensor<3>, reference: Tensor<3>, inputs: &[Tensor<3>; 3]) {
        let w = Tensor::<3>::random(ours.dims(), Distribution::Default, &ours.device());
        let g_ours = (ours * w.clone()).sum().backward();
        let g_ref = (reference * w).sum().backward();
        for (x, name) in inputs.iter().zip(["q", "k", "v"]) {
            let diff = crate::testing::rel_diff(x.grad(&g_ours).unwrap(), x.grad(&g_ref).unwrap());
            assert!(diff < GRAD_TOLERANCE, "d{name}: {diff}");
        }
    }

    #[cfg(feature = "flex")]
    #[test]
    fn training_kernel_equals_the_reference_without_dropout() {
        let device = Device::flex().autodiff();
        let qkv = tracked(&device);
        let [q, k, v] = qkv.clone();
        let off = DropoutConfig::new(0.0).init();
        let ours =
            train::attention_train((&q, &k, &v), 2, 0.37, &off, None).expect("flex autodiff");
        let reference = reference::attention(q.clone(), k.clone(), v.clone(), 2, 0.37, &off);
        assert_eq!(ours.dims(), [3, 5, 14]);
        assert!(max_abs(ours.clone(), reference.clone()) < TOLERANCE);
        // and the dispatcher takes it on flex autodiff
        assert_eq!(max_abs(attention(q, k, v, 2, 0.37, &off), ours.clone()), 0.0);
        grads_agree(ours, reference, &qkv);
    }

    #[cfg(feature = "flex")]
    #[test]
    fn training_kernel_equals_the_reference_with_its_dropout_mask() {
        let device = Device::flex().autodiff();
        let qkv = tracked(&device);
        let [q, k, v] = qkv.clone();
        let mask = crate::dropout::DropMask::new(0.3, 0x5EED);
        let ours = train::attention_train_masked((&q, &k, &v), 2, 0.37, mask, None);
        let reference = reference_with_mask(qkv.clone(), 2, 0.37, mask);
        assert!(max_abs(ours.clone(), reference.clone()) < TOLERANCE);
        grads_agree(ours, reference, &qkv);
    }

    /// 8-wide heads (the model's) over 37 keys (two of the row passes' 16-lane chunks and a
    /// tail), against the composition: inference, and training with a dropout mask.
    #[cfg(feature = "flex")]
    #[test]
    fn eight_wide_heads_equal_the_reference() {
        let device = Device::flex().autodiff();
        let [b, l, s, d] = [3, 5, 37, 16];
        let qkv = [
            Tensor::<3>::random([b, l, d], Distribution::Normal(0.0, 2.0), &device),
            Tensor::<3>::random([b, s, d], Distribution::Normal(0.0, 2.0), &device),
            Tensor::<3>::random([b, s, d], Distribution::Default, &device),
        ]
        .map(|t| t.require_grad());
        let [q, k, v] = qkv.clone();
        let off = DropoutConfig::new(0.0).init();
        let plain = Device::flex();
        let [qp, kp, vp] = qkv.clone().map(|t| t.inner().to_device(&plain));
        let ours = host::attention_host(qp.clone(), kp.clone(), vp.clone(), 2, 0.37);
        assert!(max_abs(ours, reference::attention(qp, kp, vp, 2, 0.37, &off)) < TOLERANCE);
        let mask = crate::dropout::DropMask::new(0.3, 0x8);
        let ours = train::attention_train_masked((&q, &k, &v), 2, 0.37, mask, None);
        let reference = reference_with_mask(qkv.clone(), 2, 0.37, mask);
        assert_eq!(ours.dims(), [b, l, d]);
        assert!(max_abs(ours.clone(), reference.clone()) < TOLERANCE);
        grads_agree(ours, reference, &qkv);
    }

    /// `[b, n]` flags: true unless `i % 3 == 1`, and false over sample 1's tail from `n/2` (a
    /// sample with a long padded end) and over sample 2 past entry 0, or all of sample 2 when
    /// `empty_last` (the keys of a query that can read none).
    #[cfg(feature = "flex")]
    fn some_valid([b, n]: [usize; 2], empty_last: bool, device: &Device) -> Tensor<2, Bool> {
        let flags: Vec<i64> = (0..b * n)
            .map(|i| {
                let (bi, j) = (i / n, i % n);
                let last = bi == 2 && (j > 0 || empty_last);
                i64::from(j % 3 != 1 && !(bi == 1 && j >= n / 2) && !last)
            })
            .collect();
        Tensor::<2, Int>::from_data(TensorData::new(flags, [b, n]), device).equal_elem(1)
    }

    /// The masked kernel against the composition (Q, K, V multiplied by their masks) on the
    /// valid query rows, in values and in the gradients of a loss that reads those rows, the
    /// key and value gradients taken through the masks as the layer does.
    #[cfg(feature = "flex")]
    #[test]
    fn masked_training_kernel_equals_the_composition_on_valid_rows() {
        let device = Device::flex().autodiff();
        let qkv = tracked(&device);
        let [q, k, v] = qkv.clone();
        let [b, l, _] = q.dims();
        let s = k.dims()[1];
        let (mask_q, mask_k) =
            (some_valid([b, l], false, &device), some_valid([b, s], true, &device));
        for dropout in [0.0, 0.3] {
            let mask = crate::dropout::DropMask::new(dropout, 0xA11);
            let valid = Some(train::valid_rows(&mask_q, &mask_k));
            let ours = train::attention_train_masked((&q, &k, &v), 2, 0.37, mask, valid);
            let (qm, km, vm) =
                reference::mask_inputs((q.clone(), k.clone(), v.clone()), &mask_q, &mask_k);
            let reference = reference_with_mask([qm, km, vm], 2, 0.37, mask);
            let rows = mask_q.clone().float().unsqueeze_dim::<3>(2);
            let skipped = (ours.clone() * (rows.clone().neg() + 1.0)).abs().sum();
            assert_eq!(skipped.into_scalar::<f32>(), 0.0, "masked query rows are 0");
            let (ours, reference) = (ours * rows.clone(), reference * rows);
            assert!(max_abs(ours.clone(), reference.clone()) < TOLERANCE, "dropout {dropout}");
            // the layer multiplies K and V by the key mask before the op: their gradients
            // count through it
            let keys = mask_k.clone().float().unsqueeze_dim::<3>(2);
            let w = Tensor::<3>::random(ours.dims(), Distribution::Default, &device);
            let g_ours = (ours * w.clone()).sum().backward();
            let g_ref = (reference * w).sum().backward();
            for (x, name, m) in [(&q, "q", None), (&k, "k", Some(&keys)), (&v, "v", Some(&keys))] {
                let through = |g: Tensor<3>| m.map_or(g.clone(), |m| g * m.clone());
                let (a, r) = (through(x.grad(&g_ours).unwrap()), through(x.grad(&g_ref).unwrap()));
                let diff = crate::testing::rel_diff(a, r);
                assert!(diff < GRAD_TOLERANCE, "d{name}: {diff} (dropout {dropout})");
            }
        }
        // the dispatcher takes it on flex autodiff, and the composition elsewhere
        let off = DropoutConfig::new(0.0).init();
        let masks = (&mask_q, &mask_k);
        let dispatched = attention_masked(q.clone(), k.clone(), v.clone(), masks, 2, 0.37, &off);
        let none = crate::dropout::DropMask::new(0.0, 0);
        let direct = train::attention_train_masked(
            (&q, &k, &v),
            2,
            0.37,
            none,
            Some(train::valid_rows(&mask_q, &mask_k)),
        );
        assert_eq!(max_abs(dispatched, direct), 0.0);
        let plain = Device::flex();
        let [qp, kp, vp] = [q, k, v].map(|t| t.inner().to_device(&plain));
        let (mq, mk) = (mask_q.inner(), mask_k.inner());
        let inference =
            attention_masked(qp.clone(), kp.clone(), vp.clone(), (&mq, &mk), 2, 0.37, &off);
        let (qm, km, vm) = reference::mask_inputs((qp, kp, vp), &mq, &mk);
        let composition = reference::attention(qm, km, vm, 2, 0.37, &off);
        assert!(max_abs(inference, composition) < TOLERANCE, "inference computes every row");
    }

    /// A masked key's content is never read: changing it moves nothing.
    #[cfg(feature = "flex")]
    #[test]
    fn masked_keys_are_not_read_by_the_training_kernel() {
        let device = Device::flex().autodiff();
        let [q, k, v] = inputs(&device);
        let [b, l, d] = q.dims();
        let s = k.dims()[1];
        let (mask_q, mask_k) =
            (some_valid([b, l], false, &device), some_valid([b, s], false, &device));
        let off = DropoutConfig::new(0.0).init();
        let noise = Tensor::<3>::random([b, s, d], Distribution::Normal(3.0, 5.0), &device);
        let masked = mask_k.clone().bool_not().unsqueeze_dim::<3>(2).expand([b, s, d]);
        let (k2, v2) = (
            k.clone().mask_where(masked.clone(), noise.clone()),
            v.clone().mask_where(masked, noise),
        );
        let a = attention_masked(q.clone(), k, v, (&mask_q, &mask_k), 2, 0.37, &off);
        let c = attention_masked(q, k2, v2, (&mask_q, &mask_k), 2, 0.37, &off);
        assert_eq!(max_abs(a, c), 0.0);
    }

    #[cfg(feature = "flex")]
    #[test]
    fn training_dropout_draws_a_new_mask_each_call() {
        // (the seed comes from the device's generator, shared by every test of this binary,
        // so only "another call, another mask" is checked here; the trainer's resume test
        // checks that seeding the device replays a run exactly)
        let device = Device::flex().autodiff();
        let [q, k, v] = inputs(&device);
        let on = DropoutConfig::new(0.5).init();
        let a = attention(q.clone(), k.clone(), v.clone(), 2, 0.37, &on);
        let b = attention(q, k, v, 2, 0.37, &on);
        assert!(max_abs(a, b) > 1e-3);
    }

    #[test]
    fn training_applies_the_dropout_to_the_probabilities() {
        let device = Device::flex().autodiff();
        let [q, k, v] = inputs(&device);
        let (off, on) = (DropoutConfig::new(0.0).init(), DropoutConfig::new(0.9).init());
        let kept = attention(q.clone(), k.clone(), v.clone(), 2, 0.37, &off);
        let dropped = attention(q, k, v, 2, 0.37, &on);
        assert!(max_abs(kept, dropped) > 1e-3, "dropout 0.9 changes the output");
    }
}
