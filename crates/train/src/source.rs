//! A dataset split as the loops read it: the data crate's [`Dataset`] with the generated
//! synthetic frames kept in memory, so that only the per-epoch processing (point subset,
//! perturbation, FPS) is redone after the first epoch. Samples are identical to
//! [`Dataset::get`]'s (same frames, same seeds).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use cfi2p_data::dataset::Dataset;
use cfi2p_data::{CameraFrame, Sample, SeededDraws, process_frame};
use rayon::prelude::*;

use crate::error::{Result, TrainError};

/// A split with a frame cache for synthetic scenes.
#[derive(Debug)]
pub struct SampleSource {
    dataset: Dataset,
    frames: Mutex<HashMap<usize, Arc<CameraFrame>>>,
}

impl SampleSource {
    /// Wraps a dataset.
    pub fn new(dataset: Dataset) -> Self {
        Self { dataset, frames: Mutex::new(HashMap::new()) }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.dataset.len()
    }

    /// Whether the split is empty.
    pub fn is_empty(&self) -> bool {
        self.dataset.is_empty()
    }

    /// The wrapped dataset.
    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }

    /// Sample `index` with its deterministic draws for `epoch`.
    pub fn get(&self, index: usize, epoch: u64) -> Result<Sample> {
        let Dataset::Synthetic(d) = &self.dataset else {
            return self.dataset.get(index, epoch).map_err(TrainError::Data);
        };
        let cached = self.frames.lock().expect("frame cache").get(&index).cloned();
        let frame = match cached {
            Some(frame) => frame,
            None => {
                let frame = Arc::new(d.camera_frame(index).map_err(TrainError::Data)?);
                self.frames.lock().expect("frame cache").insert(index, frame.clone());
                frame
            }
        };
        process_frame(&frame, &d.config, d.mode, &mut SeededDraws::new(d.seed(index, epoch)))
            .map_err(TrainError::Data)
    }

    /// Several samples in parallel (rayon), in `indices` order.
    pub fn get_many(&self, indices: &[usize], epoch: u64) -> Result<Vec<Sample>> {
        indices.par_iter().map(|&i| self.get(i, epoch)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cfi2p_data::config::DataConfig;
    use cfi2p_data::kitti::Split;

    #[test]
    fn cached_samples_equal_the_datasets() {
        let config: DataConfig =
            toml::from_str("kind = \"synthetic\"\nseed = 3\n[synthetic]\ntrain_scenes = 2\n")
                .unwrap();
        let (dataset, _) = Dataset::open(&config, Split::Train).unwrap();
        let source = SampleSource::new(dataset.clone());
        for epoch in [0, 1] {
            let ours = source.get_many(&[1, 0], epoch).unwrap();
            let theirs = dataset.get_many(&[1, 0], epoch).unwrap();
            for (a, b) in ours.iter().zip(&theirs) {
                assert_eq!(a.pcd_points, b.pcd_points);
                assert_eq!(a.img, b.img);
                assert_eq!(a.gt_pose_f32, b.gt_pose_f32);
            }
        }
        assert_ne!(
            source.get(0, 0).unwrap().pcd_points,
            source.get(0, 1).unwrap().pcd_points,
            "training draws change per epoch"
        );
    }
}
