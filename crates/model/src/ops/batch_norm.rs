use burn::nn::BatchNorm;
use burn::prelude::*;
use burn::tensor::module::BatchNormTrainOutput;

/// Batch normalisation with PyTorch's running-statistics rule.
///
/// Burn's `BatchNorm::forward` updates `running_var` with the *biased* batch variance, while
/// PyTorch uses the *unbiased* one (`n / (n − 1)`, n = elements per channel); the released
/// training (and `units.safetensors` `resblock2d_s2/bn0_running_var_after_train`) follows
/// PyTorch, so every BatchNorm of this crate goes through here. Normalisation itself uses the
/// biased variance in both libraries. Evaluation (no autodiff device, or the module switched to
/// `valid()`) is Burn's inference path with the running statistics.
///
/// # Shapes
/// - `x`: `[B, C, ...]`
/// - output: `[B, C, ...]`
pub fn batch_norm<const D: usize>(bn: &BatchNorm, x: Tensor<D>) -> Tensor<D> {
    if !is_training(bn, &x) {
        return bn.forward(x);
    }
    let dims = x.dims();
    let out = cfi2p_kernels::batch_norm_train(x, bn.gamma.val(), bn.beta.val(), bn.epsilon);
    update_running_statistics(bn, &out, &dims);
    out.output
}

/// Whether `bn` normalises `x` with the batch's statistics (an autodiff device and the module
/// in training), where [`update_running_statistics`] must follow.
pub(crate) fn is_training<const D: usize>(bn: &BatchNorm, x: &Tensor<D>) -> bool {
    x.device().is_autodiff() && bn.training.is_enabled()
}

/// PyTorch's running-statistics rule after a training-mode normalisation of an input of
/// shape `dims`: momentum towards the batch mean and the *unbiased* batch variance.
pub(crate) fn update_running_statistics<const D: usize>(
    bn: &BatchNorm,
    out: &BatchNormTrainOutput<D>,
    dims: &[usize; D],
) {
    let channels = dims[1];
    let n = (dims.iter().product::<usize>() / channels.max(1)) as f64;
    let device = out.output.device();
    let unbiased = if n > 1.0 { n / (n - 1.0) } else { 1.0 };
    let momentum = bn.momentum;
    let mean = bn.running_mean.value_sync().to_device(&device);
    let var = bn.running_var.value_sync().to_device(&device);
    let mean = mean.mul_scalar(1.0 - momentum) + out.mean.clone().detach().mul_scalar(momentum);
    let var = var.mul_scalar(1.0 - momentum)
        + out.variance.clone().detach().mul_scalar(momentum * unbiased);
    bn.running_mean.update(mean.detach());
    bn.running_var.update(var.detach());
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::BatchNormConfig;
    use burn::tensor::Tolerance;

    #[test]
    fn training_updates_running_var_with_the_unbiased_variance() {
        let device = Device::flex().autodiff();
        let bn = BatchNormConfig::new(2).init(&device);
        // channel 0: values 1, 3 (mean 2, unbiased var 2); channel 1: 0, 0.
        let x = Tensor::<3>::from_floats([[[1.0], [0.0]], [[3.0], [0.0]]], &device);
        let out = batch_norm(&bn, x);
        let mean = bn.running_mean.value_sync();
        let var = bn.running_var.value_sync();
        mean.into_data()
            .assert_approx_eq::<f32>(&TensorData::from([0.2f32, 0.0]), Tolerance::absolute(1e-6));
        // 0.9 * 1 + 0.1 * 2 = 1.1 for channel 0; 0.9 for channel 1.
        var.into_data()
            .assert_approx_eq::<f32>(&TensorData::from([1.1f32, 0.9]), Tolerance::absolute(1e-6));
        // Normalised with the biased variance 1: (1 − 2) / 1, (3 − 2) / 1.
        let [b, c, l] = out.dims();
        assert_eq!([b, c, l], [2, 2, 1]);
        let v = out.into_data().try_to_vec::<f32>().unwrap();
        assert!((v[0] + 1.0).abs() < 1e-3 && (v[2] - 1.0).abs() < 1e-3, "{v:?}");
    }

    #[test]
    fn evaluation_uses_running_statistics() {
        let device = Device::flex();
        let bn = BatchNormConfig::new(1).init(&device);
        let x = Tensor::<2>::from_floats([[4.0], [6.0]], &device);
        let out = batch_norm(&bn, x.clone());
        // running mean 0, var 1: identity up to epsilon.
        out.into_data().assert_approx_eq::<f32>(&x.into_data(), Tolerance::absolute(1e-4));
    }
}
