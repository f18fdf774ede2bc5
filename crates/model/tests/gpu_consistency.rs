//! The same forward on a GPU backend agrees with flex: one code path, the device chosen at run
//! time. On the GPU the CPU-only fast paths (fused host MLP, host attention) are off, so this
//! also checks them against Burn's tensor ops. Behind the `wgpu` or `cuda` cargo feature; the
//! backend is `CFI2P_GPU_BACKEND` (`wgpu` or `cuda`; default: the one compiled in, wgpu first).
//! Without a GPU, wgpu runs on Mesa's software Vulkan driver (lavapipe); with no device at all
//! the tests skip with one line:
//!
//! ```sh
//! apt-get install -y --no-install-recommends mesa-vulkan-drivers libvulkan1
//! cargo test --release -p cfi2p-model --features wgpu --test gpu_consistency
//! ```
//!
//! The same check at the official sizes (the parity fixtures' weights and KITTI sample, 40960
//! points) is ignored by default, since it takes minutes on lavapipe; `scripts/device-check.sh`
//! runs it on GPUs (`-- --include-ignored`).
#![cfg(any(feature = "wgpu", feature = "cuda"))]

use std::panic::{AssertUnwindSafe, catch_unwind};

use burn::prelude::*;
use cfi2p_model::coarse::CoarseInput;
use cfi2p_model::fine::{
    Candidates, FineI2P, FineI2PConfig, FineInput, FineRequest, SamplingReplay,
};
use cfi2p_model::weights::load_state_dict;
use cfi2p_model::{Backend, Traced};
use cfi2p_testkit::model::gpu_backend;
use cfi2p_testkit::model::{node2proxy, parity_file, random_fine_input, tiny_fine_config};

/// f32 on two backends with different reduction orders, through 2 attention blocks, the
/// point hierarchy and 10 Sinkhorn iterations: relative to each tensor's largest value.
const BACKEND_REL_TOLERANCE: f32 = 1e-4;

fn gpu_device() -> Option<Device> {
    let backend = gpu_backend();
    let probe = catch_unwind(AssertUnwindSafe(|| {
        let device = backend.device().ok()?;
        let v = Tensor::<1>::from_floats([1.0, 2.0], &device).sum().into_scalar::<f32>();
        (v == 3.0).then_some(device)
    }));
    let device = probe.ok().flatten();
    match &device {
        Some(d) => eprintln!("{backend} device: {d:?}"),
        None => eprintln!(
            "skipping: no {backend} device (for wgpu on lavapipe: apt-get install mesa-vulkan-drivers libvulkan1)"
        ),
    }
    device
}

fn max_rel(name: &str, cpu: Tensor<3>, gpu: Tensor<3>) {
    let a = cpu.into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
    let b = gpu.into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
    assert_eq!(a.len(), b.len(), "{name}: sizes");
    // −1e6-masked OT entries are compared like the rest: both backends fill the same value
    let scale = a.iter().map(|v| v.abs()).filter(|v| *v < 1e5).fold(0f32, f32::max).max(1e-6);
    let worst = a
        .iter()
        .zip(&b)
        .filter(|(x, _)| x.abs() < 1e5)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    eprintln!("{name}: max |flex − gpu| = {worst:.3e} (largest |value| {scale:.3e})");
    assert!(
        worst <= BACKEND_REL_TOLERANCE * scale,
        "{name}: {worst} > {BACKEND_REL_TOLERANCE} × {scale}"
    );
}

/// The fine forward on both backends from the same candidates, flex's point sampling and patch
/// choice replayed on the GPU, every stage's output compared; returns the candidate count.
fn compare_fine(
    (model_cpu, input_cpu, cpu): (&FineI2P, FineInput, &Device),
    (model_gpu, input_gpu, gpu): (&FineI2P, FineInput, &Device),
    candidates: impl Fn(&Device) -> Candidates,
) -> usize {
    let (out_cpu, trace_cpu) = model_cpu.forward_traced(FineRequest {
        input: input_cpu,
        candidates: candidates(cpu),
        replay: SamplingReplay::default(),
    });
    assert!(!out_cpu.sampling.b_idx.is_empty(), "no candidates to compare");
    let replay = SamplingReplay {
        pt_idx: Some(out_cpu.sampling.pt_idx.clone()),
        top_patches: Some(out_cpu.sampling.top_patches.clone()),
        seed: 0,
    };
    let (out_gpu, trace_gpu) = model_gpu.forward_traced(FineRequest {
        input: input_gpu,
        candidates: candidates(gpu),
        replay,
    });
    assert_eq!(out_cpu.sampling.b_idx, out_gpu.sampling.b_idx);
    max_rel("fine pt_feat_fine", out_cpu.features.pt_feat_fine, out_gpu.features.pt_feat_fine);
    max_rel("fine pixel tokens", trace_cpu.tokens.pix, trace_gpu.tokens.pix);
    max_rel("fine point tokens", trace_cpu.tokens.pts, trace_gpu.tokens.pts);
    max_rel("fine log-OT", out_cpu.fine_log_assign, out_gpu.fine_log_assign);
    out_cpu.sampling.b_idx.len()
}

#[test]
fn tiny_coarse_and_fine_forward_match_flex() {
    let Some(gpu) = gpu_device() else { return };
    let cpu = Backend::Flex.device().unwrap();
    let config = tiny_fine_config();
    cpu.seed(7);
    let model_cpu = config.init(&cpu);
    let model_gpu = model_cpu.clone().to_device(&gpu);

    let (ni, np) = (config.coarse.image.num_patches(), config.coarse.point.num_proxy);
    let b = 2;
    let input_cpu = random_fine_input(&config, [b, 60, 20], &cpu);
    let to_gpu = |x: &FineInput| FineInput {
        coarse: CoarseInput {
            img: x.coarse.img.clone().to_device(&gpu),
            pc: x.coarse.pc.clone().to_device(&gpu),
            node: x.coarse.node.clone().to_device(&gpu),
            pt2node: x.coarse.pt2node.clone().to_device(&gpu),
            node2proxy: x.coarse.node2proxy.clone().to_device(&gpu),
        },
        point_xy_float: x.point_xy_float.clone().to_device(&gpu),
    };
    let input_gpu = to_gpu(&input_cpu);

    let coarse_cpu = model_cpu.coarse_model.forward(input_cpu.coarse.clone());
    let coarse_gpu = model_gpu.coarse_model.forward(input_gpu.coarse.clone());
    max_rel("coarse img_proxy", coarse_cpu.img_proxy, coarse_gpu.img_proxy);
    max_rel("coarse pt_proxy", coarse_cpu.pt_proxy, coarse_gpu.pt_proxy);
    max_rel("coarse log-OT", coarse_cpu.log_assign, coarse_gpu.log_assign);

    // fixed training-style candidates, so both backends match the same sets
    let mut gt = vec![0f32; b * ni * np];
    for (j, v) in gt.iter_mut().enumerate().take(np) {
        *v = 0.5 + 0.01 * j as f32;
    }
    gt[ni * np + 1] = 0.25;
    let candidates = |device: &Device| {
        let t = Tensor::<3>::from_data(TensorData::new(gt.clone(), [b, ni, np]), device);
        Candidates::GroundTruth { scores_gt: t.clone(), num_map: t }
    };
    compare_fine((&model_cpu, input_cpu, &cpu), (&model_gpu, input_gpu, &gpu), candidates);
}

/// The official network with the fixtures' weights, and the fixtures' KITTI sample.
fn official_model_and_input(device: &Device) -> Option<(FineI2P, FineInput)> {
    let (weights, sample) =
        (parity_file("weights.safetensors")?, parity_file("sample.safetensors")?);
    let config = FineI2PConfig::new();
    let mut model = config.init(device);
    load_state_dict(&mut model, &weights, true).expect("official weights");
    let node = sample.float::<2>("node", device).unwrap().unsqueeze_dim(0);
    let input = FineInput {
        coarse: CoarseInput {
            img: sample.float::<3>("img", device).unwrap().unsqueeze_dim(0),
            pc: sample.float::<2>("pc", device).unwrap().unsqueeze_dim(0),
            node2proxy: node2proxy(&node, config.coarse.point.num_proxy),
            node,
            pt2node: sample.int::<1>("pt2node", device).unwrap().unsqueeze_dim(0),
        },
        point_xy_float: sample.float::<2>("point_xy_float", device).unwrap().unsqueeze_dim(0),
    };
    Some((model, input))
}

#[test]
#[ignore = "official sizes: minutes on lavapipe; scripts/device-check.sh runs it on GPUs"]
fn official_coarse_and_fine_forward_match_flex() {
    let Some(gpu) = gpu_device() else { return };
    let cpu = Backend::Flex.device().unwrap();
    let Some((model_cpu, input_cpu)) = official_model_and_input(&cpu) else { return };
    let Some((model_gpu, input_gpu)) = official_model_and_input(&gpu) else { return };

    let coarse_cpu = model_cpu.coarse_model.forward(input_cpu.coarse.clone());
    let coarse_gpu = model_gpu.coarse_model.forward(input_gpu.coarse.clone());
    max_rel("coarse img_proxy", coarse_cpu.img_proxy, coarse_gpu.img_proxy);
    max_rel("coarse pt_proxy", coarse_cpu.pt_proxy, coarse_gpu.pt_proxy);
    let [b, ni1, np1] = coarse_cpu.log_assign.dims();
    max_rel("coarse log-OT", coarse_cpu.log_assign.clone(), coarse_gpu.log_assign);

    // flex's coarse scores as the candidates of both, so both match the same sets
    let scores = coarse_cpu.log_assign.exp().narrow(1, 0, ni1 - 1).narrow(2, 0, np1 - 1);
    let scores = scores.into_data();
    let candidates = |device: &Device| {
        let t = Tensor::<3>::from_data(scores.clone(), device);
        assert_eq!(t.dims(), [b, ni1 - 1, np1 - 1]);
        Candidates::GroundTruth { scores_gt: t.clone(), num_map: t }
    };
    let l = compare_fine((&model_cpu, input_cpu, &cpu), (&model_gpu, input_gpu, &gpu), candidates);
    eprintln!("official sizes: {l} candidates");
}
