//! Non-finite training steps: which tensor of a step went NaN or infinite.
//!
//! A step is checked after its loss (one scalar the loop reads anyway) and after the backward
//! pass: every gradient's `Σ|g|` is stacked into one vector, so a finite step costs one extra
//! host read. Only when something is non-finite are the parameters walked again for names, and
//! the batch's host arrays scanned for the input that carried it.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::prelude::*;
use cfi2p_data::Sample;
use cfi2p_kernels::readback;

/// The dotted module path of every float parameter and the `Σ|grad|` of those that have one.
struct GradientSums<'a> {
    grads: &'a GradientsParams,
    path: Vec<String>,
    names: Vec<String>,
    sums: Vec<Tensor<1>>,
}

impl ModuleVisitor for GradientSums<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.names.push(self.path.join("."));
            self.sums.push(g.abs().sum());
        }
    }
}

/// The parameters whose gradient holds a NaN or an infinity (a `Σ|g|` that overflows counts:
/// such a step is no more usable), in module order.
pub fn non_finite_gradients<M: Module>(model: &M, grads: &GradientsParams) -> Vec<String> {
    let mut visitor = GradientSums { grads, path: Vec::new(), names: Vec::new(), sums: Vec::new() };
    model.visit(&mut visitor);
    if visitor.sums.is_empty() {
        return Vec::new();
    }
    let sums = readback::floats(Tensor::cat(visitor.sums, 0));
    visitor.names.into_iter().zip(sums).filter(|(_, s)| !s.is_finite()).map(|(n, _)| n).collect()
}

/// The first non-finite input of a batch, as `field of sample id` (`None` when every input is
/// finite). The loaders reject non-finite files, so this names data changed after loading.
pub fn non_finite_input(samples: &[Sample]) -> Option<String> {
    samples.iter().find_map(|s| {
        let field = if s.img.iter().any(|v| !v.is_finite()) {
            "img"
        } else if s.pcd_points.iter().flatten().any(|v| !v.is_finite()) {
            "pcd_points"
        } else if s.pcd_nodes.iter().flatten().any(|v| !v.is_finite()) {
            "pcd_nodes"
        } else {
            return None;
        };
        Some(format!("{field} of sample {}", sample_name(s)))
    })
}

/// `sequence/frame/camera`, as in `pairs.csv`.
pub fn sample_name(sample: &Sample) -> String {
    let id = &sample.id;
    format!("{}/{}/{}", id.sequence, id.frame, id.camera)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};

    #[derive(Module, Debug)]
    struct Two {
        first: Linear,
        second: Linear,
    }

    #[test]
    fn names_the_parameter_whose_gradient_is_not_finite() {
        let device = Device::flex().autodiff();
        device.seed(1);
        let model = Two {
            first: LinearConfig::new(3, 4).init(&device),
            second: LinearConfig::new(4, 2).init(&device),
        };
        let x = Tensor::<2>::from_floats([[1.0, 2.0, 3.0]], &device);
        let finite = model.second.forward(model.first.forward(x.clone())).sum();
        let grads = GradientsParams::from_grads(finite.backward(), &model);
        assert!(non_finite_gradients(&model, &grads).is_empty());
        // sqrt'(0) = ∞ reaches the second layer's weight and bias, and the first layer through
        // the chain (∞ · 0 = NaN)
        let y = model.second.forward(model.first.forward(x).mul_scalar(0.0));
        let bad = y.mul_scalar(0.0).sqrt().sum();
        let grads = GradientsParams::from_grads(bad.backward(), &model);
        let names = non_finite_gradients(&model, &grads);
        assert!(names.contains(&"second.weight".to_string()), "{names:?}");
        assert!(names.contains(&"second.bias".to_string()), "{names:?}");
    }
}
