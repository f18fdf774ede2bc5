//! nuScenes in the devkit layout (`v1.0-*/` JSON tables, `samples/`, `sweeps/`), with the
//! CorrI2P preprocessing of spec §1.5 done on the fly:
//!
//! 1. LIDAR_TOP keyframe cloud (`.pcd.bin`, 5 float32 a point: x, y, z, intensity, ring);
//!    accumulate sweeps ±3 taking every 4th into the keyframe's LiDAR frame when the sweep files
//!    exist, else the neighbouring keyframes, else the keyframe alone ([`Accumulation`]; what was
//!    used is reported in [`NuScenesFrame::accumulation`]);
//! 2. drop the ego-vehicle points (`|x| < 0.8 ∧ |y| < 2.7` in the LiDAR frame), 0.3 m voxels;
//! 3. the keyframe's CAM_FRONT image: crop the top 100 rows, resize ×0.2 (1600×900 → 320×160),
//!    `K[1,2] −= 100`, `K ← 0.2·K`;
//! 4. LiDAR → camera through both ego poses:
//!    `T_cam←lidar = inv(cam_calib) · inv(ego(t_cam)) · ego(t_lidar) · lidar_calib`.
//!
//! The cloud then goes through [`crate::process_frame`] with [`nuscenes_processing`] (no
//! further resize or crop, 1/4 scale, perturbation, nodes), as the CFI2P loader does.
//! Differences from CorrI2P, deliberate: the camera is the keyframe's own CAM_FRONT (CorrI2P
//! picks a random CAM_FRONT frame within 10 m), and a voxel's intensity is its nearest raw
//! point's (CorrI2P averages it; the model does not read intensity).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use cfi2p_geometry::Rigid3;
use cfi2p_geometry::frames::{Camera, Ego, Lidar, World};
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::kitti_raw::{VelodyneScan, voxel_down_sample};
use crate::process::{CameraFrame, ProcessingConfig};
use crate::{DataError, DatasetKind, RgbImage, SampleId};

/// Float32 values of one `.pcd.bin` point.
const PCD_BIN_VALUES: usize = 5;
/// CorrI2P's ego-vehicle box in the LiDAR frame (m).
const EGO_HALF_WIDTH_M: f32 = 0.8;
const EGO_HALF_LENGTH_M: f32 = 2.7;
/// CorrI2P's image preparation: rows cropped at the top, then the scale.
pub const TOP_CROP_ROWS: usize = 100;
pub const IMAGE_SCALE: f64 = 0.2;

/// A devkit rotation is a unit quaternion to ~1e-9; one further off than this was edited or
/// corrupted (a zero one has no rotation at all and would turn every point into NaN).
const QUATERNION_NORM_TOL: f64 = 1e-3;

/// How neighbouring clouds are accumulated into the keyframe's LiDAR frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Accumulation {
    /// Sweeps if their files exist, else neighbouring keyframes (the default).
    SweepsOrKeyframes,
    /// Neighbouring keyframes only.
    Keyframes,
    /// The keyframe alone.
    Single,
}

/// What was actually accumulated for one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AccumulationUsed {
    Sweeps(usize),
    Keyframes(usize),
    Single,
}

/// Preprocessing options (CorrI2P's values by default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NuScenesConfig {
    pub accumulation: Accumulation,
    /// Sweeps taken each way, and the step between them (CorrI2P: 3 and 4).
    pub sweeps_each_way: usize,
    pub sweep_step: usize,
    /// Keyframes taken each way by the keyframe fallback.
    pub keyframes_each_way: usize,
    /// Voxel size (m).
    pub voxel_size: f64,
}

impl Default for NuScenesConfig {
    fn default() -> Self {
        Self {
            accumulation: Accumulation::SweepsOrKeyframes,
            sweeps_each_way: 3,
            sweep_step: 4,
            keyframes_each_way: 1,
            voxel_size: 0.3,
        }
    }
}

/// The processing of the CFI2P nuScenes loader: the image is already 320×160, so no resize or
/// crop, then 1/4 scale, perturbation and nodes as for KITTI.
pub fn nuscenes_processing() -> ProcessingConfig {
    ProcessingConfig {
        resize_scale: 1.0,
        crop_width: 320,
        crop_height: 160,
        ..ProcessingConfig::kitti()
    }
}

#[derive(Debug, Clone, Deserialize)]
struct SceneRow {
    token: String,
    name: String,
    first_sample_token: String,
    nbr_samples: usize,
}

#[derive(Debug, Clone, Deserialize)]
struct SampleRow {
    token: String,
    timestamp: i64,
    prev: String,
    next: String,
    scene_token: String,
}

#[derive(Debug, Clone, Deserialize)]
struct SampleDataRow {
    token: String,
    sample_token: String,
    ego_pose_token: String,
    calibrated_sensor_token: String,
    timestamp: i64,
    is_key_frame: bool,
    filename: String,
    prev: String,
    next: String,
}

#[derive(Debug, Clone, Deserialize)]
struct PoseRow {
    token: String,
    translation: [f64; 3],
    /// `[w, x, y, z]`.
    rotation: [f64; 4],
}

#[derive(Debug, Clone, Deserialize)]
struct CalibratedSensorRow {
    token: String,
    sensor_token: String,
    translation: [f64; 3],
    rotation: [f64; 4],
    camera_intrinsic: Vec<Vec<f64>>,
}

#[derive(Debug, Clone, Deserialize)]
struct SensorRow {
    token: String,
    channel: String,
}

/// One keyframe of a scene: its LIDAR_TOP and CAM_FRONT sample-data tokens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NuScenesSampleRef {
    pub scene: String,
    /// Index of the keyframe in its scene.
    pub index: usize,
    pub sample_token: String,
    pub lidar_token: String,
    pub camera_token: String,
}

/// A loaded frame and what its cloud accumulated.
#[derive(Debug, Clone)]
pub struct NuScenesFrame {
    pub frame: CameraFrame,
    pub accumulation: AccumulationUsed,
}

/// The devkit tables of one version, linked and checked.
#[derive(Debug, Clone)]
pub struct NuScenesDevkit {
    pub root: PathBuf,
    pub version: String,
    scenes: Vec<SceneRow>,
    samples: HashMap<String, SampleRow>,
    sample_data: HashMap<String, SampleDataRow>,
    ego_poses: HashMap<String, PoseRow>,
    calibrated: HashMap<String, CalibratedSensorRow>,
    /// `sample_token → (channel → keyframe sample-data token)`.
    keyframes: HashMap<String, HashMap<String, String>>,
    channels: HashMap<String, String>,
}

fn read_table<T: for<'de> Deserialize<'de>>(dir: &Path, name: &str) -> Result<Vec<T>, DataError> {
    let path = dir.join(format!("{name}.json"));
    if !path.is_file() {
        return Err(DataError::MissingFile { path, what: format!("nuScenes table `{name}`") });
    }
    let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
    serde_json::from_str(&text).map_err(|e| DataError::Table { path, reason: e.to_string() })
}

fn by_token<T>(rows: Vec<T>, token: impl Fn(&T) -> &String) -> HashMap<String, T> {
    rows.into_iter().map(|row| (token(&row).clone(), row)).collect()
}

/// Checks a pose row: a finite translation and a unit quaternion (within
/// [`QUATERNION_NORM_TOL`]); the error names the table and the row.
fn check_pose(
    path: &Path,
    token: &str,
    translation: &[f64; 3],
    rotation: &[f64; 4],
) -> Result<(), DataError> {
    let norm = rotation.iter().map(|v| v * v).sum::<f64>().sqrt();
    let reason = if !translation.iter().all(|v| v.is_finite()) {
        format!("row {token}: translation {translation:?} is not finite")
    } else if !((norm - 1.0).abs() <= QUATERNION_NORM_TOL) {
        format!("row {token}: rotation {rotation:?} is not a unit quaternion (norm {norm})")
    } else {
        return Ok(());
    };
    Err(DataError::Table { path: path.to_path_buf(), reason })
}

fn rigid<From, To>(translation: &[f64; 3], rotation: &[f64; 4]) -> Rigid3<From, To> {
    let [w, x, y, z] = *rotation;
    let q = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    Rigid3::new(q.to_rotation_matrix(), Vector3::from(*translation))
}

impl NuScenesDevkit {
    /// Reads `root/<version>/{scene, sample, sample_data, ego_pose, calibrated_sensor,
    /// sensor}.json` and checks that every link resolves.
    pub fn open(root: impl Into<PathBuf>, version: &str) -> Result<Self, DataError> {
        let root = root.into();
        let dir = root.join(version);
        let scenes: Vec<SceneRow> = read_table(&dir, "scene")?;
        let samples = by_token(read_table::<SampleRow>(&dir, "sample")?, |r| &r.token);
        let sample_data = by_token(read_table::<SampleDataRow>(&dir, "sample_data")?, |r| &r.token);
        let ego_poses = by_token(read_table::<PoseRow>(&dir, "ego_pose")?, |r| &r.token);
        let calibrated =
            by_token(read_table::<CalibratedSensorRow>(&dir, "calibrated_sensor")?, |r| &r.token);
        let sensors = by_token(read_table::<SensorRow>(&dir, "sensor")?, |r| &r.token);

        let broken = |table: &str, token: &str, field: &str, target: &str| DataError::Table {
            path: dir.join(format!("{table}.json")),
            reason: format!("row {token}: `{field}` = {target:?} resolves to nothing"),
        };
        for row in ego_poses.values() {
            check_pose(&dir.join("ego_pose.json"), &row.token, &row.translation, &row.rotation)?;
        }
        let mut channels = HashMap::new();
        for row in calibrated.values() {
            let path = dir.join("calibrated_sensor.json");
            check_pose(&path, &row.token, &row.translation, &row.rotation)?;
            let sensor = sensors.get(&row.sensor_token).ok_or_else(|| {
                broken("calibrated_sensor", &row.token, "sensor_token", &row.sensor_token)
            })?;
            channels.insert(row.token.clone(), sensor.channel.clone());
        }
        let mut keyframes: HashMap<String, HashMap<String, String>> = HashMap::new();
        for row in sample_data.values() {
            if !ego_poses.contains_key(&row.ego_pose_token) {
                return Err(broken(
                    "sample_data",
                    &row.token,
                    "ego_pose_token",
                    &row.ego_pose_token,
                ));
            }
            let channel = channels.get(&row.calibrated_sensor_token).ok_or_else(|| {
                broken(
                    "sample_data",
                    &row.token,
                    "calibrated_sensor_token",
                    &row.calibrated_sensor_token,
                )
            })?;
            if !samples.contains_key(&row.sample_token) {
                return Err(broken("sample_data", &row.token, "sample_token", &row.sample_token));
            }
            if row.is_key_frame {
                keyframes
                    .entry(row.sample_token.clone())
                    .or_default()
                    .insert(channel.clone(), row.token.clone());
            }
        }
        for scene in &scenes {
            if !samples.contains_key(&scene.first_sample_token) {
                return Err(broken(
                    "scene",
                    &scene.token,
                    "first_sample_token",
                    &scene.first_sample_token,
                ));
            }
        }
        for sample in samples.values() {
            if !scenes.iter().any(|s| s.token == sample.scene_token) {
                return Err(broken("sample", &sample.token, "scene_token", &sample.scene_token));
            }
            // "" ends the chain; anything else must be a row (a dangling link would end a
            // scene early without a word, or panic where the chain is walked)
            for (field, link) in [("next", &sample.next), ("prev", &sample.prev)] {
                if !link.is_empty() && !samples.contains_key(link) {
                    return Err(broken("sample", &sample.token, field, link));
                }
            }
        }
        Ok(Self {
            root,
            version: version.to_string(),
            scenes,
            samples,
            sample_data,
            ego_poses,
            calibrated,
            keyframes,
            channels,
        })
    }

    /// Scene names, in table order.
    pub fn scene_names(&self) -> Vec<&str> {
        self.scenes.iter().map(|s| s.name.as_str()).collect()
    }

    /// The keyframes of the named scenes that have both a LIDAR_TOP and a CAM_FRONT keyframe,
    /// scene by scene in time order; an unknown scene name is an error.
    pub fn samples(&self, scene_names: &[String]) -> Result<Vec<NuScenesSampleRef>, DataError> {
        let mut out = Vec::new();
        for name in scene_names {
            let scene = self.scenes.iter().find(|s| &s.name == name).ok_or_else(|| {
                DataError::Config(format!("unknown nuScenes scene {name:?} in {}", self.version))
            })?;
            let mut token = scene.first_sample_token.clone();
            let mut index = 0;
            let mut seen = std::collections::HashSet::new();
            while !token.is_empty() && index <= scene.nbr_samples {
                // a chain that comes back to a sample would run for `nbr_samples` steps (any
                // number the table says) and list the same keyframes over and over
                if !seen.insert(token.clone()) {
                    return Err(DataError::Table {
                        path: self.root.join(&self.version).join("sample.json"),
                        reason: format!(
                            "scene {name:?}: the `next` chain returns to sample {token}"
                        ),
                    });
                }
                let sample = self.samples.get(&token).ok_or_else(|| DataError::Table {
                    path: self.root.join(&self.version).join("sample.json"),
                    reason: format!("no sample row {token} (scene {name:?})"),
                })?;
                let channels = self.keyframes.get(&token);
                let lidar = channels.and_then(|c| c.get("LIDAR_TOP"));
                let camera = channels.and_then(|c| c.get("CAM_FRONT"));
                if let (Some(lidar), Some(camera)) = (lidar, camera) {
                    out.push(NuScenesSampleRef {
                        scene: name.clone(),
                        index,
                        sample_token: token.clone(),
                        lidar_token: lidar.clone(),
                        camera_token: camera.clone(),
                    });
                }
                index += 1;
                token = sample.next.clone();
            }
        }
        Ok(out)
    }

    fn data(&self, token: &str) -> Result<&SampleDataRow, DataError> {
        self.sample_data.get(token).ok_or_else(|| DataError::Table {
            path: self.root.join(&self.version).join("sample_data.json"),
            reason: format!("no sample_data row {token}"),
        })
    }

    /// Sensor → world of a sample-data row (calibration, then the ego pose at its timestamp).
    fn sensor_to_world<S>(&self, row: &SampleDataRow) -> Rigid3<S, World> {
        let calib = &self.calibrated[&row.calibrated_sensor_token];
        let ego = &self.ego_poses[&row.ego_pose_token];
        let ego_to_world: Rigid3<Ego, World> = rigid(&ego.translation, &ego.rotation);
        let sensor_to_ego: Rigid3<S, Ego> = rigid(&calib.translation, &calib.rotation);
        ego_to_world * sensor_to_ego
    }

    /// `T_cam←lidar = inv(cam_calib) · inv(ego(t_cam)) · ego(t_lidar) · lidar_calib`.
    pub fn lidar_to_camera(
        &self,
        lidar_token: &str,
        camera_token: &str,
    ) -> Result<Rigid3<Lidar, Camera>, DataError> {
        let lidar: Rigid3<Lidar, World> = self.sensor_to_world(self.data(lidar_token)?);
        let camera: Rigid3<Camera, World> = self.sensor_to_world(self.data(camera_token)?);
        Ok(camera.inverse() * lidar)
    }

    /// Full-resolution intrinsics of a camera sample-data row.
    pub fn camera_intrinsics(&self, camera_token: &str) -> Result<Matrix3<f64>, DataError> {
        let row = self.data(camera_token)?;
        let calib = &self.calibrated[&row.calibrated_sensor_token];
        let k = &calib.camera_intrinsic;
        if k.len() != 3 || k.iter().any(|r| r.len() != 3) {
            return Err(DataError::Table {
                path: self.root.join(&self.version).join("calibrated_sensor.json"),
                reason: format!("row {}: camera_intrinsic is not 3×3", calib.token),
            });
        }
        Ok(Matrix3::from_fn(|r, c| k[r][c]))
    }

    /// The file of a sample-data row (which may be absent, e.g. sweeps of a keyframes-only copy).
    pub fn data_path(&self, token: &str) -> Result<PathBuf, DataError> {
        Ok(self.root.join(&self.data(token)?.filename))
    }

    /// The channel of a sample-data row (`"LIDAR_TOP"`).
    pub fn channel(&self, token: &str) -> Result<&str, DataError> {
        Ok(self.channels[&self.data(token)?.calibrated_sensor_token].as_str())
    }

    /// Sweeps `k·step` away (k = 1..=each_way, both ways) along the LiDAR chain, when every one
    /// of them exists on disk.
    fn sweep_tokens(
        &self,
        lidar_token: &str,
        each_way: usize,
        step: usize,
    ) -> Result<Option<Vec<String>>, DataError> {
        let mut tokens = Vec::new();
        for forward in [false, true] {
            let mut current = self.data(lidar_token)?;
            for hop in 1..=each_way * step {
                let link = if forward { &current.next } else { &current.prev };
                if link.is_empty() {
                    break; // the scene ends: fewer neighbours on this side
                }
                current = self.data(link)?;
                if hop % step == 0 {
                    if !self.root.join(&current.filename).is_file() {
                        return Ok(None);
                    }
                    tokens.push(current.token.clone());
                }
            }
        }
        Ok(Some(tokens))
    }

    /// LIDAR_TOP keyframes of the samples up to `each_way` before and after.
    fn keyframe_tokens(&self, sample_token: &str, each_way: usize) -> Vec<String> {
        let mut tokens = Vec::new();
        for forward in [false, true] {
            let mut sample = &self.samples[sample_token];
            for _ in 0..each_way {
                let link = if forward { &sample.next } else { &sample.prev };
                let Some(next) = self.samples.get(link) else { break };
                sample = next;
                if let Some(lidar) =
                    self.keyframes.get(&sample.token).and_then(|c| c.get("LIDAR_TOP"))
                {
                    tokens.push(lidar.clone());
                }
            }
        }
        tokens
    }

    /// Loads one frame with the CorrI2P preprocessing (module docs).
    pub fn load(
        &self,
        sample: &NuScenesSampleRef,
        config: &NuScenesConfig,
    ) -> Result<NuScenesFrame, DataError> {
        let lidar_row = self.data(&sample.lidar_token)?;
        let cloud_path = self.root.join(&lidar_row.filename);
        let name_token = |error: DataError, token: &str| match error {
            DataError::MissingFile { path, what } => {
                DataError::MissingFile { path, what: format!("{what} of sample_data {token}") }
            }
            other => other,
        };
        let mut scan = read_pcd_bin(&cloud_path).map_err(|e| name_token(e, &sample.lidar_token))?;

        let (neighbours, accumulation) = match config.accumulation {
            Accumulation::Single => (Vec::new(), AccumulationUsed::Single),
            Accumulation::SweepsOrKeyframes | Accumulation::Keyframes => {
                let sweeps = if config.accumulation == Accumulation::SweepsOrKeyframes {
                    self.sweep_tokens(
                        &sample.lidar_token,
                        config.sweeps_each_way,
                        config.sweep_step,
                    )?
                } else {
                    None
                };
                match sweeps {
                    Some(tokens) if !tokens.is_empty() => {
                        let n = tokens.len();
                        (tokens, AccumulationUsed::Sweeps(n))
                    }
                    _ => {
                        let tokens =
                            self.keyframe_tokens(&sample.sample_token, config.keyframes_each_way);
                        let used = if tokens.is_empty() {
                            AccumulationUsed::Single
                        } else {
                            AccumulationUsed::Keyframes(tokens.len())
                        };
                        (tokens, used)
                    }
                }
            }
        };
        let reference: Rigid3<Lidar, World> = self.sensor_to_world(lidar_row);
        let world_to_reference = reference.inverse();
        for token in &neighbours {
            let row = self.data(token)?;
            let path = self.root.join(&row.filename);
            let other = read_pcd_bin(&path).map_err(|e| name_token(e, token))?;
            let to_reference: Rigid3<Lidar, Lidar> =
                world_to_reference * self.sensor_to_world::<Lidar>(row);
            let moved = to_reference.transform_points_f32(&other.points);
            // poses far apart (a corrupt ego pose) move the neighbour out of any sensor's range
            crate::process::check_cloud(&path, &moved)?;
            scan.points.extend(moved);
            scan.reflectance.extend(other.reflectance);
        }

        // Ego-vehicle points, then voxels.
        let keep: Vec<bool> = scan
            .points
            .iter()
            .map(|p| !(p[0].abs() < EGO_HALF_WIDTH_M && p[1].abs() < EGO_HALF_LENGTH_M))
            .collect();
        let mut kept = VelodyneScan { points: Vec::new(), reflectance: Vec::new() };
        for (i, &k) in keep.iter().enumerate() {
            if k {
                kept.points.push(scan.points[i]);
                kept.reflectance.push(scan.reflectance[i]);
            }
        }
        let cloud = voxel_down_sample(&kept, config.voxel_size);

        // Image: top crop, ×0.2, and K to match.
        let image_path = self.data_path(&sample.camera_token)?;
        let full = RgbImage::load(&image_path).map_err(|e| name_token(e, &sample.camera_token))?;
        if full.height <= TOP_CROP_ROWS {
            return Err(DataError::ImageTooSmall {
                path: image_path,
                width: full.width,
                height: full.height,
                crop_width: full.width,
                crop_height: TOP_CROP_ROWS + 1,
            });
        }
        let cropped =
            full.crop(0, TOP_CROP_ROWS, full.width, full.height - TOP_CROP_ROWS).expect("inside");
        let (width, height) =
            cfi2p_geometry::camera::scaled_size(cropped.width, cropped.height, IMAGE_SCALE);
        let image = cropped.resize_linear(width, height);
        let mut k = self.camera_intrinsics(&sample.camera_token)?;
        k[(1, 2)] -= TOP_CROP_ROWS as f64;
        let mut k = k * IMAGE_SCALE;
        k[(2, 2)] = 1.0;

        Ok(NuScenesFrame {
            frame: CameraFrame {
                id: SampleId {
                    dataset: DatasetKind::NuScenes,
                    sequence: sample.scene.clone(),
                    frame: sample.index,
                    camera: "CAM_FRONT".into(),
                },
                image,
                points: cloud.points,
                sensor_to_camera: self
                    .lidar_to_camera(&sample.lidar_token, &sample.camera_token)?,
                intrinsics_f32: k.cast::<f32>(),
                image_path,
                cloud_path,
            },
            accumulation,
        })
    }

    /// Timestamp (µs) of a sample-data row.
    pub fn timestamp(&self, token: &str) -> Result<i64, DataError> {
        Ok(self.data(token)?.timestamp)
    }

    /// Timestamp (µs) of a sample (keyframe).
    pub fn sample_timestamp(&self, sample_token: &str) -> Option<i64> {
        self.samples.get(sample_token).map(|s| s.timestamp)
    }
}

/// Reads a nuScenes `.pcd.bin` (5 float32 a point: x, y, z, intensity, ring index).
pub fn read_pcd_bin(path: &Path) -> Result<VelodyneScan, DataError> {
    // nuScenes' own words: keyframes live under samples/, the frames between them under sweeps/
    let what = if path.components().any(|c| c.as_os_str() == "sweeps") {
        "LIDAR_TOP sweep"
    } else {
        "LIDAR_TOP keyframe"
    };
    if !path.is_file() {
        return Err(DataError::MissingFile { path: path.to_path_buf(), what: what.into() });
    }
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    let record = 4 * PCD_BIN_VALUES;
    if bytes.len() % record != 0 {
        return Err(DataError::OddSizedScan {
            path: path.to_path_buf(),
            what,
            len: bytes.len() as u64,
            record,
        });
    }
    let mut scan = VelodyneScan { points: Vec::new(), reflectance: Vec::new() };
    for chunk in bytes.chunks_exact(record) {
        let value = |k: usize| f32::from_le_bytes(chunk[4 * k..4 * k + 4].try_into().unwrap());
        scan.points.push([value(0), value(1), value(2)]);
        scan.reflectance.push(value(3));
    }
    crate::process::check_cloud(path, &scan.points)?;
    Ok(scan)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pcd_bin_is_five_floats_a_point() {
        let dir = std::env::temp_dir().join(format!("cfi2p-nuscenes-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.pcd.bin");
        let values: Vec<f32> = vec![1., 2., 3., 40., 0., 4., 5., 6., 50., 1.];
        std::fs::write(&path, values.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())
            .unwrap();
        let scan = read_pcd_bin(&path).unwrap();
        assert_eq!(scan.points, vec![[1., 2., 3.], [4., 5., 6.]]);
        assert_eq!(scan.reflectance, vec![40., 50.]);
        std::fs::write(&path, [0u8; 24]).unwrap();
        let message = read_pcd_bin(&path).unwrap_err().to_string();
        assert!(message.contains("a.pcd.bin") && message.contains("multiple of 20"), "{message}");
        // nuScenes' words, not KITTI's
        assert!(
            message.contains("LIDAR_TOP keyframe") && !message.contains("velodyne"),
            "{message}"
        );
        let sweeps = dir.join("sweeps");
        std::fs::create_dir_all(&sweeps).unwrap();
        let message = read_pcd_bin(&sweeps.join("b.pcd.bin")).unwrap_err().to_string();
        assert!(message.contains("missing LIDAR_TOP sweep"), "{message}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Tables of one scene with two keyframes (LIDAR_TOP and CAM_FRONT), written under
    /// `dir/v1.0-test/`; `edit` changes them first.
    fn write_tables(
        dir: &Path,
        edit: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>),
    ) {
        use serde_json::json;
        let q = json!([1.0, 0.0, 0.0, 0.0]);
        let row = |token: &str, sample: &str, calib: &str, prev: &str, next: &str| {
            json!({"token": token, "sample_token": sample, "ego_pose_token": format!("e{token}"),
                   "calibrated_sensor_token": calib, "timestamp": 1, "is_key_frame": true,
                   "filename": format!("samples/{token}"), "prev": prev, "next": next})
        };
        let mut tables = serde_json::Map::new();
        tables.insert(
            "scene".into(),
            json!([{"token": "sc", "name": "scene-1",
            "first_sample_token": "s1", "nbr_samples": 2}]),
        );
        tables.insert(
            "sample".into(),
            json!([
            {"token": "s1", "timestamp": 1, "prev": "", "next": "s2", "scene_token": "sc"},
            {"token": "s2", "timestamp": 2, "prev": "s1", "next": "", "scene_token": "sc"}]),
        );
        tables.insert(
            "sample_data".into(),
            json!([
                row("l1", "s1", "cl", "", "l2"),
                row("l2", "s2", "cl", "l1", ""),
                row("c1", "s1", "cc", "", "c2"),
                row("c2", "s2", "cc", "c1", "")
            ]),
        );
        tables.insert(
            "ego_pose".into(),
            json!(["el1", "el2", "ec1", "ec2"].map(
                |t| json!({"token": t, "translation": [1.0, 2.0, 0.0], "rotation": q.clone()})
            )),
        );
        tables.insert("calibrated_sensor".into(), json!([
            {"token": "cl", "sensor_token": "sl", "translation": [0.0, 0.0, 1.8], "rotation": q.clone(),
             "camera_intrinsic": []},
            {"token": "cc", "sensor_token": "sc", "translation": [1.0, 0.0, 1.5],
             "rotation": [0.5, -0.5, 0.5, -0.5],
             "camera_intrinsic": [[100.0, 0.0, 32.0], [0.0, 100.0, 60.0], [0.0, 0.0, 1.0]]}]));
        tables.insert(
            "sensor".into(),
            json!([{"token": "sl", "channel": "LIDAR_TOP"},
            {"token": "sc", "channel": "CAM_FRONT"}]),
        );
        edit(&mut tables);
        let version = dir.join("v1.0-test");
        std::fs::create_dir_all(&version).unwrap();
        for (name, rows) in tables {
            std::fs::write(version.join(format!("{name}.json")), rows.to_string()).unwrap();
        }
    }

    /// Fuzz finding (`cfi2p-fuzz --target nuscenes-tables --replay 0x81987385bc9c3cd3`): an
    /// ego pose with rotation `[0, 0, 0, 0]` opened fine, turned the accumulated neighbour
    /// keyframe into NaN points, and voxel down-sampling then indexed with `usize::MAX`.
    #[test]
    fn a_pose_that_is_not_a_rotation_is_a_table_error() {
        let dir = std::env::temp_dir().join(format!("cfi2p-nuscenes-poses-{}", std::process::id()));
        write_tables(&dir, |_| {});
        let devkit = NuScenesDevkit::open(&dir, "v1.0-test").unwrap();
        assert_eq!(devkit.samples(&["scene-1".into()]).unwrap().len(), 2);
        for (table, field, value) in [
            ("ego_pose", "rotation", serde_json::json!([0.0, 0.0, 0.0, 0.0])),
            ("calibrated_sensor", "rotation", serde_json::json!([1.5, 0.0, 0.0, 0.0])),
        ] {
            write_tables(&dir, |t| t[table][0][field] = value);
            let message = NuScenesDevkit::open(&dir, "v1.0-test").unwrap_err().to_string();
            assert!(
                message.contains(&format!("{table}.json")) && message.contains("unit quaternion"),
                "{message}"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A `next` chain that loops, with `nbr_samples` huge, kept `samples` walking (and
    /// pushing the same keyframes) for as many steps as the table claimed.
    #[test]
    fn a_sample_chain_that_loops_is_a_table_error() {
        let dir = std::env::temp_dir().join(format!("cfi2p-nuscenes-loop-{}", std::process::id()));
        write_tables(&dir, |t| {
            t["sample"][1]["next"] = "s1".into();
            t["scene"][0]["nbr_samples"] = u64::MAX.into();
        });
        let devkit = NuScenesDevkit::open(&dir, "v1.0-test").unwrap();
        let message = devkit.samples(&["scene-1".into()]).unwrap_err().to_string();
        assert!(
            message.contains("sample.json") && message.contains("returns to sample s1"),
            "{message}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn quaternions_are_w_first() {
        // 90° about z: [cos 45°, 0, 0, sin 45°].
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let t: Rigid3<Lidar, Ego> = rigid(&[1.0, 0.0, 0.0], &[h, 0.0, 0.0, h]);
        let p = t.transform_point(&nalgebra::Point3::new(1.0, 0.0, 0.0));
        assert!((p - nalgebra::Point3::new(1.0, 1.0, 0.0)).norm() < 1e-12);
    }
}
