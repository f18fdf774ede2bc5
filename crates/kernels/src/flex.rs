//! The flex autodiff plumbing the hand-written backward passes share: tensors to and from
//! their flex primitives, and contiguous host views.

use burn::prelude::*;
use burn_backend::tensor::FloatTensor;
use burn_dispatch::backends::flex::FlexTensor;
use burn_dispatch::backends::{Autodiff, Flex};
use burn_dispatch::{DispatchDevice, GradientCheckpointingStrategy};

pub(crate) type FlexAd = Autodiff<Flex>;
pub(crate) type AdTensor = FloatTensor<FlexAd>;

/// Whether `device` is flex with autodiff and no gradient checkpointing (the only autodiff
/// backend the ops here are written for).
pub(crate) fn is_flex_autodiff(device: &Device) -> bool {
    match device.as_dispatch() {
        DispatchDevice::Autodiff(ad) => {
            ad.gradient_checkpointing_strategy() == GradientCheckpointingStrategy::Disabled
                && matches!(**ad, DispatchDevice::Flex(_))
        }
        _ => false,
    }
}

pub(crate) fn into_ad<const D: usize>(t: Tensor<D>) -> AdTensor {
    t.try_into_primitive::<FlexAd>().expect("flex autodiff tensor (checked by is_flex_autodiff)")
}

pub(crate) fn from_ad<const D: usize>(t: AdTensor) -> Tensor<D> {
    Tensor::from_primitive::<FlexAd>(t)
}

/// An inner (non-autodiff) flex tensor as a `Tensor`, for tensor-API math inside a backward.
pub(crate) fn inner<const D: usize>(t: FlexTensor) -> Tensor<D> {
    Tensor::from_primitive::<Flex>(t)
}

pub(crate) fn flex<const D: usize>(t: Tensor<D>) -> FlexTensor {
    t.try_into_primitive::<Flex>().expect("inner flex tensor")
}

/// Contiguous f32 copy-free view where possible.
pub(crate) fn contiguous(t: &FlexTensor) -> FlexTensor {
    if t.as_slice::<f32>().is_some() { t.clone() } else { t.to_contiguous() }
}

pub(crate) fn host_f32(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("contiguous f32 flex tensor")
}

/// The indices (row-major) where a mask is true: a kernel's own read of its input, not a
/// counted model readback (`crate::readback`).
pub(crate) fn true_indices<const D: usize>(mask: &Tensor<D, Bool>) -> Vec<u32> {
    let flags = mask.clone().int().into_data().convert::<i64>();
    let flags = flags.try_into_vec::<i64>().expect("int mask");
    flags.iter().enumerate().filter(|(_, v)| **v != 0).map(|(i, _)| i as u32).collect()
}

pub(crate) fn flex_from_vec(values: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// The two inputs of a fused flex op as contiguous host tensors.
pub(crate) struct FusedInputs {
    pub a: FlexTensor,
    pub b: FlexTensor,
    /// The autodiff handles of `a` and `b` when they are on flex autodiff.
    pub tracked: Option<(AdTensor, AdTensor)>,
}

/// The inputs of a fused flex op; `None` when they are on any device but flex.
pub(crate) fn fused_inputs<const D: usize>(a: &Tensor<D>, b: &Tensor<D>) -> Option<FusedInputs> {
    let device = a.device();
    if matches!(device.as_dispatch(), DispatchDevice::Flex(_)) {
        let (a, b) = (contiguous(&flex(a.clone())), contiguous(&flex(b.clone())));
        return Some(FusedInputs { a, b, tracked: None });
    }
    if !is_flex_autodiff(&device) {
        return None;
    }
    let (a, b) = (into_ad(a.clone()), into_ad(b.clone()));
    let (ac, bc) = (contiguous(a.primitive()), contiguous(b.primitive()));
    Some(FusedInputs { a: ac, b: bc, tracked: Some((a, b)) })
}
