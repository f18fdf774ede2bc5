//! The synthetic street scenes of [`cfi2p_synthetic`] as a dataset source: their processing
//! preset and the [`CameraFrame`] a rendered frame becomes.

pub use cfi2p_synthetic::*;

use crate::process::{CameraFrame, ProcessingConfig};
use crate::{DatasetKind, RgbImage, SampleId};

/// The processing for [`SyntheticConfig::tiny`]: no resize, a 256×64 crop (a 64×16 grid),
/// 4096 points, 128 nodes from 1024 candidates.
pub fn tiny_processing() -> ProcessingConfig {
    ProcessingConfig {
        num_points: 4096,
        resize_scale: 1.0,
        crop_width: TINY_WIDTH,
        crop_height: 64,
        num_nodes: 128,
        node_candidates: 1024,
        ..ProcessingConfig::kitti()
    }
}

/// The frame as the pipeline consumes it (image, cloud in the LiDAR frame, extrinsic,
/// intrinsics), named `seed-<seed>` / `index` in the sample ids.
pub fn camera_frame(frame: &SyntheticFrame, index: usize) -> CameraFrame {
    let label = format!("<synthetic seed {}>", frame.seed);
    CameraFrame {
        id: SampleId {
            dataset: DatasetKind::Synthetic,
            sequence: format!("seed-{}", frame.seed),
            frame: index,
            camera: "cam".into(),
        },
        image: RgbImage { width: frame.width, height: frame.height, data: frame.image_rgb.clone() },
        points: frame.points.clone(),
        sensor_to_camera: frame.lidar_to_camera,
        intrinsics_f32: frame.intrinsics.matrix().cast::<f32>(),
        image_path: label.clone().into(),
        cloud_path: label.into(),
    }
}
