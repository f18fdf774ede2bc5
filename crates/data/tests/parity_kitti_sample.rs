//! Parity with the reference loader (`KittiDataset.__getitem__`, test mode): the demo npy frame
//! of `sample.safetensors` plus its recorded random draws must reproduce every recorded output.
//!
//! The fixture folder is `$CFI2P_PARITY_DIR`, else `<shared>/fixtures/parity`; the frame is read
//! from `<shared>/data/kitti-odometry-npy`. Every expected value comes from the fixture file.

use cfi2p_data::kitti::{KittiNpyLayout, KittiSampleRef};
use cfi2p_data::process::{centre_crop_offset, process_frame_traced};
use cfi2p_data::{KittiCamera, Mode, ProcessingConfig, RecordedDraws};
use cfi2p_geometry::camera::scaled_size;
use cfi2p_testkit::Fixture;

/// Float geometry computed in float64 from the same float32 inputs: only the summation order
/// of numpy's BLAS dot products can differ (a few ulp of values up to ~100 m).
const F64_GEOMETRY_TOL: f64 = 1e-9;
/// Float32 outputs: the acceptance tolerance of the issue ("exact, or ≤ 1e-5 for floats"),
/// relative to the magnitude for the projections (points near z = 0 project far away).
const F32_TOL: f64 = 1e-5;
/// The resized image may differ by one grey level (OpenCV's vector and scalar paths round
/// differently in its general bilinear case).
const IMAGE_LEVEL_TOL: i32 = 1;

/// Largest |a − b| (or relative to max(1, |b|)), asserting equal lengths.
fn max_diff(name: &str, ours: &[f64], expected: &[f64], relative: bool) -> f64 {
    assert_eq!(ours.len(), expected.len(), "{name}: length");
    ours.iter()
        .zip(expected)
        .map(|(a, b)| {
            let d = (a - b).abs();
            if relative { d / b.abs().max(1.0) } else { d }
        })
        .fold(0.0, f64::max)
}

fn check(name: &str, ours: &[f64], expected: &[f64], tol: f64, relative: bool) {
    let diff = max_diff(name, ours, expected, relative);
    eprintln!("parity {name:<16} max {}diff {diff:.3e}", if relative { "rel " } else { "" });
    assert!(diff <= tol, "{name}: max diff {diff:e} > {tol:e}");
}

/// A `(3, N)` channel-major tensor from `[N, 3]` rows.
fn channel_major<const C: usize>(rows: &[[f64; C]]) -> Vec<f64> {
    (0..C).flat_map(|c| rows.iter().map(move |r| r[c])).collect()
}

fn matrix_values<const R: usize, const C: usize, T: nalgebra::Scalar + Copy + Into<f64>>(
    m: &nalgebra::SMatrix<T, R, C>,
) -> Vec<f64> {
    (0..R).flat_map(|r| (0..C).map(move |c| m[(r, c)].into())).collect()
}

#[test]
fn parity_with_the_reference_loader_sample() {
    let Some(shared_dir) = cfi2p_testkit::shared_dir() else { return };
    let Some(parity_dir) = cfi2p_testkit::parity_dir() else { return };
    let fixture = Fixture::open(&parity_dir, "sample.safetensors");
    let info = fixture.info();
    assert_eq!(info["mode"], "test", "the fixture is a test-mode sample");
    let sequence: u32 = info["seq"].parse().unwrap();
    let frame: usize = info["frame"].parse().unwrap();
    let camera: KittiCamera = info["camera"].parse().unwrap();

    let mut layout = KittiNpyLayout::new(shared_dir.join("data/kitti-odometry-npy"));

    // §1.2: P_key, Tr and their product, exactly.
    let calib = layout.calib(sequence).unwrap().clone();
    for (name, ours) in [
        ("P_key_4x4", calib.camera_offset_matrix(camera)),
        ("Tr_4x4", calib.velodyne_to_cam0_matrix()),
        ("P_Tr", calib.velodyne_to_camera_matrix(camera)),
    ] {
        check(name, &matrix_values(&ours), &fixture.f64s(name).0, 0.0, false);
    }

    let loaded = layout.load(KittiSampleRef { sequence, frame, camera }).unwrap();
    assert_eq!(loaded.points.len() as i64, fixture.i64s("raw_num_points").0[0]);

    // §1.4 step 5: the resized image (the reference's `cv2.resize`, HWC).
    let (resized_hw, _) = fixture.i64s("resized_hw");
    let (width, height) = scaled_size(loaded.image.width, loaded.image.height, 0.5);
    assert_eq!([height as i64, width as i64], [resized_hw[0], resized_hw[1]]);
    let resized = loaded.image.resize_linear(width, height);
    let (expected, shape) = fixture.u8s("img_resized_u8");
    assert_eq!(shape, vec![height, width, 3]);
    let level_diff = resized.data.iter().zip(&expected).map(|(&a, &b)| (a as i32 - b as i32).abs());
    let differing = level_diff.clone().filter(|&d| d > 0).count();
    let worst = level_diff.max().unwrap();
    eprintln!("parity img_resized_u8   max level diff {worst}, {differing} bytes differ");
    assert!(worst <= IMAGE_LEVEL_TOL, "resized image differs by {worst} levels");

    let config = ProcessingConfig::kitti();
    let crop = centre_crop_offset(width, height, config.crop_width, config.crop_height);
    assert_eq!(vec![crop.0 as i64, crop.1 as i64], fixture.i64s("crop_dx_dy").0);

    // The whole of §1.4 with the recorded draws.
    let to_usize = |v: Vec<i64>| v.into_iter().map(|i| i as usize).collect::<Vec<_>>();
    let uniform = fixture.f64s("uniform_draws").0;
    let mut draws = RecordedDraws {
        point_subset: Some(to_usize(fixture.i64s("choice_idx").0)),
        perturbation: Some(uniform.clone().try_into().unwrap()),
        node_subset: Some(to_usize(fixture.i64s("node_subset_idx").0)),
        fps_start: Some(fixture.i64s("fps_start").0[0] as usize),
        ..Default::default()
    };
    let (sample, trace) = process_frame_traced(&loaded, &config, Mode::Eval, &mut draws).unwrap();

    assert_eq!(trace.point_indices, to_usize(fixture.i64s("choice_idx").0));
    check(
        "pc_cam_f64",
        &channel_major(&trace.points_camera),
        &fixture.f64s("pc_cam_f64").0,
        F64_GEOMETRY_TOL,
        false,
    );

    // The K chain, exactly (float32 arithmetic as the reference).
    for (name, ours) in [
        ("K_full", trace.intrinsics.full),
        ("K_half", trace.intrinsics.resized),
        ("K_crop", trace.intrinsics.cropped),
        ("K", sample.intrinsics_f32),
    ] {
        check(name, &matrix_values(&ours), &fixture.f64s(name).0, 0.0, false);
    }

    // Crop and network image: the crop is exact given the resized image.
    let (crop_expected, _) = fixture.u8s("img_crop_u8");
    let crop_ours = resized.crop(crop.0, crop.1, config.crop_width, config.crop_height).unwrap();
    let crop_worst = crop_ours
        .data
        .iter()
        .zip(&crop_expected)
        .map(|(&a, &b)| (a as i32 - b as i32).abs())
        .max()
        .unwrap();
    assert!(crop_worst <= IMAGE_LEVEL_TOL);
    let img: Vec<f64> = sample.img.iter().map(|&v| v as f64).collect();
    check("img", &img, &fixture.f64s("img").0, IMAGE_LEVEL_TOL as f64 / 255.0 + 1e-7, false);

    // Projection and mask (step 9).
    let (mask, _) = fixture.u8s("pc_mask");
    let ours_mask: Vec<u8> = sample.pcd_masks.iter().map(|&m| m as u8).collect();
    assert_eq!(
        ours_mask.iter().map(|&m| m as usize).sum::<usize>(),
        mask.iter().map(|&m| m as usize).sum::<usize>()
    );
    assert_eq!(ours_mask, mask, "pc_mask");
    let (point_xy, _) = fixture.i64s("point_xy");
    let ours_xy: Vec<i64> =
        (0..2).flat_map(|c| sample.pcd_pixels.iter().map(move |p| p[c])).collect();
    assert_eq!(ours_xy, point_xy, "point_xy");
    let ours_xy_float: Vec<f64> =
        (0..2).flat_map(|c| sample.pcd_pixels_float.iter().map(move |p| p[c] as f64)).collect();
    check("point_xy_float", &ours_xy_float, &fixture.f64s("point_xy_float").0, F32_TOL, true);
    let depths: Vec<f64> = sample.pcd_depths.iter().map(|&z| z as f64).collect();
    check("point_z", &depths, &fixture.f64s("point_z").0, F32_TOL, false);

    // Perturbation and pose (steps 10–11).
    assert_eq!(sample.perturbation.draws.to_vec(), uniform);
    check(
        "P_rand",
        &matrix_values(&sample.perturbation.camera_to_perturbed_f32),
        &fixture.f64s("P_rand").0,
        0.0,
        false,
    );
    check("P", &matrix_values(&sample.gt_pose_f32), &fixture.f64s("P").0, F32_TOL, false);
    let points: Vec<[f64; 3]> = sample.pcd_points.iter().map(|p| p.map(f64::from)).collect();
    check("pc", &channel_major(&points), &fixture.f64s("pc").0, F32_TOL, false);

    // Nodes in FPS order and point → node (steps 12–13).
    assert_eq!(trace.fps_order, to_usize(fixture.i64s("fps_idx").0), "fps_idx");
    check(
        "node_f64",
        &channel_major(&trace.nodes_f64),
        &fixture.f64s("node_f64").0,
        F64_GEOMETRY_TOL,
        false,
    );
    let nodes: Vec<[f64; 3]> = sample.pcd_nodes.iter().map(|p| p.map(f64::from)).collect();
    check("node", &channel_major(&nodes), &fixture.f64s("node").0, F32_TOL, false);
    let pt2node: Vec<i64> = sample.pcd_node_indices.iter().map(|&i| i as i64).collect();
    let (expected_pt2node, _) = fixture.i64s("pt2node");
    let mismatched = pt2node.iter().zip(&expected_pt2node).filter(|(a, b)| a != b).count();
    eprintln!("parity pt2node          {mismatched} of {} differ", pt2node.len());
    assert_eq!(mismatched, 0, "pt2node");
}

/// The node → proxy map the reference computes inside its network (`coarse.safetensors`
/// `node2proxy`) from the sample's nodes: the data crate computes it once per sample for the
/// targets and the model.
#[test]
fn node_to_proxy_is_the_reference_map() {
    let Some(parity_dir) = cfi2p_testkit::parity_dir() else { return };
    let sample = Fixture::open(&parity_dir, "sample.safetensors");
    let coarse = Fixture::open(&parity_dir, "coarse.safetensors");
    let (node, shape) = sample.f32s("node"); // [3, M]
    let m = shape[1];
    let nodes: Vec<[f32; 3]> = (0..m).map(|j| [node[j], node[m + j], node[2 * m + j]]).collect();
    let (expected, _) = coarse.i64s("node2proxy");
    let num_proxy = coarse.shape("point_proxy_final")[0];
    let ours: Vec<i64> =
        cfi2p_data::sampling::node_to_proxy(&nodes, num_proxy).into_iter().map(i64::from).collect();
    assert_eq!(ours, expected);
}
