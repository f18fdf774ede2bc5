//! Where an op runs: the only place that looks at the device. A layer never asks.

use burn::prelude::*;

/// The execution targets the kernels tell apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// A CPU device without autodiff (flex or ndarray): the data is in RAM and no gradient is
    /// needed, so host loops replace tensor ops.
    HostInference,
    /// flex with autodiff and no gradient checkpointing: the hand-written backward passes.
    FlexAutodiff,
    /// Anything else (wgpu, other autodiff set-ups, or a build without the kernel features):
    /// the reference compositions.
    Elsewhere,
}

impl Target {
    /// The target of tensors on `device`.
    pub fn of(device: &Device) -> Self {
        #[cfg(feature = "host")]
        {
            use burn_dispatch::DispatchDevice;
            match device.as_dispatch() {
                #[cfg(feature = "flex")]
                DispatchDevice::Flex(_) => return Target::HostInference,
                #[cfg(feature = "ndarray")]
                DispatchDevice::NdArray(_) => return Target::HostInference,
                #[cfg(feature = "flex")]
                DispatchDevice::Autodiff(_) if crate::flex::is_flex_autodiff(device) => {
                    return Target::FlexAutodiff;
                }
                _ => {}
            }
        }
        let _ = device;
        Target::Elsewhere
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_map_to_their_targets() {
        let (flex, ad) = (Device::flex(), Device::flex().autodiff());
        if cfg!(feature = "flex") {
            assert_eq!(Target::of(&flex), Target::HostInference);
            assert_eq!(Target::of(&ad), Target::FlexAutodiff);
        } else {
            assert_eq!(
                (Target::of(&flex), Target::of(&ad)),
                (Target::Elsewhere, Target::Elsewhere)
            );
        }
    }
}
