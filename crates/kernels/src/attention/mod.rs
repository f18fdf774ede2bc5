//! Multi-head softmax attention on heads packed in the last dimension.
//!
//! - [`reference`]: the explicit composition (training: dropout on the probabilities) and
//!   Burn's fused op (inference elsewhere);
//! - [`host`]: the host kernel for inference on a CPU device. The fine stage's blocks have 8
//!   heads of width 8, where Burn's fused attention runs hundreds of tiny GEMMs per block.

pub mod host;
pub mod reference;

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
        _ if device.is_autodiff() => reference::attention(q, k, v, num_head, scale, dropout),
        // inference (dropout is the identity there)
        _ => reference::attention_fused(q, k, v, num_head, scale),
    }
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
