//! Raw KITTI Odometry, sequence 04 of `<shared>/data/kitti-odometry` (frames 0–15): the
//! official layout read natively, checked against the facts of the data README.

use cfi2p_data::kitti::{KittiSampleRef, KittiSplits, Split};
use cfi2p_data::kitti_raw::{KittiRawLayout, voxel_down_sample};
use cfi2p_data::process::transform_points;
use cfi2p_data::{KittiCamera, Mode, ProcessingConfig, SeededDraws, process_frame};
use cfi2p_geometry::Rigid3;
use cfi2p_geometry::frames::{Camera, Lidar, World};
use kiddo::{ImmutableKdTree, SquaredEuclidean};

const SEQUENCE: u32 = 4;

/// The acceptance band for the share of a full scan inside image_2 (README: ~16 %).
const IN_IMAGE_SHARE: std::ops::RangeInclusive<f64> = 0.12..=0.20;
/// Consecutive scans aligned with the GT poses: nearest-neighbour median below 0.1 m.
const ALIGNED_MEDIAN_MAX_M: f64 = 0.1;

fn layout() -> Option<KittiRawLayout> {
    let dir = cfi2p_testkit::shared_dir()?;
    Some(KittiRawLayout::new(dir.join("data/kitti-odometry")))
}

#[test]
fn a_sixth_of_a_full_scan_projects_into_image_2() {
    let Some(mut layout) = layout() else { return };
    let calib = layout.calib(SEQUENCE).unwrap().clone();
    let k = calib.intrinsics(KittiCamera::P2).unwrap();
    // README fact: P2 fx = fy = 707.0912, cx = 601.8873, cy = 183.1104 (float32 as parsed).
    assert_eq!(
        (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32),
        (707.0912, 707.0912, 601.8873, 183.1104)
    );
    let to_camera = calib.velodyne_to_camera(KittiCamera::P2).unwrap();
    let image = cfi2p_data::RgbImage::load(layout.image_path(KittiSampleRef {
        sequence: SEQUENCE,
        frame: 0,
        camera: KittiCamera::P2,
    }))
    .unwrap();
    assert_eq!((image.width, image.height), (1226, 370));
    for frame in [0, 7, 15] {
        let scan = layout.scan(SEQUENCE, frame).unwrap();
        let camera_points = transform_points(&scan.points, &to_camera);
        let inside = camera_points
            .iter()
            .filter(|p| {
                let Some(uv) = k.project_in_front(&nalgebra::Point3::from(**p)) else {
                    return false;
                };
                uv.x >= 0.0
                    && uv.x < image.width as f64
                    && uv.y >= 0.0
                    && uv.y < image.height as f64
            })
            .count();
        let share = inside as f64 / scan.points.len() as f64;
        eprintln!(
            "frame {frame}: {inside} of {} points in image_2 ({:.1} %)",
            scan.points.len(),
            100.0 * share
        );
        assert!(IN_IMAGE_SHARE.contains(&share), "frame {frame}: share {share}");
    }
}

/// Points more than ~0.4 m above the road (the Velodyne sits 1.73 m above it): the road's ring
/// pattern repeats under any forward shift on this straight highway, so it cannot test poses.
const ABOVE_ROAD_Z_M: f32 = -1.3;
/// The HDL-64's ~0.4° between beams spaces its rings 0.17 m apart at 25 m, so beyond that the
/// reference scan's own sampling, not the alignment, dominates the nearest-neighbour gaps.
const MAX_RANGE_M: f32 = 25.0;
/// A wrong pose (the previous frame's) must be clearly worse, so the check can fail.
const MISALIGNED_MEDIAN_MIN_M: f64 = 0.3;

#[test]
fn consecutive_scans_align_through_the_poses() {
    let Some(mut layout) = layout() else { return };
    let poses = layout.poses(SEQUENCE).unwrap().expect("poses/04.txt");
    assert_eq!(poses.len(), 271);
    // Velodyne → cam0 (`Tr`), then cam0(i) → cam0(0).
    let tr = layout.calib(SEQUENCE).unwrap().velodyne_to_cam0_matrix();
    let velo_to_cam0: Rigid3<Lidar, Camera> =
        cfi2p_data::process::rigid_from_matrix_as_is(&tr).unwrap();
    let lidar_to_world = |frame: usize| -> Rigid3<Lidar, World> { poses[frame] * velo_to_cam0 };
    let median_gap = |reference: &[[f64; 3]], points: &[[f32; 3]], pose: Rigid3<Lidar, World>| {
        let structure: Vec<[f32; 3]> = points
            .iter()
            .filter(|p| p[2] > ABOVE_ROAD_Z_M && p[0].hypot(p[1]) < MAX_RANGE_M)
            .copied()
            .collect();
        let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(reference).unwrap();
        let mut distances: Vec<f64> = transform_points(&structure, &pose)
            .iter()
            .map(|p| tree.query(p).nearest_one::<SquaredEuclidean<f64>>().execute().distance.sqrt())
            .collect();
        distances.sort_by(f64::total_cmp);
        (distances[distances.len() / 2], distances.len())
    };
    for frame in [0, 9, 14] {
        let reference =
            transform_points(&layout.scan(SEQUENCE, frame).unwrap().points, &lidar_to_world(frame));
        let next = voxel_down_sample(&layout.scan(SEQUENCE, frame + 1).unwrap(), 0.1);
        let (median, count) = median_gap(&reference, &next.points, lidar_to_world(frame + 1));
        let (wrong, _) = median_gap(&reference, &next.points, lidar_to_world(frame));
        eprintln!(
            "frames {frame}→{}: NN median {median:.4} m ({count} points; {wrong:.3} m with the wrong pose)",
            frame + 1
        );
        assert!(median < ALIGNED_MEDIAN_MAX_M, "median {median}");
        assert!(wrong > MISALIGNED_MEDIAN_MIN_M, "wrong-pose median {wrong}");
    }
}

#[test]
fn raw_frames_go_through_the_reference_processing() {
    let Some(layout) = layout() else { return };
    let splits = KittiSplits { test: vec![SEQUENCE], ..KittiSplits::default() };
    let samples = splits.samples(Split::Test, |s| layout.num_frames(s)).unwrap();
    assert_eq!(samples.len(), 2 * 16);
    let frame = layout.load(samples[1]).unwrap();
    assert_eq!(frame.id.camera, "P3");
    // 0.1 m voxels keep roughly half of a ~124k-point scan (the npy demo frames hold 65–70k).
    let raw = layout.scan(SEQUENCE, 0).unwrap().points.len();
    assert!(
        frame.points.len() < raw * 3 / 4 && frame.points.len() > raw / 4,
        "{} of {raw}",
        frame.points.len()
    );
    let sample =
        process_frame(&frame, &ProcessingConfig::kitti(), Mode::Eval, &mut SeededDraws::new(0))
            .unwrap();
    assert_eq!(sample.img.len(), 3 * 160 * 512);
    assert_eq!(sample.num_points(), 40960);
    let in_picture = sample.num_in_picture();
    eprintln!("seq 04 frame 0 P3: {in_picture} of 40960 in the picture");
    // The 160×512 crop of the ×0.5 image keeps most of the picture: several thousand points.
    assert!((2000..12000).contains(&in_picture), "{in_picture}");
}

#[test]
fn optional_normals_point_up_on_the_road() {
    let Some(layout) = layout() else { return };
    let cloud = layout.preprocessed_cloud(SEQUENCE, 0, true).unwrap();
    assert_eq!(cloud.points.len(), cloud.normals.len());
    assert!(
        cloud.normals.iter().all(|n| n[2] >= 0.0
            && ((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() - 1.0).abs() < 1e-5)
    );
    // Road points (the Velodyne is 1.73 m up) within 15 m: normals close to +z.
    let mut road: Vec<f32> = cloud
        .points
        .iter()
        .zip(&cloud.normals)
        .filter(|(p, _)| p[2] < -1.5 && p[0].hypot(p[1]) < 15.0)
        .map(|(_, n)| n[2])
        .collect();
    road.sort_by(f32::total_cmp);
    assert!(
        road.len() > 1000 && road[road.len() / 2] > 0.98,
        "{} road points, median n_z {}",
        road.len(),
        road[road.len() / 2]
    );
    // Without normals the slots are zero.
    assert!(
        layout
            .preprocessed_cloud(SEQUENCE, 0, false)
            .unwrap()
            .normals
            .iter()
            .all(|n| *n == [0.0; 3])
    );
}

/// A temporary folder removed when dropped.
struct TempDir(std::path::PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("cfi2p-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn write_f32_records(path: &std::path::Path, records: &[[f32; 4]]) {
    let bytes: Vec<u8> = records.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_float64_scan_is_an_out_of_range_error_not_a_hang() {
    let Some(layout) = layout() else { return };
    use cfi2p_data::kitti_raw::read_velodyne_bin;
    // the numpy mistake: the real scan saved as float64 (32-byte records, read as two f32 ones)
    let source = layout.scan_path(SEQUENCE, 0);
    let values: Vec<f64> = std::fs::read(&source)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f64::from(f32::from_le_bytes(b.try_into().unwrap())))
        .collect();
    let tmp = TempDir::new("float64-bin");
    let path = tmp.0.join("000000.bin");
    std::fs::write(&path, values.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())
        .unwrap();
    let error = read_velodyne_bin(&path).unwrap_err();
    assert!(matches!(error, cfi2p_data::DataError::PointOutOfRange { .. }), "{error}");
    let message = error.to_string();
    assert!(message.contains("000000.bin") && message.contains("1000 m"), "{message}");
}

/// A bound for a call that used to loop for hours: far above its real cost (milliseconds),
/// far below a hang.
const HANG_BOUND: std::time::Duration = std::time::Duration::from_secs(60);

#[test]
fn points_hundreds_of_kilometres_away_are_an_error_and_voxelling_stays_bounded() {
    use cfi2p_data::kitti_raw::{VelodyneScan, read_velodyne_bin};
    let tmp = TempDir::new("far-points");
    let path = tmp.0.join("far.bin");
    write_f32_records(&path, &[[250_000.0, 0.0, 0.0, 0.1], [300_000.0, 0.0, 0.0, 0.2]]);
    let error = read_velodyne_bin(&path).unwrap_err();
    assert!(matches!(error, cfi2p_data::DataError::PointOutOfRange { index: 0, .. }), "{error}");
    // Called directly with 1 mm voxels, x indices saturate beyond 2^21 mm ≈ 2.1 km: the 100
    // points at 2200, 2210, …, 3190 m share one voxel whose centroid (2695 m) is 5 m from its
    // nearest point. Unbounded, that is a search reach of 5000 voxels: (2·5000 + 1)³ cells.
    let mut points = vec![[0.0f32, 0.0, 0.0]];
    points.extend((0..100).map(|i| [2200.0 + 10.0 * i as f32, 0.0, 0.0]));
    let scan = VelodyneScan { reflectance: vec![0.5; points.len()], points };
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(voxel_down_sample(&scan, 1e-3));
    });
    let voxelled = rx.recv_timeout(HANG_BOUND).expect("voxel_down_sample hangs");
    assert_eq!(voxelled.points.len(), 2, "the origin's voxel and the saturated one");
    assert_eq!(voxelled.points[0], [0.0, 0.0, 0.0]);
    assert_eq!(voxelled.points[1], [2695.0, 0.0, 0.0]);
}

#[test]
fn a_cloud_of_one_distinct_point_is_an_error() {
    let Some(layout) = layout() else { return };
    let splits = KittiSplits { test: vec![SEQUENCE], ..KittiSplits::default() };
    let samples = splits.samples(Split::Test, |s| layout.num_frames(s)).unwrap();
    let mut frame = layout.load(samples[0]).unwrap();
    frame.points = vec![[5.0, 1.0, 0.5]];
    let error =
        process_frame(&frame, &ProcessingConfig::kitti(), Mode::Eval, &mut SeededDraws::new(0))
            .unwrap_err();
    let message = error.to_string();
    assert!(message.contains("000000.bin") && message.contains("1 distinct points"), "{message}");
}

#[test]
fn an_image_twice_the_calibrated_size_is_an_error() {
    let Some(layout) = layout() else { return };
    let splits = KittiSplits { test: vec![SEQUENCE], ..KittiSplits::default() };
    let samples = splits.samples(Split::Test, |s| layout.num_frames(s)).unwrap();
    let mut frame = layout.load(samples[0]).unwrap();
    let (w, h) = (frame.image.width, frame.image.height);
    frame.image = frame.image.resize_linear(2 * w, 2 * h);
    let error =
        process_frame(&frame, &ProcessingConfig::kitti(), Mode::Eval, &mut SeededDraws::new(0))
            .unwrap_err();
    assert!(matches!(error, cfi2p_data::DataError::ImageCalibrationMismatch { .. }), "{error}");
    let message = error.to_string();
    let size = format!("{}×{}", 2 * w, 2 * h);
    assert!(message.contains("000000.png") && message.contains(&size), "{message}");
}
