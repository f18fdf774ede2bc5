//! The reference npy layout as a dataset (`<shared>/data/kitti-odometry-npy`: seq 09 frames 0–2).

use cfi2p_data::dataset::{KittiDataset, KittiSource};
use cfi2p_data::kitti::{KittiNpyLayout, KittiSplits, Split};
use cfi2p_data::{DataError, ProcessingConfig};

fn dataset(split: Split) -> Option<Result<KittiDataset, DataError>> {
    let dir = cfi2p_testkit::shared_dir()?;
    let layout = KittiNpyLayout::new(dir.join("data/kitti-odometry-npy"));
    let splits =
        KittiSplits { train: vec![9], test: vec![9], val: vec![9], ..KittiSplits::default() };
    Some(KittiDataset::open(
        KittiSource::Npy(layout),
        &splits,
        split,
        ProcessingConfig::kitti(),
        42,
    ))
}

#[test]
fn test_split_is_deterministic_per_sample() {
    let Some(dataset) = dataset(Split::Test) else { return };
    let dataset = dataset.unwrap();
    // Demo: 3 frames × 2 cameras (spec §7).
    assert_eq!(dataset.len(), 6);
    let first = dataset.get(1, 0).unwrap();
    assert_eq!(
        (first.id.sequence.as_str(), first.id.frame, first.id.camera.as_str()),
        ("09", 0, "P3")
    );
    let again = dataset.get(1, 5).unwrap();
    assert_eq!(first.pcd_points, again.pcd_points, "eval samples ignore the epoch");
    let many = dataset.get_many(&[1, 4], 0).unwrap();
    assert_eq!(many[0].pcd_points, first.pcd_points);
    assert_eq!(many[1].pcd_node_indices, dataset.get(4, 0).unwrap().pcd_node_indices);
    // Spec §9: about 5372 of 40960 points in the picture for frame 0 P2 (one draw).
    let in_picture = dataset.get(0, 0).unwrap().num_in_picture();
    assert!((4000..7000).contains(&in_picture), "{in_picture}");
    assert!(dataset.get(6, 0).is_err());
}

#[test]
fn training_draws_change_with_the_epoch() {
    let Some(dataset) = dataset(Split::Train) else { return };
    let dataset = dataset.unwrap();
    let (a, b) = (dataset.get(0, 0).unwrap(), dataset.get(0, 1).unwrap());
    assert_ne!(a.pcd_points, b.pcd_points);
    assert_eq!(a.pcd_points, dataset.get(0, 0).unwrap().pcd_points);
}

#[test]
fn a_sequence_without_frames_fails_at_open() {
    let Some(dir) = cfi2p_testkit::shared_dir() else { return };
    let layout = KittiNpyLayout::new(dir.join("data/kitti-odometry-npy"));
    let splits = KittiSplits { test: vec![10], ..KittiSplits::default() };
    // Seq 10 has a calib but no frames in the demo: its image folder is missing.
    let error = KittiDataset::open(
        KittiSource::Npy(layout),
        &splits,
        Split::Test,
        ProcessingConfig::kitti(),
        0,
    )
    .unwrap_err();
    assert!(error.to_string().contains("sequences/10/image_2"), "{error}");
}

#[test]
fn bad_samples_can_be_skipped_and_counted() {
    use cfi2p_data::config::{BadSamples, DataConfig};
    use cfi2p_data::dataset::Dataset;
    let Some(shared_dir) = cfi2p_testkit::shared_dir() else { return };
    // A copy of the demo layout (seq 09 frames 0 and 1) with frame 1's cloud truncated.
    let root = std::env::temp_dir().join(format!("cfi2p-skip-{}", std::process::id()));
    let demo = shared_dir.join("data/kitti-odometry-npy");
    let copy = |relative: &str| {
        let to = root.join(relative);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(demo.join(relative), &to).unwrap();
    };
    copy("calib/09/calib.txt");
    for frame in ["000000", "000001"] {
        copy(&format!("data_odometry_color_npy/sequences/09/image_2/{frame}.npy"));
        copy(&format!("data_odometry_velodyne_npy/sequences/09/voxel0.1-SNr0.6/{frame}.npy"));
    }
    let cloud = root.join("data_odometry_velodyne_npy/sequences/09/voxel0.1-SNr0.6/000001.npy");
    let bytes = std::fs::read(&cloud).unwrap();
    std::fs::write(&cloud, &bytes[..bytes.len() - 100]).unwrap();
    let config_path = root.join("data.toml");
    std::fs::write(&config_path, "[data]\nkind = \"kitti-npy\"\nroot = \".\"\nbad_samples = \"skip-and-count\"\n[data.kitti]\ntest = [9]\ncameras = [\"P2\"]\n").unwrap();
    let config = DataConfig::from_file(&config_path).unwrap();
    assert_eq!(config.bad_samples, BadSamples::SkipAndCount);
    let (dataset, _) = Dataset::open(&config, Split::Test).unwrap();
    assert_eq!(dataset.len(), 2);
    let error = dataset.get_many_or_skip(&[0, 1], 0, BadSamples::Error).unwrap_err();
    assert!(
        error.to_string().contains("000001.npy") && error.to_string().contains("truncated"),
        "{error}"
    );
    let (samples, skipped) = dataset.get_many_or_skip(&[0, 1], 0, config.bad_samples).unwrap();
    assert_eq!(samples.len(), 1);
    assert_eq!(skipped.total(), 1);
    assert!(skipped.to_string().contains("bad npy file"), "{skipped}");
    std::fs::remove_dir_all(&root).unwrap();
}
