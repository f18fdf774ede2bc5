//! nuScenes in CorrI2P's preprocessed npy layout (spec §1.5), as the CFI2P loader reads it:
//!
//! ```text
//! <root>/{train,test}/PC/<NNNNNN>.npy   float32 (4, N): x, y, z (camera frame), intensity
//! <root>/{train,test}/img/<NNNNNN>.npy  (160, 320, 3) RGB 0..255 (CorrI2P saves float32)
//! <root>/{train,test}/K/<NNNNNN>.npy    float32 (3, 3), intrinsics of that image
//! ```
//!
//! train = all of `train/`, test = all of `test/`, val = the first 400 files of `test/`. The
//! cloud is already in the camera frame and the image already 320×160: only `K ← 0.25·K`
//! remains, i.e. [`crate::nuscenes::nuscenes_processing`] with an identity extrinsic.

use std::path::{Path, PathBuf};

use cfi2p_geometry::Rigid3;
use nalgebra::Matrix3;

use crate::kitti::{Split, count_files};
use crate::npy::NpyArray;
use crate::process::CameraFrame;
use crate::{DataError, DatasetKind, RgbImage, SampleId};

/// Validation samples CFI2P takes from the front of `test/`.
pub const VAL_SAMPLES: usize = 400;

/// The layout under `root`.
#[derive(Debug, Clone)]
pub struct NuScenesNpyLayout {
    pub root: PathBuf,
}

impl NuScenesNpyLayout {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    fn folder(split: Split) -> &'static str {
        if split == Split::Train { "train" } else { "test" }
    }

    pub fn path(&self, split: Split, kind: &str, index: usize) -> PathBuf {
        self.root.join(Self::folder(split)).join(kind).join(format!("{index:06}.npy"))
    }

    /// Samples of a split: the files of `PC/` (val: at most the first 400 of `test/`).
    pub fn num_samples(&self, split: Split) -> Result<usize, DataError> {
        let count = count_files(&self.root.join(Self::folder(split)).join("PC"), "npy")?;
        Ok(if split == Split::Val { count.min(VAL_SAMPLES) } else { count })
    }

    /// Loads sample `index` of a split.
    pub fn load(&self, split: Split, index: usize) -> Result<CameraFrame, DataError> {
        let cloud_path = self.path(split, "PC", index);
        let image_path = self.path(split, "img", index);
        let k_path = self.path(split, "K", index);
        for (path, what) in
            [(&cloud_path, "point cloud"), (&image_path, "image"), (&k_path, "intrinsics")]
        {
            if !path.is_file() {
                return Err(DataError::MissingFile { path: path.clone(), what: what.into() });
            }
        }
        let cloud = NpyArray::<f32>::read(&cloud_path)?;
        let [rows, n] = cloud.dims::<2>(&cloud_path)?;
        if rows < 3 {
            return Err(DataError::npy(
                &cloud_path,
                format!("{rows} rows, at least 3 (x y z) expected"),
            ));
        }
        let row = |r: usize| &cloud.data[r * n..(r + 1) * n];
        let points: Vec<[f32; 3]> = (0..n).map(|i| [row(0)[i], row(1)[i], row(2)[i]]).collect();
        let k = NpyArray::<f32>::read(&k_path)?;
        if k.dims::<2>(&k_path)? != [3, 3] {
            return Err(DataError::npy(&k_path, "K is not 3×3"));
        }
        Ok(CameraFrame {
            id: SampleId {
                dataset: DatasetKind::NuScenes,
                sequence: Self::folder(split).to_string(),
                frame: index,
                camera: "CAM_FRONT".into(),
            },
            image: read_image_any(&image_path)?,
            points,
            sensor_to_camera: Rigid3::identity(),
            intrinsics_f32: Matrix3::from_row_slice(&k.data),
            image_path,
            cloud_path,
        })
    }
}

/// An `(H, W, 3)` image stored as uint8 or as float32 0..255. CorrI2P's float32 values are whole
/// numbers (a resized uint8 image), so the cast to uint8 (`img.astype(np.uint8)` in the
/// reference's training path) loses nothing.
fn read_image_any(path: &Path) -> Result<RgbImage, DataError> {
    let (shape, data) = match NpyArray::<u8>::read(path) {
        Ok(array) => (array.shape, array.data),
        Err(_) => {
            let array = NpyArray::<f32>::read(path)?;
            if let Some(v) = array.data.iter().find(|v| !(0.0..256.0).contains(*v)) {
                return Err(DataError::npy(path, format!("pixel value {v} outside 0..255")));
            }
            (array.shape, array.data.iter().map(|&v| v as u8).collect())
        }
    };
    match shape.as_slice() {
        [h, w, 3] => RgbImage::new(*w, *h, data),
        _ => Err(DataError::npy(path, format!("shape {shape:?}, (H, W, 3) expected"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::npy::npy_bytes;
    use crate::nuscenes::nuscenes_processing;
    use crate::{Mode, SeededDraws, process_frame};

    fn f32_bytes(values: &[f32]) -> Vec<u8> {
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn loads_and_processes_a_corri2p_sample() {
        let root = std::env::temp_dir().join(format!("cfi2p-nus-npy-{}", std::process::id()));
        let layout = NuScenesNpyLayout::new(&root);
        for kind in ["PC", "img", "K"] {
            std::fs::create_dir_all(root.join("test").join(kind)).unwrap();
        }
        // 3000 points in front of the camera, rows x, y, z, intensity (C order).
        let n = 3000;
        let mut pc = Vec::with_capacity(4 * n);
        pc.extend((0..n).map(|i| (i % 40) as f32 - 20.0));
        pc.extend((0..n).map(|i| (i % 7) as f32 * 0.3 - 1.0));
        pc.extend((0..n).map(|i| 5.0 + (i % 50) as f32));
        pc.extend((0..n).map(|_| 0.5f32));
        std::fs::write(
            layout.path(Split::Test, "PC", 0),
            npy_bytes("<f4", false, &[4, n], &f32_bytes(&pc)),
        )
        .unwrap();
        let img: Vec<f32> = (0..160 * 320 * 3).map(|i| (i % 256) as f32).collect();
        std::fs::write(
            layout.path(Split::Test, "img", 0),
            npy_bytes("<f4", false, &[160, 320, 3], &f32_bytes(&img)),
        )
        .unwrap();
        let k = [250.0f32, 0.0, 160.0, 0.0, 250.0, 80.0, 0.0, 0.0, 1.0];
        std::fs::write(
            layout.path(Split::Test, "K", 0),
            npy_bytes("<f4", false, &[3, 3], &f32_bytes(&k)),
        )
        .unwrap();

        assert_eq!(layout.num_samples(Split::Test).unwrap(), 1);
        assert_eq!(layout.num_samples(Split::Val).unwrap(), 1);
        let frame = layout.load(Split::Test, 0).unwrap();
        assert_eq!(frame.points[1], [-19.0, -0.7, 6.0]);
        assert_eq!(frame.image.pixel(1, 0), [3, 4, 5]);
        let sample =
            process_frame(&frame, &nuscenes_processing(), Mode::Eval, &mut SeededDraws::new(0))
                .unwrap();
        assert_eq!(
            sample.intrinsics_f32,
            Matrix3::from_row_slice(&k).map(|v| v * 0.25)
                + Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.75)
        );
        assert!(sample.num_in_picture() > 0);

        let missing = layout.load(Split::Test, 1).unwrap_err().to_string();
        assert!(missing.contains("000001.npy"), "{missing}");
        assert!(layout.num_samples(Split::Train).is_err());
        std::fs::remove_dir_all(&root).unwrap();
    }
}
