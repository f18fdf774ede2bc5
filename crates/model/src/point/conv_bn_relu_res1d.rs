use burn::nn::conv::{Conv1d, Conv1dConfig};
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::prelude::*;

use crate::image::LEAKY_SLOPE;
use cfi2p_kernels::{leaky_relu, pointwise_conv1d};

use crate::ops::batch_norm;

/// Reference `ConvBNReLURes1D(cin, cout)` (`PointNN.py`): main path Conv1d(cin→cin) → BN →
/// LeakyReLU → Conv1d(cin→cout) → BN; shortcut identity or Conv1d(cin→cout) + BN; output
/// `LeakyReLU(main + shortcut)`. All kernels 1.
#[derive(Config, Debug)]
pub struct ConvBnReluRes1dConfig {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
}

/// The main path `net` (Sequential members 0, 1, 3, 4).
#[derive(Module, Debug)]
pub struct ConvBnReluResMain1d {
    /// Conv1d cin→cin.
    pub m0: Conv1d,
    /// BN(cin).
    pub m1: BatchNorm,
    /// Conv1d cin→cout.
    pub m3: Conv1d,
    /// BN(cout).
    pub m4: BatchNorm,
}

/// `Sequential(Conv1d, BatchNorm1d)`.
#[derive(Module, Debug)]
pub struct ConvBn1d {
    /// The convolution.
    pub m0: Conv1d,
    /// Its BatchNorm.
    pub m1: BatchNorm,
}

/// See [`ConvBnReluRes1dConfig`].
#[derive(Module, Debug)]
pub struct ConvBnReluRes1d {
    /// Main path.
    pub net: ConvBnReluResMain1d,
    /// `None` = identity.
    pub shortcut: Option<ConvBn1d>,
}

pub(crate) fn conv1(cin: usize, cout: usize, bias: bool, device: &Device) -> Conv1d {
    Conv1dConfig::new(cin, cout, 1).with_bias(bias).init(device)
}

impl ConvBnReluRes1dConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> ConvBnReluRes1d {
        let (cin, cout) = (self.in_channels, self.out_channels);
        ConvBnReluRes1d {
            net: ConvBnReluResMain1d {
                m0: conv1(cin, cin, true, device),
                m1: BatchNormConfig::new(cin).init(device),
                m3: conv1(cin, cout, true, device),
                m4: BatchNormConfig::new(cout).init(device),
            },
            shortcut: (cin != cout).then(|| ConvBn1d {
                m0: conv1(cin, cout, true, device),
                m1: BatchNormConfig::new(cout).init(device),
            }),
        }
    }
}

impl ConvBnReluRes1d {
    /// # Shapes
    /// - `x`: `[B, Cin, N]`
    /// - output: `[B, Cout, N]`
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let n = &self.net;
        let main = leaky_relu(batch_norm(&n.m1, pointwise_conv1d(&n.m0, x.clone())), LEAKY_SLOPE);
        let main = batch_norm(&n.m4, pointwise_conv1d(&n.m3, main));
        let short = match &self.shortcut {
            Some(s) => batch_norm(&s.m1, pointwise_conv1d(&s.m0, x)),
            None => x,
        };
        leaky_relu(main + short, LEAKY_SLOPE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes() {
        let device = Device::flex();
        let [b, n] = [2, 11];
        for (cin, cout) in [(6, 6), (10, 4)] {
            let block = ConvBnReluRes1dConfig::new(cin, cout).init(&device);
            assert_eq!(block.shortcut.is_some(), cin != cout);
            assert_eq!(
                block.forward(Tensor::<3>::zeros([b, cin, n], &device)).dims(),
                [b, cout, n]
            );
        }
    }
}
