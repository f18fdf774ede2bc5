use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::prelude::*;

use cfi2p_kernels::{conv2d, leaky_relu};

use crate::ops::batch_norm;

/// LeakyReLU slope used by every residual block of the reference.
pub const LEAKY_SLOPE: f64 = 0.2;

/// Reference `ResidualBlock(inchannel, outchannel, stride)` (`ImageResNet.py`).
///
/// Main path: Conv3×3(cin→cin, stride) → BN → LeakyReLU → Conv3×3(cin→cout) → BN. Shortcut:
/// identity (cin = cout, stride 1), Conv1×1 + BN (cin ≠ cout, stride 1), or **Conv3×3 stride 2
/// pad 1 + BN** (stride 2). Output `LeakyReLU(main + shortcut)`.
#[derive(Config, Debug)]
pub struct ResidualBlock2dConfig {
    /// Input channels.
    pub inchannel: usize,
    /// Output channels.
    pub outchannel: usize,
    /// 1 or 2.
    #[config(default = 1)]
    pub stride: usize,
}

/// The main path `conv_layers` (Sequential members 0, 1, 3, 4; 2 is the activation).
#[derive(Module, Debug)]
pub struct ResidualMain2d {
    /// Conv3×3 cin→cin, stride.
    pub m0: Conv2d,
    /// BN(cin).
    pub m1: BatchNorm,
    /// Conv3×3 cin→cout.
    pub m3: Conv2d,
    /// BN(cout).
    pub m4: BatchNorm,
}

/// A projection shortcut `Sequential(Conv2d, BatchNorm2d)`.
#[derive(Module, Debug)]
pub struct ConvBn2d {
    /// The convolution.
    pub m0: Conv2d,
    /// Its BatchNorm.
    pub m1: BatchNorm,
}

/// See [`ResidualBlock2dConfig`].
#[derive(Module, Debug)]
pub struct ResidualBlock2d {
    /// Main path.
    pub conv_layers: ResidualMain2d,
    /// `None` = identity.
    pub shortcut: Option<ConvBn2d>,
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, device: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .init(device)
}

impl ResidualBlock2dConfig {
    /// Builds the block.
    pub fn init(&self, device: &Device) -> ResidualBlock2d {
        let (cin, cout, s) = (self.inchannel, self.outchannel, self.stride);
        assert!(s == 1 || s == 2, "residual block: stride={s} must be 1 or 2");
        let shortcut = match (cin == cout, s) {
            (true, 1) => None,
            (false, 1) => Some(ConvBn2d {
                m0: conv(cin, cout, 1, 1, device),
                m1: BatchNormConfig::new(cout).init(device),
            }),
            _ => Some(ConvBn2d {
                m0: conv(cin, cout, 3, 2, device),
                m1: BatchNormConfig::new(cout).init(device),
            }),
        };
        ResidualBlock2d {
            conv_layers: ResidualMain2d {
                m0: conv(cin, cin, 3, s, device),
                m1: BatchNormConfig::new(cin).init(device),
                m3: conv(cin, cout, 3, 1, device),
                m4: BatchNormConfig::new(cout).init(device),
            },
            shortcut,
        }
    }
}

impl ResidualBlock2d {
    /// # Shapes
    /// - `x`: `[B, Cin, H, W]`
    /// - output: `[B, Cout, H / stride, W / stride]` (rounded up)
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let c = &self.conv_layers;
        let main = leaky_relu(batch_norm(&c.m1, conv2d(&c.m0, x.clone())), LEAKY_SLOPE);
        let main = batch_norm(&c.m4, conv2d(&c.m3, main));
        let short = match &self.shortcut {
            Some(s) => batch_norm(&s.m1, conv2d(&s.m0, x)),
            None => x,
        };
        leaky_relu(main + short, LEAKY_SLOPE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_for_every_shortcut_kind() {
        let device = Device::flex();
        let [b, h, w] = [2, 9, 14];
        for (cin, cout, s, has_shortcut) in
            [(5, 5, 1, false), (3, 6, 1, true), (6, 6, 2, true), (4, 7, 2, true)]
        {
            let block = ResidualBlock2dConfig::new(cin, cout).with_stride(s).init(&device);
            assert_eq!(block.shortcut.is_some(), has_shortcut);
            let x = Tensor::<4>::zeros([b, cin, h, w], &device);
            assert_eq!(block.forward(x).dims(), [b, cout, h.div_ceil(s), w.div_ceil(s)]);
        }
    }
}
