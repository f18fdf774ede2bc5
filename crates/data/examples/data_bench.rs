//! Per-stage times of the reference processing for one raw KITTI frame, on one core.
//!
//! `cargo run --release -p cfi2p-data --example data_bench -- --root <dataset> [--sequence 4]
//! [--frame 0] [--repeat 10]`, where `<dataset>` holds `sequences/` (the official layout).

use std::time::{Duration, Instant};

use cfi2p_data::kitti::KittiSampleRef;
use cfi2p_data::kitti_raw::{
    KittiRawLayout, REFERENCE_VOXEL_SIZE, read_velodyne_bin, voxel_down_sample,
};
use cfi2p_data::perturb::ReferencePerturbation;
use cfi2p_data::process::{IntrinsicsChain, centre_crop_offset, project_points, transform_points};
use cfi2p_data::sampling::{farthest_point_sampling, nearest_node_indices, resample_indices};
use cfi2p_data::{
    DataError, KittiCamera, Mode, ProcessingConfig, RgbImage, SampleDraws, SeededDraws,
    process_frame,
};
use cfi2p_geometry::camera::scaled_size;
use clap::Parser;

#[derive(Debug, Parser)]
#[command(about = "Per-stage times of the cfi2p data pipeline for one KITTI frame (one core)")]
struct Args {
    /// KITTI Odometry root (holding `sequences/`).
    #[arg(long)]
    root: std::path::PathBuf,
    #[arg(long, default_value_t = 4)]
    sequence: u32,
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// Repetitions; the fastest is reported.
    #[arg(long, default_value_t = 10)]
    repeat: usize,
}

fn main() {
    if let Err(error) = run() {
        eprintln!("Error: {error}");
        std::process::exit(1);
    }
}

/// The fastest run: on a shared machine the minimum is the least disturbed estimate.
fn best(times: Vec<Duration>) -> Duration {
    times.into_iter().min().unwrap_or_default()
}

fn run() -> Result<(), DataError> {
    let args = Args::parse();
    // One core: the timing the issue asks for, and no rayon workers anywhere.
    rayon::ThreadPoolBuilder::new().num_threads(1).build_global().ok();
    let mut layout = KittiRawLayout::new(&args.root);
    let sample =
        KittiSampleRef { sequence: args.sequence, frame: args.frame, camera: KittiCamera::P2 };
    let calib = layout.calib(args.sequence)?.clone();
    let to_camera = calib.velodyne_to_camera(KittiCamera::P2)?;
    let config = ProcessingConfig::kitti();
    let repeat = args.repeat.max(1);

    let mut stages: Vec<(&str, Vec<Duration>)> = Vec::new();
    let time = |name: &'static str, stages: &mut Vec<(&str, Vec<Duration>)>, start: Instant| {
        let elapsed = start.elapsed();
        match stages.iter_mut().find(|(n, _)| *n == name) {
            Some((_, v)) => v.push(elapsed),
            None => stages.push((name, vec![elapsed])),
        }
    };
    let mut total_after_decode = Vec::new();
    for iteration in 0..repeat {
        let mut draws = SeededDraws::new(iteration as u64);
        let t = Instant::now();
        let image = RgbImage::load(layout.image_path(sample))?;
        let scan = read_velodyne_bin(&layout.scan_path(args.sequence, args.frame))?;
        time("decode (PNG + .bin)", &mut stages, t);

        let after_decode = Instant::now();
        let t = Instant::now();
        let voxels = voxel_down_sample(&scan, REFERENCE_VOXEL_SIZE);
        time("voxelise 0.1 m", &mut stages, t);

        let t = Instant::now();
        let indices = resample_indices(voxels.points.len(), config.num_points, |m, n| {
            draws.point_subset(m, n)
        })?;
        let picked: Vec<[f32; 3]> = indices.iter().map(|&i| voxels.points[i]).collect();
        let points_camera = transform_points(&picked, &to_camera);
        time("resample + to camera", &mut stages, t);

        let t = Instant::now();
        let (w, h) = scaled_size(image.width, image.height, config.resize_scale);
        let resized = image.resize_linear(w, h);
        let crop = centre_crop_offset(w, h, config.crop_width, config.crop_height);
        let img =
            resized.crop(crop.0, crop.1, config.crop_width, config.crop_height).expect("fits");
        let _input = img.to_chw_f32();
        time("resize ×0.5 + crop", &mut stages, t);

        let t = Instant::now();
        let chain = IntrinsicsChain::new(calib.intrinsics_f32(KittiCamera::P2), 0.5, crop, 0.25);
        let (gw, gh) = config.grid_size();
        let _projection = project_points(&points_camera, &chain.grid, gw, gh);
        let perturbation =
            ReferencePerturbation::from_draws(draws.perturbation(&config.perturbation)?);
        let perturbed: Vec<[f64; 3]> =
            points_camera.iter().map(|p| perturbation.apply(p)).collect();
        time("project + perturb", &mut stages, t);

        let t = Instant::now();
        let subset = draws.node_subset(perturbed.len(), config.node_candidates)?;
        let candidates: Vec<[f64; 3]> = subset.iter().map(|&i| perturbed[i]).collect();
        let order = farthest_point_sampling(&candidates, config.num_nodes, 0);
        let nodes: Vec<[f64; 3]> = order.iter().map(|&i| candidates[i]).collect();
        time("FPS 1280 of 10240", &mut stages, t);

        let t = Instant::now();
        let _assigned = nearest_node_indices(&perturbed, &nodes);
        time("1-NN point → node", &mut stages, t);
        total_after_decode.push(after_decode.elapsed());
    }

    // The library's own entry point, for comparison (voxelising included, decoding excluded).
    let frame = layout.load(sample)?;
    let mut whole = Vec::new();
    for iteration in 0..repeat {
        let t = Instant::now();
        process_frame(&frame, &config, Mode::Eval, &mut SeededDraws::new(iteration as u64))?;
        whole.push(t.elapsed());
    }

    println!(
        "KITTI seq {:02} frame {:06} (P2), {} raw points, best of {repeat} runs, 1 core",
        args.sequence,
        args.frame,
        read_velodyne_bin(&layout.scan_path(args.sequence, args.frame))?.points.len()
    );
    println!("| stage | ms |");
    println!("|---|---:|");
    for (name, times) in stages {
        println!("| {name} | {:.2} |", best(times).as_secs_f64() * 1e3);
    }
    println!(
        "| **everything after decoding** | **{:.2}** |",
        best(total_after_decode).as_secs_f64() * 1e3
    );
    println!("| `process_frame` (after voxelising) | {:.2} |", best(whole).as_secs_f64() * 1e3);
    Ok(())
}
