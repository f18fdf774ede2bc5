//! Synthetic street scenes through the pipeline: determinism, splits and the KITTI processing.

use cfi2p_data::ProcessingConfig;
use cfi2p_data::dataset::SyntheticDataset;
use cfi2p_data::kitti::Split;
use cfi2p_data::synthetic::{SyntheticConfig, tiny_processing};

#[test]
fn same_seed_same_sample_and_splits_differ() {
    let dataset =
        SyntheticDataset::new(SyntheticConfig::tiny(), tiny_processing(), Split::Test, 4, 9);
    let (a, b) = (dataset.get(2, 0).unwrap(), dataset.get(2, 3).unwrap());
    assert_eq!(a.img, b.img);
    assert_eq!(a.pcd_points, b.pcd_points);
    assert_eq!(a.pcd_node_indices, b.pcd_node_indices);
    assert_ne!(dataset.get(1, 0).unwrap().pcd_points, a.pcd_points);
    let train =
        SyntheticDataset::new(SyntheticConfig::tiny(), tiny_processing(), Split::Train, 4, 9);
    assert_ne!(train.scene_seed(2), dataset.scene_seed(2));
    assert_eq!((a.img_width, a.img_height, a.grid_width, a.grid_height), (256, 64, 64, 16));
    assert!(a.num_in_picture() > 200, "{}", a.num_in_picture());
    assert!(dataset.get(4, 0).is_err());
}

#[test]
fn kitti_like_scenes_go_through_the_kitti_processing() {
    let dataset = SyntheticDataset::new(
        SyntheticConfig::default(),
        ProcessingConfig::kitti(),
        Split::Train,
        1,
        1,
    );
    let sample = dataset.get(0, 0).unwrap();
    assert_eq!(sample.img.len(), 3 * 160 * 512);
    let share = sample.num_in_picture() as f64 / sample.num_points() as f64;
    eprintln!("kitti-like synthetic: {:.1} % of the points in the picture", 100.0 * share);
    assert!((0.04..0.3).contains(&share), "{share}");
}
