use burn::nn::conv::Conv1d;
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::prelude::*;

use super::conv_bn_relu_res1d::conv1;
use crate::image::LEAKY_SLOPE;
use cfi2p_kernels::{conv_bn_leaky, leaky_relu, pointwise_conv1d};

use crate::ops::{batch_norm, is_training, update_running_statistics};

/// Reference `MiniPointNet(cin, cout)`: three `[Conv1d k=1 → BN1d → LeakyReLU(0.2)]`,
/// widths cin→cout, cout→cout, cout→cout.
#[derive(Config, Debug)]
pub struct MiniPointNetConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    #[config(default = 64)]
    pub out_channels: usize,
}

/// `Sequential(Conv1d, BatchNorm1d, LeakyReLU)`.
#[derive(Module, Debug)]
pub struct ConvBnAct1d {
    /// The convolution.
    pub m0: Conv1d,
    /// Its BatchNorm.
    pub m1: BatchNorm,
}

impl ConvBnAct1d {
    /// # Shapes
    /// - `x`: `[B, Cin, N]`
    /// - output: `[B, Cout, N]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        if !is_training(&self.m1, &x) {
            return leaky_relu(batch_norm(&self.m1, pointwise_conv1d(&self.m0, x)), LEAKY_SLOPE);
        }
        // in training, one kernel op (the batch norm's input is not kept for the backward)
        let [b, _, n] = x.dims();
        let cout = self.m1.gamma.dims()[0];
        let bn = &self.m1;
        let out =
            conv_bn_leaky(&self.m0, x, bn.gamma.val(), bn.beta.val(), bn.epsilon, LEAKY_SLOPE);
        update_running_statistics(bn, &out, &[b, cout, n]);
        out.output
    }
}

/// See [`MiniPointNetConfig`].
#[derive(Module, Debug)]
pub struct MiniPointNet {
    /// First layer.
    pub layer_1: ConvBnAct1d,
    /// Second layer.
    pub layer_2: ConvBnAct1d,
    /// Third layer.
    pub layer_3: ConvBnAct1d,
}

impl MiniPointNetConfig {
    /// Builds the network.
    pub fn init(&self, device: &Device) -> MiniPointNet {
        let layer = |cin: usize| ConvBnAct1d {
            m0: conv1(cin, self.out_channels, true, device),
            m1: BatchNormConfig::new(self.out_channels).init(device),
        };
        MiniPointNet {
            layer_1: layer(self.in_channels),
            layer_2: layer(self.out_channels),
            layer_3: layer(self.out_channels),
        }
    }
}

impl MiniPointNet {
    /// # Shapes
    /// - `x`: `[B, Cin, N]`
    /// - output: `[B, Cout, N]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        self.layer_3.forward(self.layer_2.forward(self.layer_1.forward(x)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes() {
        let device = Device::flex();
        let net = MiniPointNetConfig::new(3).with_out_channels(7).init(&device);
        assert_eq!(net.forward(Tensor::<3>::zeros([2, 3, 13], &device)).dims(), [2, 7, 13]);
    }
}
