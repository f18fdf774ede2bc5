//! KITTI Odometry: splits by sequence (spec §1.3) and the reference's preprocessed npy layout
//! (spec §1.1):
//!
//! ```text
//! <root>/calib/<SS>/calib.txt
//! <root>/data_odometry_color_npy/sequences/<SS>/image_2/<NNNNNN>.npy      uint8 (H, W, 3) RGB
//! <root>/data_odometry_velodyne_npy/sequences/<SS>/voxel0.1-SNr0.6/<NNNNNN>.npy
//!                                        float32 (7, M), Fortran order: x y z i nx ny nz
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::calib::{CalibCache, KittiCalib, KittiCamera};
use crate::npy::NpyArray;
use crate::process::CameraFrame;
use crate::{DataError, DatasetKind, RgbImage, SampleId};

/// A split name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl std::str::FromStr for Split {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, DataError> {
        match s {
            "train" => Ok(Self::Train),
            "val" => Ok(Self::Val),
            "test" => Ok(Self::Test),
            _ => Err(DataError::Config(format!("unknown split {s:?} (train, val, test)"))),
        }
    }
}

/// Sequence lists of the splits; the defaults are the reference's (train 0–8, val = the first
/// 100 frames of 9–10, test 9–10), both colour cameras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KittiSplits {
    pub train: Vec<u32>,
    pub val: Vec<u32>,
    /// Frames per sequence in val (`None`: all).
    pub val_frames: Option<usize>,
    pub test: Vec<u32>,
    pub cameras: Vec<String>,
    /// Half-open frame ranges `[start, end)` taken from every sequence of a split (`None`: all
    /// frames), e.g. train on frames 0–11 and test on 12–15 of one sequence. A range past a
    /// sequence's last frame is an error, not a shorter split.
    pub train_frame_range: Option<[usize; 2]>,
    pub val_frame_range: Option<[usize; 2]>,
    pub test_frame_range: Option<[usize; 2]>,
}

impl Default for KittiSplits {
    fn default() -> Self {
        Self {
            train: (0..9).collect(),
            val: vec![9, 10],
            val_frames: Some(100),
            test: vec![9, 10],
            cameras: vec!["P2".into(), "P3".into()],
            train_frame_range: None,
            val_frame_range: None,
            test_frame_range: None,
        }
    }
}

/// One entry of a sample list: a frame of a sequence seen by one camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct KittiSampleRef {
    pub sequence: u32,
    pub frame: usize,
    pub camera: KittiCamera,
}

impl KittiSplits {
    /// The sample list of a split, in the reference's order: sequence by sequence, frame by
    /// frame, the cameras of a frame in `cameras` order. `num_frames(seq)` counts the frames.
    pub fn samples(
        &self,
        split: Split,
        mut num_frames: impl FnMut(u32) -> Result<usize, DataError>,
    ) -> Result<Vec<KittiSampleRef>, DataError> {
        let cameras =
            self.cameras.iter().map(|c| c.parse::<KittiCamera>()).collect::<Result<Vec<_>, _>>()?;
        let (sequences, limit, range) = match split {
            Split::Train => (&self.train, None, self.train_frame_range),
            Split::Val => (&self.val, self.val_frames, self.val_frame_range),
            Split::Test => (&self.test, None, self.test_frame_range),
        };
        if let Some([start, end]) = range
            && start >= end
        {
            return Err(DataError::Config(format!(
                "{split:?} frame range [{start}, {end}) is empty"
            )));
        }
        let mut samples = Vec::new();
        for &sequence in sequences {
            let available = num_frames(sequence)?;
            let count = limit.map_or(available, |l| l.min(available));
            let frames = match range {
                None => 0..count,
                Some([start, end]) if end <= count => start..end,
                Some([start, end]) => {
                    return Err(DataError::Config(format!(
                        "{split:?} frame range [{start}, {end}) of sequence {sequence:02} \
                         passes its last frame ({count} frames)"
                    )));
                }
            };
            for frame in frames {
                samples.extend(cameras.iter().map(|&camera| KittiSampleRef {
                    sequence,
                    frame,
                    camera,
                }));
            }
        }
        Ok(samples)
    }
}

/// The reference's npy layout under `root`.
#[derive(Debug, Clone)]
pub struct KittiNpyLayout {
    pub root: PathBuf,
    calibs: CalibCache,
}

impl KittiNpyLayout {
    /// A layout rooted at `root` (the folder holding `calib/` and the two `*_npy/` folders).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into(), calibs: CalibCache::default() }
    }

    pub fn calib_path(&self, sequence: u32) -> PathBuf {
        self.root.join("calib").join(format!("{sequence:02}")).join("calib.txt")
    }

    pub fn image_dir(&self, sequence: u32, camera: KittiCamera) -> PathBuf {
        self.root
            .join("data_odometry_color_npy/sequences")
            .join(format!("{sequence:02}"))
            .join(camera.image_folder())
    }

    pub fn image_path(&self, sequence: u32, frame: usize, camera: KittiCamera) -> PathBuf {
        self.image_dir(sequence, camera).join(format!("{frame:06}.npy"))
    }

    pub fn cloud_path(&self, sequence: u32, frame: usize) -> PathBuf {
        self.root
            .join("data_odometry_velodyne_npy/sequences")
            .join(format!("{sequence:02}"))
            .join("voxel0.1-SNr0.6")
            .join(format!("{frame:06}.npy"))
    }

    /// Frames of a sequence: the number of files in its `image_2` folder (as the reference).
    pub fn num_frames(&self, sequence: u32) -> Result<usize, DataError> {
        count_files(&self.image_dir(sequence, KittiCamera::P2), "npy")
    }

    /// The calibration of a sequence, read once and cached.
    pub fn calib(&mut self, sequence: u32) -> Result<&KittiCalib, DataError> {
        let path = self.calib_path(sequence);
        self.calibs.get(sequence, path)
    }

    /// The cached calibration, or a fresh read when [`Self::calib`] has not cached it.
    fn calib_shared(&self, sequence: u32) -> Result<std::borrow::Cow<'_, KittiCalib>, DataError> {
        self.calibs.get_shared(sequence, self.calib_path(sequence))
    }

    /// Loads one frame: the npy image, the first three rows of the npy cloud (Velodyne frame),
    /// `P_key·Tr` and `K`.
    pub fn load(&self, sample: KittiSampleRef) -> Result<CameraFrame, DataError> {
        let KittiSampleRef { sequence, frame, camera } = sample;
        let calib = self.calib_shared(sequence)?;
        let sensor_to_camera = calib.velodyne_to_camera(camera)?;
        let intrinsics_f32 = calib.intrinsics_f32(camera);
        let image_path = self.image_path(sequence, frame, camera);
        let cloud_path = self.cloud_path(sequence, frame);
        let image = read_image_npy(&image_path)?;
        let points = read_cloud_npy(&cloud_path)?.points;
        Ok(CameraFrame {
            id: SampleId {
                dataset: DatasetKind::KittiOdometry,
                sequence: format!("{sequence:02}"),
                frame,
                camera: camera.key().to_string(),
            },
            image,
            points,
            sensor_to_camera,
            intrinsics_f32,
            image_path,
            cloud_path,
        })
    }
}

/// Counts the files with extension `ext` in a folder; a missing folder is an error.
pub(crate) fn count_files(dir: &Path, ext: &str) -> Result<usize, DataError> {
    if !dir.is_dir() {
        return Err(DataError::MissingFile { path: dir.to_path_buf(), what: "folder".into() });
    }
    let entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    let mut count = 0;
    for entry in entries {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        if entry.path().extension().is_some_and(|e| e == ext) {
            count += 1;
        }
    }
    Ok(count)
}

/// Reads a uint8 `(H, W, 3)` RGB image saved as npy.
pub fn read_image_npy(path: &Path) -> Result<RgbImage, DataError> {
    if !path.is_file() {
        return Err(DataError::MissingFile { path: path.to_path_buf(), what: "image".into() });
    }
    let array = NpyArray::<u8>::read(path)?;
    let [height, width, channels] = array.dims::<3>(path)?;
    if channels != 3 {
        return Err(DataError::npy(path, format!("{channels} channels, 3 expected")));
    }
    RgbImage::new(width, height, array.data)
}

/// A reference cloud: `[M, 3]` Velodyne-frame points, and the unused intensity and normals.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyCloud {
    pub points: Vec<[f32; 3]>,
    pub intensity: Vec<f32>,
    pub normals: Vec<[f32; 3]>,
}

/// Reads a float32 `(7, M)` cloud (rows x, y, z, intensity, nx, ny, nz), either order;
/// `(3, M)` and `(4, M)` clouds are accepted (missing rows are zero).
pub fn read_cloud_npy(path: &Path) -> Result<NpyCloud, DataError> {
    if !path.is_file() {
        return Err(DataError::MissingFile {
            path: path.to_path_buf(),
            what: "point cloud".into(),
        });
    }
    let array = NpyArray::<f32>::read(path)?;
    let [rows, m] = array.dims::<2>(path)?;
    if !(rows == 3 || rows == 4 || rows == 7) {
        return Err(DataError::npy(
            path,
            format!("{rows} rows, 3, 4 or 7 expected (x y z [i] [n])"),
        ));
    }
    let row = |r: usize| &array.data[r * m..(r + 1) * m];
    let points: Vec<[f32; 3]> = (0..m).map(|i| [row(0)[i], row(1)[i], row(2)[i]]).collect();
    crate::process::check_cloud(path, &points)?;
    let intensity = if rows >= 4 { row(3).to_vec() } else { vec![0.0; m] };
    let normals = if rows == 7 {
        (0..m).map(|i| [row(4)[i], row(5)[i], row(6)[i]]).collect()
    } else {
        vec![[0.0; 3]; m]
    };
    Ok(NpyCloud { points, intensity, normals })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::npy::npy_bytes;

    #[test]
    fn default_splits_follow_the_reference() {
        let splits = KittiSplits::default();
        let frames =
            |seq: u32| -> Result<usize, DataError> { Ok(if seq == 9 { 1591 } else { 1201 }) };
        let test = splits.samples(Split::Test, frames).unwrap();
        assert_eq!(test.len(), 2 * (1591 + 1201)); // 5584, spec §1.3
        assert_eq!(test[0], KittiSampleRef { sequence: 9, frame: 0, camera: KittiCamera::P2 });
        assert_eq!(test[1], KittiSampleRef { sequence: 9, frame: 0, camera: KittiCamera::P3 });
        assert_eq!(splits.samples(Split::Val, frames).unwrap().len(), 400);
        assert!("dev".parse::<Split>().unwrap_err().to_string().contains("dev"));
        let bad = KittiSplits { cameras: vec!["P9".into()], ..KittiSplits::default() };
        assert!(bad.samples(Split::Test, frames).is_err());
    }

    #[test]
    fn frame_ranges_split_one_sequence() {
        // Seq 04 as in shared/data: 16 frames; train on 0–11, test on 12–15.
        let splits = KittiSplits {
            train: vec![4],
            test: vec![4],
            cameras: vec!["P2".into()],
            train_frame_range: Some([0, 12]),
            test_frame_range: Some([12, 16]),
            ..KittiSplits::default()
        };
        let frames = |_: u32| -> Result<usize, DataError> { Ok(16) };
        let train = splits.samples(Split::Train, frames).unwrap();
        let test = splits.samples(Split::Test, frames).unwrap();
        assert_eq!(train.iter().map(|s| s.frame).collect::<Vec<_>>(), (0..12).collect::<Vec<_>>());
        assert_eq!(test.iter().map(|s| s.frame).collect::<Vec<_>>(), vec![12, 13, 14, 15]);
        let past_the_end = KittiSplits { test_frame_range: Some([12, 17]), ..splits.clone() };
        let err = past_the_end.samples(Split::Test, frames).unwrap_err().to_string();
        assert!(err.contains("sequence 04") && err.contains("16 frames"), "{err}");
        let empty = KittiSplits { train_frame_range: Some([5, 5]), ..splits };
        assert!(empty.samples(Split::Train, frames).unwrap_err().to_string().contains("empty"));
    }

    #[test]
    fn cloud_rows_are_read_from_a_fortran_order_file() {
        let dir = std::env::temp_dir().join(format!("cfi2p-kitti-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // Fortran order (7, 2): point-major on disk, 7 values per point.
        let stored: Vec<f32> = vec![1., 2., 3., 0.5, 0., 0., 1., 4., 5., 6., 0.25, 0., 1., 0.];
        let body: Vec<u8> = stored.iter().flat_map(|v| v.to_le_bytes()).collect();
        let path = dir.join("cloud.npy");
        std::fs::write(&path, npy_bytes("<f4", true, &[7, 2], &body)).unwrap();
        let cloud = read_cloud_npy(&path).unwrap();
        assert_eq!(cloud.points, vec![[1., 2., 3.], [4., 5., 6.]]);
        assert_eq!(cloud.intensity, vec![0.5, 0.25]);
        assert_eq!(cloud.normals[1], [0., 1., 0.]);

        let mut with_nan = stored.clone();
        with_nan[8] = f32::NAN;
        let body: Vec<u8> = with_nan.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(&path, npy_bytes("<f4", true, &[7, 2], &body)).unwrap();
        let message = read_cloud_npy(&path).unwrap_err().to_string();
        assert!(message.contains("cloud.npy") && message.contains("point 1"), "{message}");

        let missing = read_image_npy(&dir.join("none.npy")).unwrap_err();
        assert!(matches!(missing, DataError::MissingFile { .. }));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
