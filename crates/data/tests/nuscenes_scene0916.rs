//! nuScenes v1.0-mini scene-0916 (`<shared>/data/nuscenes-mini`): devkit tables, the
//! keyframes-only fallback (its sweeps are absent), projections into CAM_FRONT.

use cfi2p_data::nuscenes::{
    Accumulation, AccumulationUsed, NuScenesConfig, NuScenesDevkit, NuScenesSampleRef,
    nuscenes_processing, read_pcd_bin,
};
use cfi2p_data::process::transform_points;
use cfi2p_data::{DataError, Mode, RgbImage, SeededDraws, process_frame};
use cfi2p_geometry::PinholeCamera;

const SCENE: &str = "scene-0916";
/// The band for the share of a LIDAR_TOP sweep inside CAM_FRONT (README: 7–14 %).
const IN_IMAGE_SHARE: std::ops::RangeInclusive<f64> = 0.05..=0.20;

fn devkit() -> Option<NuScenesDevkit> {
    let dir = cfi2p_testkit::shared_dir()?;
    Some(NuScenesDevkit::open(dir.join("data/nuscenes-mini"), "v1.0-mini").unwrap())
}

fn keyframes(devkit: &NuScenesDevkit) -> Vec<NuScenesSampleRef> {
    devkit.samples(&[SCENE.to_string()]).unwrap()
}

#[test]
fn tables_link_up_into_41_keyframes() {
    let Some(devkit) = devkit() else { return };
    assert_eq!(devkit.scene_names(), vec![SCENE]);
    let samples = keyframes(&devkit);
    assert_eq!(samples.len(), 41);
    for (i, s) in samples.iter().enumerate() {
        assert_eq!(s.index, i);
        assert_eq!(devkit.channel(&s.lidar_token).unwrap(), "LIDAR_TOP");
        assert_eq!(devkit.channel(&s.camera_token).unwrap(), "CAM_FRONT");
        assert!(devkit.data_path(&s.lidar_token).unwrap().is_file());
        assert!(devkit.data_path(&s.camera_token).unwrap().is_file());
        // Camera and LiDAR keyframes of a sample are taken within a sweep period of each other.
        let dt =
            devkit.timestamp(&s.lidar_token).unwrap() - devkit.timestamp(&s.camera_token).unwrap();
        assert!(dt.abs() < 50_000, "{dt} µs");
    }
    let error = devkit.samples(&["scene-0001".to_string()]).unwrap_err();
    assert!(error.to_string().contains("scene-0001"), "{error}");
}

#[test]
fn a_sweep_projects_into_cam_front() {
    let Some(devkit) = devkit() else { return };
    for sample in keyframes(&devkit).iter().step_by(10) {
        let scan = read_pcd_bin(&devkit.data_path(&sample.lidar_token).unwrap()).unwrap();
        let to_camera = devkit.lidar_to_camera(&sample.lidar_token, &sample.camera_token).unwrap();
        let k =
            PinholeCamera::from_matrix(&devkit.camera_intrinsics(&sample.camera_token).unwrap())
                .unwrap();
        let image = RgbImage::load(devkit.data_path(&sample.camera_token).unwrap()).unwrap();
        assert_eq!((image.width, image.height), (1600, 900));
        let inside = transform_points(&scan.points, &to_camera)
            .iter()
            .filter_map(|p| k.project_in_front(&nalgebra::Point3::from(*p)))
            .filter(|uv| uv.x >= 0.0 && uv.x < 1600.0 && uv.y >= 0.0 && uv.y < 900.0)
            .count();
        let share = inside as f64 / scan.points.len() as f64;
        eprintln!(
            "keyframe {}: {inside} of {} in CAM_FRONT ({:.1} %)",
            sample.index,
            scan.points.len(),
            100.0 * share
        );
        assert!(IN_IMAGE_SHARE.contains(&share), "keyframe {}: {share}", sample.index);
    }
}

#[test]
fn keyframes_fallback_is_used_and_reported() {
    let Some(devkit) = devkit() else { return };
    let samples = keyframes(&devkit);
    let config = NuScenesConfig::default();
    assert_eq!(config.accumulation, Accumulation::SweepsOrKeyframes);
    let first = devkit.load(&samples[0], &config).unwrap();
    assert_eq!(first.accumulation, AccumulationUsed::Keyframes(1)); // no previous keyframe
    let middle = devkit.load(&samples[20], &config).unwrap();
    assert_eq!(middle.accumulation, AccumulationUsed::Keyframes(2));
    let single = devkit
        .load(
            &samples[20],
            &NuScenesConfig { accumulation: Accumulation::Single, ..config.clone() },
        )
        .unwrap();
    assert_eq!(single.accumulation, AccumulationUsed::Single);
    assert!(middle.frame.points.len() > single.frame.points.len());
    // No ego-vehicle points survive.
    assert!(middle.frame.points.iter().all(|p| !(p[0].abs() < 0.8 && p[1].abs() < 2.7)));

    let frame = &middle.frame;
    assert_eq!((frame.image.width, frame.image.height), (320, 160));
    let sample =
        process_frame(frame, &nuscenes_processing(), Mode::Eval, &mut SeededDraws::new(0)).unwrap();
    assert_eq!((sample.grid_width, sample.grid_height), (80, 40));
    let in_picture = sample.num_in_picture();
    eprintln!("keyframe 20 (3 keyframes): {in_picture} of 40960 points in the 320×160 picture");
    assert!((1000..15000).contains(&in_picture), "{in_picture}");
}

#[test]
fn a_row_pointing_at_a_missing_file_names_the_token() {
    let Some(devkit) = devkit() else { return };
    let mut sample = keyframes(&devkit)[5].clone();
    // A sweep row: listed in sample_data.json, its file absent from this copy.
    let sweep = "cb347e9fdfee44debab4006b8cd607ed";
    assert!(!devkit.data_path(sweep).unwrap().exists());
    sample.lidar_token = sweep.to_string();
    let error = devkit.load(&sample, &NuScenesConfig::default()).unwrap_err();
    assert!(matches!(error, DataError::MissingFile { .. }));
    let message = error.to_string();
    assert!(
        message.contains(sweep) && message.contains("LIDAR_TOP__1538984233697134"),
        "{message}"
    );
}

#[test]
fn screening_counts_rejections_and_the_fallback() {
    use cfi2p_data::dataset::{NuScenesDataset, NuScenesSplits};
    use cfi2p_data::kitti::Split;
    let Some(devkit) = devkit() else { return };
    let splits = NuScenesSplits { test: vec![SCENE.into()], ..NuScenesSplits::default() };
    let mut dataset = NuScenesDataset::open(
        devkit,
        &splits,
        Split::Test,
        nuscenes_processing(),
        NuScenesConfig::default(),
        0,
    )
    .unwrap();
    // Every 4th keyframe keeps the test short; the threshold is set where this scene splits.
    let keep: Vec<usize> = (0..dataset.len()).step_by(4).collect();
    let counts: Vec<usize> = keep
        .iter()
        .map(|&i| {
            dataset.min_in_picture = 0;
            dataset.get(i, 0).unwrap().num_in_picture()
        })
        .collect();
    let mut sorted = counts.clone();
    sorted.sort();
    let threshold = sorted[sorted.len() / 2];
    dataset.min_in_picture = threshold;
    let error =
        dataset.get(keep[counts.iter().position(|&c| c == threshold).unwrap()], 0).unwrap_err();
    assert!(matches!(error, DataError::Rejected { .. }), "{error}");
    let summary = dataset.screen().unwrap();
    eprintln!("{summary}");
    assert_eq!(summary.kept + summary.rejected.values().sum::<usize>(), 41);
    assert!(summary.kept > 0 && !summary.rejected.is_empty());
    assert_eq!(summary.accumulation.values().sum::<usize>(), summary.kept);
    assert!(summary.accumulation.keys().all(|k| k.starts_with("keyframes")));
    assert_eq!(dataset.len(), summary.kept);
}

#[test]
fn unknown_scene_in_a_split_is_an_error() {
    use cfi2p_data::dataset::{NuScenesDataset, NuScenesSplits};
    use cfi2p_data::kitti::Split;
    let Some(devkit) = devkit() else { return };
    let splits = NuScenesSplits { train: vec!["scene-9999".into()], ..NuScenesSplits::default() };
    let error = NuScenesDataset::open(
        devkit,
        &splits,
        Split::Train,
        nuscenes_processing(),
        NuScenesConfig::default(),
        0,
    )
    .unwrap_err();
    assert!(error.to_string().contains("scene-9999"));
}

#[test]
fn sweeps_are_accumulated_when_their_files_exist() {
    let Some(shared_dir) = cfi2p_testkit::shared_dir() else { return };
    let Some(devkit) = devkit() else { return };
    let sample = keyframes(&devkit)[20].clone();
    // A temporary devkit copy whose sweep files exist: each sweep the loader reads is a copy of
    // the keyframe scan (its own ego pose still moves it into the keyframe's frame).
    let root = std::env::temp_dir().join(format!("cfi2p-sweeps-{}", std::process::id()));
    let source = shared_dir.join("data/nuscenes-mini");
    std::fs::create_dir_all(root.join("v1.0-mini")).unwrap();
    for entry in std::fs::read_dir(source.join("v1.0-mini")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), root.join("v1.0-mini").join(entry.file_name())).unwrap();
    }
    let keyframe_bin = devkit.data_path(&sample.lidar_token).unwrap();
    for token in [&sample.lidar_token, &sample.camera_token] {
        let from = devkit.data_path(token).unwrap();
        let to = root.join(from.strip_prefix(&source).unwrap());
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(&from, &to).unwrap();
    }
    let sweeps_dir = root.join("sweeps/LIDAR_TOP");
    std::fs::create_dir_all(&sweeps_dir).unwrap();
    let listed: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(source.join("v1.0-mini/sample_data.json")).unwrap(),
    )
    .unwrap();
    for row in listed.as_array().unwrap() {
        let name = row["filename"].as_str().unwrap();
        if name.starts_with("sweeps/LIDAR_TOP/") {
            std::fs::copy(&keyframe_bin, root.join(name)).unwrap();
        }
    }
    let copy = NuScenesDevkit::open(&root, "v1.0-mini").unwrap();
    let config = NuScenesConfig::default();
    let loaded = copy.load(&sample, &config).unwrap();
    assert_eq!(loaded.accumulation, AccumulationUsed::Sweeps(6), "3 each way, every 4th");
    let single = copy
        .load(&sample, &NuScenesConfig { accumulation: Accumulation::Single, ..config })
        .unwrap();
    assert!(loaded.frame.points.len() > single.frame.points.len());
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn keyframe_ranges_split_a_scene_by_time() {
    use cfi2p_data::dataset::{NuScenesDataset, NuScenesSplits};
    use cfi2p_data::kitti::Split;
    let Some(devkit) = devkit() else { return };
    let splits = NuScenesSplits {
        train: vec![SCENE.into()],
        test: vec![SCENE.into()],
        train_keyframe_range: Some([0, 30]),
        test_keyframe_range: Some([30, 41]),
        ..NuScenesSplits::default()
    };
    let open = |splits: &NuScenesSplits, split| {
        NuScenesDataset::open(
            devkit.clone(),
            splits,
            split,
            nuscenes_processing(),
            NuScenesConfig::default(),
            0,
        )
    };
    let train = open(&splits, Split::Train).unwrap();
    let test = open(&splits, Split::Test).unwrap();
    let indices = |d: &NuScenesDataset| d.samples().iter().map(|s| s.index).collect::<Vec<_>>();
    assert_eq!(indices(&train), (0..30).collect::<Vec<_>>());
    assert_eq!(indices(&test), (30..41).collect::<Vec<_>>());
    // the test keyframes come after every training keyframe
    assert!(train.samples().iter().all(|s| s.scene == SCENE));
    let past = NuScenesSplits { test_keyframe_range: Some([30, 42]), ..splits.clone() };
    let error = open(&past, Split::Test).unwrap_err().to_string();
    assert!(error.contains(SCENE) && error.contains("41 keyframes"), "{error}");
    let empty = NuScenesSplits { train_keyframe_range: Some([3, 3]), ..splits };
    assert!(open(&empty, Split::Train).unwrap_err().to_string().contains("empty"));
}

/// A copy of the tables with one edit to `sample.json`, opened as a devkit.
fn open_with_edited_samples(
    name: &str,
    edit: impl FnOnce(&mut Vec<serde_json::Value>),
) -> Option<Result<NuScenesDevkit, DataError>> {
    let shared_dir = cfi2p_testkit::shared_dir()?;
    let source = shared_dir.join("data/nuscenes-mini/v1.0-mini");
    let root = std::env::temp_dir().join(format!("cfi2p-{name}-{}", std::process::id()));
    std::fs::create_dir_all(root.join("v1.0-mini")).unwrap();
    for entry in std::fs::read_dir(&source).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), root.join("v1.0-mini").join(entry.file_name())).unwrap();
    }
    let path = root.join("v1.0-mini/sample.json");
    let mut rows: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut rows);
    std::fs::write(&path, serde_json::to_string(&rows).unwrap()).unwrap();
    let opened = NuScenesDevkit::open(&root, "v1.0-mini");
    std::fs::remove_dir_all(&root).unwrap();
    Some(opened)
}

#[test]
fn dangling_sample_next_and_prev_are_errors_naming_the_table_row_and_field() {
    for field in ["next", "prev"] {
        let mut edited_row = String::new();
        let Some(opened) = open_with_edited_samples(&format!("dangling-{field}"), |rows| {
            // a row in the middle of the chain: both links are set
            let row = rows
                .iter_mut()
                .find(|r| r["next"] != "" && r["prev"] != "")
                .expect("a row with both links");
            edited_row = row["token"].as_str().unwrap().to_string();
            row[field] = serde_json::Value::from("0123456789abcdef0123456789abcdef");
        }) else {
            return;
        };
        let message = opened.expect_err("a dangling link is an error").to_string();
        assert!(
            message.contains("sample.json")
                && message.contains(&edited_row)
                && message.contains(&format!("`{field}`"))
                && message.contains("0123456789abcdef0123456789abcdef"),
            "{message}"
        );
    }
}
