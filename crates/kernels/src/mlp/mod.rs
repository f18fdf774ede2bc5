//! The attention blocks' feed-forward network.
//!
//! - [`reference`]: Burn's linear layers and GELU;
//! - [`host`]: one fused, token-chunked host pass for inference on a CPU device (Burn's GELU on
//!   flex is a scalar `erff` per element: 40 % of the fine stage's masked blocks).

pub mod host;
pub mod reference;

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
        _ => reference::mlp_gelu(x, fc1, fc2, dropout),
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::{DropoutConfig, LinearConfig};
    use burn::tensor::{Distribution, Tolerance};

    use super::*;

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
        #[cfg(feature = "host")]
        host::mlp_gelu_host(x, &fc1, &fc2)
            .into_data()
            .assert_approx_eq::<f32>(&reference, Tolerance::absolute(1e-5));
    }
}
