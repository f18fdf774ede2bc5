//! With the `model` feature: the parity fixtures as [`StateDict`]s, tensor comparisons with
//! printed errors, the backward-parity checks, and tiny model inputs.

use std::collections::BTreeMap;

use burn::prelude::*;
use burn::tensor::Distribution;
use cfi2p_model::StateDict;
use cfi2p_model::coarse::{CoarseI2PConfig, CoarseInput};
use cfi2p_model::fine::{FineI2PConfig, FineInput};

use crate::parity_dir;

/// The GPU backend under test in the GPU tests: `CFI2P_GPU_BACKEND` (`wgpu` or `cuda`), else
/// the one compiled in (wgpu first).
pub fn gpu_backend() -> cfi2p_model::Backend {
    use cfi2p_model::Backend;
    match std::env::var("CFI2P_GPU_BACKEND") {
        Ok(name) => name.parse().expect("CFI2P_GPU_BACKEND: wgpu or cuda"),
        Err(_) if Backend::Wgpu.is_compiled() => Backend::Wgpu,
        Err(_) => Backend::Cuda,
    }
}

/// Every float tensor of a module (parameters and BatchNorm statistics): its dotted path,
/// its parameter id and its values as bits.
fn float_tensors<M: Module>(module: &M) -> Vec<(String, String, Vec<u32>)> {
    use burn::module::{ModuleVisitor, Param};
    struct Collect(Vec<String>, Vec<(String, String, Vec<u32>)>);
    impl ModuleVisitor for Collect {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.0.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.0.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let values = param.val().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
            let bits = values.iter().map(|v| v.to_bits()).collect();
            self.1.push((self.0.join("."), param.id.val().to_string(), bits));
        }
    }
    let mut collect = Collect(Vec::new(), Vec::new());
    module.visit(&mut collect);
    collect.1
}

/// Every float tensor by its dotted path, as bits: two modules are equal bit for bit iff
/// these are. (Parameter ids are left out: a loaded module draws fresh ids for its running
/// statistics.)
pub fn float_bits<M: Module>(module: &M) -> Vec<(String, Vec<u32>)> {
    float_tensors(module).into_iter().map(|(path, _, bits)| (path, bits)).collect()
}

/// The dotted path of every float parameter by its id (optimiser records are keyed by id).
pub fn param_paths<M: Module>(module: &M) -> BTreeMap<String, String> {
    float_tensors(module).into_iter().map(|(path, id, _)| (id, path)).collect()
}

/// Reads one parity file, or `None` when the folder is missing.
pub fn parity_file(name: &str) -> Option<StateDict> {
    let path = parity_dir()?.join(name);
    Some(StateDict::from_safetensors(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
}

/// Difference statistics of one comparison.
#[derive(Debug, Clone, Copy)]
pub struct Diff {
    /// max |a − b|.
    pub max_abs: f32,
    /// max |reference|.
    pub ref_max: f32,
}

impl Diff {
    /// `max_abs / max|ref|` (relative to the tensor's largest value).
    pub fn rel(&self) -> f32 {
        self.max_abs / self.ref_max.max(f32::MIN_POSITIVE)
    }
}

/// Compares two float tensors of the same shape.
pub fn diff<const D: usize>(actual: Tensor<D>, expected: Tensor<D>) -> Diff {
    assert_eq!(actual.dims(), expected.dims(), "shape mismatch");
    let a = actual.into_data().try_to_vec::<f32>().unwrap();
    let e = expected.into_data().try_to_vec::<f32>().unwrap();
    let mut max_abs = 0f32;
    let mut ref_max = 0f32;
    for (x, y) in a.iter().zip(&e) {
        assert!(x.is_finite(), "non-finite output");
        max_abs = max_abs.max((x - y).abs());
        ref_max = ref_max.max(y.abs());
    }
    Diff { max_abs, ref_max }
}

/// Asserts `max_abs ≤ abs_tol` or `max_abs / max|ref| ≤ rel_tol`, printing both.
pub fn assert_close<const D: usize>(
    name: &str,
    actual: Tensor<D>,
    expected: Tensor<D>,
    abs_tol: f32,
    rel_tol: f32,
) -> Diff {
    let d = diff(actual, expected);
    eprintln!(
        "{name}: max abs {:.3e}, max rel {:.3e} (ref max {:.3e})",
        d.max_abs,
        d.rel(),
        d.ref_max
    );
    assert!(
        d.max_abs <= abs_tol || d.rel() <= rel_tol,
        "{name}: max abs {:.3e} > {abs_tol:e} and max rel {:.3e} > {rel_tol:e}",
        d.max_abs,
        d.rel()
    );
    d
}

/// Rows of an integer `[.., K]` tensor as sorted sets.
pub fn sorted_rows(t: Tensor<2, Int>) -> Vec<Vec<i32>> {
    let [_, k] = t.dims();
    let v = t.into_data().convert::<i32>().try_to_vec::<i32>().unwrap();
    v.chunks(k)
        .map(|c| {
            let mut c = c.to_vec();
            c.sort_unstable();
            c
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// Backward parity (`parity_grads_*`)

/// Losses: a sum over ~10⁵ f32 terms (README §9 measures 1.1e−7 between thread counts).
pub const LOSS_REL_TOL: f32 = 1e-5;
/// Gradients, relative to each tensor's largest |entry| (issue acceptance).
pub const GRAD_REL_TOL: f32 = 1e-3;
/// Gradients that are sums over whole images or point clouds through a train-mode BatchNorm
/// backward (the first image conv and BN, the fused 128-channel convs of the fine stage): the
/// fixture's own 1- vs 2-thread spread reaches 5e-3 of their max there (README §9: first BN
/// 5.1e-3, img_fuse 2.1e-3, node_fuse 6.2e-4), so they get README's 2e-2 (ours on the first
/// BN weight: 9.9e-3 with the host batch norm's f64 sums, 7.2e-3 with Burn's). The point head's
/// first shortcut conv (a sum over 2 × 40960 points, measured 1.1e-3 here) is the same kind of
/// reduction; README never measured the fine gradients in float64.
pub const GRAD_REL_TOL_LOOSE: f32 = 2e-2;
/// Linear-attention weights of the fine stage: sums over 2 × 5120 pixel tokens; the fixture's
/// thread spread is 3.7e-4 (README §9) and ours varies from run to run up to 8.6e-4 (flex's
/// threaded reductions do not fix their summation order), so 3e-3 keeps the check stable.
pub const GRAD_REL_TOL_LA: f32 = 3e-3;

pub fn loose(key: &str) -> bool {
    key.contains("residual_learning.0.conv_layers.0.weight")
        || key.contains("residual_learning.0.conv_layers.1.weight")
        || key.contains("img_fuse_convs.0.conv_layers.0.weight")
        || key.contains("node_fuse_convs.0.net.0.weight")
        || key.contains("point_fuse_convs.0.shortcut.0.weight")
}

/// The coarse inputs of the gradient fixture's batch, with the map its reference run used
/// (`coarse/node2proxy`).
pub fn batch_input(fx: &StateDict, device: &Device) -> CoarseInput {
    CoarseInput {
        img: fx.int::<4>("batch/img_u8", device).unwrap().float().div_scalar(255.0),
        pc: fx.float::<3>("batch/pc", device).unwrap(),
        node: fx.float::<3>("batch/node", device).unwrap(),
        pt2node: fx.int::<2>("batch/pt2node", device).unwrap(),
        node2proxy: fx.int::<2>("coarse/node2proxy", device).unwrap(),
    }
}

/// The node → proxy map by the model crate's oracle (`ops::nearest_indices`: the nearest of
/// the first `num_proxy` nodes), for inputs built in tests.
///
/// # Shapes
/// - `node`: `[B, 3, M]`; output `[B, M]`
pub fn node2proxy(node: &Tensor<3>, num_proxy: usize) -> Tensor<2, Int> {
    cfi2p_model::ops::nearest_indices(node.clone(), node.clone().narrow(2, 0, num_proxy))
}

pub fn check_grads(
    fx: &StateDict,
    prefix: &str,
    strip: &str,
    grads: &BTreeMap<String, TensorData>,
    device: &Device,
) {
    let keys: Vec<String> = fx.keys().filter(|k| k.starts_with(prefix)).map(String::from).collect();
    assert!(!keys.is_empty(), "no gradients under {prefix}");
    let mut failures = Vec::new();
    for key in keys {
        let param = key
            .strip_prefix(prefix)
            .unwrap()
            .strip_prefix(strip)
            .unwrap_or_else(|| panic!("{key}"));
        let ours = grads.get(param).unwrap_or_else(|| panic!("no gradient for {param}"));
        let theirs = fx.data(&key).unwrap();
        let n = theirs.shape().iter().product::<usize>();
        assert_eq!(ours.shape().iter().product::<usize>(), n, "{param}: gradient size");
        let flat = |d: TensorData| {
            Tensor::<1>::from_data(
                TensorData::new(d.convert::<f32>().try_to_vec::<f32>().unwrap(), [n]),
                device,
            )
        };
        let tol = if loose(param) {
            GRAD_REL_TOL_LOOSE
        } else if param.contains("_LA.") {
            GRAD_REL_TOL_LA
        } else {
            GRAD_REL_TOL
        };
        let d = diff(flat(ours.clone()), flat(theirs));
        eprintln!(
            "grad {param}: max abs {:.3e}, max rel {:.3e} (ref max {:.3e}, tol {tol:e})",
            d.max_abs,
            d.rel(),
            d.ref_max
        );
        if d.rel() > tol {
            failures.push(format!("{param}: rel {:.3e} > {tol:e}", d.rel()));
        }
    }
    assert!(failures.is_empty(), "gradients out of tolerance: {failures:#?}");
}

pub fn grad_keys(fx: &StateDict, prefix: &str, strip: &str) -> Vec<String> {
    fx.keys()
        .filter_map(|k| {
            k.strip_prefix(prefix).and_then(|k| k.strip_prefix(strip)).map(String::from)
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// Tiny inputs

/// A fine model small enough for shape and consistency tests: [`CoarseI2PConfig::tiny`] with
/// one linear-attention round of two heads, one masked round, 10 Sinkhorn iterations, 7 points
/// and 2 patches per candidate.
pub fn tiny_fine_config() -> FineI2PConfig {
    let coarse = CoarseI2PConfig::tiny();
    FineI2PConfig::new()
        .with_block(coarse.block.clone())
        .with_coarse(coarse)
        .with_linear_attention_num(1)
        .with_la_head_num(2)
        .with_num_ca_layer_fine(1)
        .with_sinkhorn_iters(10)
        .with_pt_sample_num(7)
        .with_topk_proxy(2)
}

/// Random inputs of `config`'s image size: `b` samples of `n` points whose first `m` are the
/// nodes (point `k` belongs to node `k mod m`), projections uniform over the grid's height.
pub fn random_fine_input(
    config: &FineI2PConfig,
    [b, n, m]: [usize; 3],
    device: &Device,
) -> FineInput {
    let (h, w) = (config.coarse.image.image_h, config.coarse.image.image_w);
    let pc = Tensor::<3>::random([b, 3, n], Distribution::Default, device);
    let idx: Vec<i32> = (0..b * n).map(|k| ((k % n) % m) as i32).collect();
    let node = pc.clone().narrow(2, 0, m);
    FineInput {
        coarse: CoarseInput {
            img: Tensor::<4>::random([b, 3, 4 * h, 4 * w], Distribution::Default, device),
            pc,
            node2proxy: node2proxy(&node, config.coarse.point.num_proxy.min(m)),
            node,
            pt2node: Tensor::from_data(TensorData::new(idx, [b, n]), device),
        },
        point_xy_float: Tensor::<3>::random(
            [b, 2, n],
            Distribution::Uniform(0.0, h as f64),
            device,
        ),
    }
}
