//! The reference per-sample processing (spec §1.4, `KittiDataset.__getitem__`), shared by every
//! dataset: into the camera frame, resample, resize, crop, the intrinsics chain, jitter,
//! projection and mask, perturbation, nodes and point→node.
//!
//! Numerics follow the reference: geometry in float64 from float32 inputs, the intrinsics chain
//! in float32, rounding half to even.

use std::path::{Path, PathBuf};

use cfi2p_geometry::camera::scaled_size;
use cfi2p_geometry::frames::{Camera, Lidar};
use cfi2p_geometry::{GeometryError, PinholeCamera, Rigid3};
use nalgebra::{Matrix3, Matrix4, Rotation3};
use serde::{Deserialize, Serialize};

use crate::augment::ColorJitterConfig;
use crate::draws::SampleDraws;
use crate::perturb::{PerturbationConfig, ReferencePerturbation};
use crate::sampling::{farthest_point_sampling, nearest_node_indices, resample_indices};
use crate::{DataError, RgbImage, Sample, SampleId};

/// Train mode crops at random and jitters colours; eval mode (val/test) crops at the centre.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Mode {
    Train,
    Eval,
}

/// Sizes and ranges of the processing; [`ProcessingConfig::kitti`] is the reference's (and
/// the default of every field left out of a config file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProcessingConfig {
    /// Points per sample `N` (40960).
    pub num_points: usize,
    /// Image scale before cropping (0.5 for KITTI; 1.0 where the image is already small).
    pub resize_scale: f64,
    /// Network input size (512×160 KITTI, 320×160 nuScenes).
    pub crop_width: usize,
    pub crop_height: usize,
    /// Scale of the matching grid relative to the crop (0.25).
    pub grid_scale: f64,
    /// Nodes `M` (1280), chosen by FPS among `node_candidates` random points (1280·8).
    pub num_nodes: usize,
    pub node_candidates: usize,
    pub perturbation: PerturbationConfig,
    pub color_jitter: ColorJitterConfig,
}

impl Default for ProcessingConfig {
    fn default() -> Self {
        Self::kitti()
    }
}

impl ProcessingConfig {
    /// The reference KITTI configuration (`config/KittiConfig.py`).
    pub fn kitti() -> Self {
        Self {
            num_points: 40960,
            resize_scale: 0.5,
            crop_width: 512,
            crop_height: 160,
            grid_scale: 0.25,
            num_nodes: 1280,
            node_candidates: 1280 * 8,
            perturbation: PerturbationConfig::default(),
            color_jitter: ColorJitterConfig::default(),
        }
    }

    /// The matching grid `(Wc, Hc)` (128×40 for KITTI).
    pub fn grid_size(&self) -> (usize, usize) {
        (
            (self.crop_width as f64 * self.grid_scale) as usize,
            (self.crop_height as f64 * self.grid_scale) as usize,
        )
    }

    /// Checks the sizes and ranges: positive counts and scales, and perturbation and colour
    /// jitter ranges the draws can use (finite; a NaN or infinite amplitude would only fail,
    /// or panic in the range sampler, at the first sample of a run).
    pub fn validate(&self) -> Result<(), DataError> {
        let bad = |what: &str| Err(DataError::Config(what.to_string()));
        if self.num_points == 0 || self.num_nodes == 0 {
            return bad("num_points and num_nodes must be positive");
        }
        if self.node_candidates < self.num_nodes || self.node_candidates > self.num_points {
            return bad("need num_nodes ≤ node_candidates ≤ num_points");
        }
        if !(self.resize_scale > 0.0 && self.grid_scale > 0.0) {
            return bad("resize_scale and grid_scale must be positive");
        }
        self.perturbation
            .validate()
            .map_err(|e| DataError::Config(format!("perturbation: {e}")))?;
        let jitter = &self.color_jitter;
        for (name, (lo, hi), range) in [
            ("brightness", jitter.brightness, (0.0, f64::MAX)),
            ("contrast", jitter.contrast, (0.0, f64::MAX)),
            ("saturation", jitter.saturation, (0.0, f64::MAX)),
            ("hue", jitter.hue, (-0.5, 0.5)),
        ] {
            // (a reversed interval draws its low end, as before)
            if !(lo >= range.0 && lo <= range.1 && hi >= range.0 && hi <= range.1) {
                return Err(DataError::Config(format!(
                    "color_jitter.{name} = ({lo}, {hi}) must lie within [{}, {}]",
                    range.0, range.1
                )));
            }
        }
        Ok(())
    }
}

/// One camera image with its point cloud, as loaded from a dataset, before processing.
#[derive(Debug, Clone)]
pub struct CameraFrame {
    pub id: SampleId,
    /// Full-resolution RGB image.
    pub image: RgbImage,
    /// `[M, 3]` raw cloud in the sensor frame (Velodyne for KITTI), float32.
    pub points: Vec<[f32; 3]>,
    /// Sensor (LiDAR) → camera (`P_key·Tr` for KITTI), float64, numbers kept as read.
    pub sensor_to_camera: Rigid3<Lidar, Camera>,
    /// Full-resolution intrinsics of the image, float32 (`P_key[:, :3]`).
    pub intrinsics_f32: Matrix3<f32>,
    /// The files the frame was read from, for error messages.
    pub image_path: PathBuf,
    pub cloud_path: PathBuf,
}

/// The intrinsics after each step (spec §1.4 steps 3, 5, 6, 7), float32 like the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntrinsicsChain {
    pub full: Matrix3<f32>,
    pub resized: Matrix3<f32>,
    pub cropped: Matrix3<f32>,
    pub grid: Matrix3<f32>,
}

impl IntrinsicsChain {
    /// `K_half = s·K` (`K[2,2] = 1`), `K_crop = K_half − (dx, dy)` on the principal point,
    /// `K_grid = g·K_crop` (`K[2,2] = 1`), each in float32.
    pub fn new(
        full: Matrix3<f32>,
        resize_scale: f64,
        crop: (usize, usize),
        grid_scale: f64,
    ) -> Self {
        let scale = |k: &Matrix3<f32>, s: f64| {
            let mut out = k * s as f32;
            out[(2, 2)] = 1.0;
            out
        };
        let resized = scale(&full, resize_scale);
        let mut cropped = resized;
        cropped[(0, 2)] -= crop.0 as f32;
        cropped[(1, 2)] -= crop.1 as f32;
        let grid = scale(&cropped, grid_scale);
        Self { full, resized, cropped, grid }
    }
}

/// Intermediate values of one run, for parity tests and diagnostics.
#[derive(Debug, Clone)]
pub struct ProcessTrace {
    /// `[N]` indices into the raw cloud (reference `choice_idx`, tiled when `M < N`).
    pub point_indices: Vec<usize>,
    /// `[N, 3]` resampled cloud in the camera frame, float64, before the perturbation.
    pub points_camera: Vec<[f64; 3]>,
    /// `(width, height)` after resizing.
    pub resized_size: (usize, usize),
    /// Crop corner `(dx, dy)` in the resized image.
    pub crop_offset: (usize, usize),
    pub intrinsics: IntrinsicsChain,
    /// `[node_candidates]` indices into the `N` points.
    pub node_candidate_indices: Vec<usize>,
    /// `[M]` FPS order, indices into the candidates.
    pub fps_order: Vec<usize>,
    /// `[M, 3]` nodes in float64, perturbed frame.
    pub nodes_f64: Vec<[f64; 3]>,
}

/// `R·p + t` for every point, float32 in, float64 out, summed `((r0·x + r1·y) + r2·z) + t` like
/// the reference's `np.dot(R, pc) + t`.
///
/// # Shapes
/// - `points`: `[N, 3]` in `From` → `[N, 3]` in `To`.
pub fn transform_points<From, To>(
    points: &[[f32; 3]],
    transform: &Rigid3<From, To>,
) -> Vec<[f64; 3]> {
    let (r, t) = (transform.rotation.matrix(), &transform.translation);
    points
        .iter()
        .map(|p| {
            let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
            std::array::from_fn(|i| r[(i, 0)] * x + r[(i, 1)] * y + r[(i, 2)] * z + t[i])
        })
        .collect()
}

/// A homogeneous matrix as a rigid transform, validated as rigid by [`Rigid3::from_matrix4`]
/// but with its numbers kept bit for bit (not re-orthonormalised): the reference applies the
/// float32 KITTI calibration as it is, orthonormal only to ~1e-6.
pub fn rigid_from_matrix_as_is<From, To>(
    m: &Matrix4<f64>,
) -> Result<Rigid3<From, To>, GeometryError> {
    Rigid3::<From, To>::from_matrix4(m)?;
    Ok(Rigid3::new(
        Rotation3::from_matrix_unchecked(m.fixed_view::<3, 3>(0, 0).into_owned()),
        m.fixed_view::<3, 1>(0, 3).into_owned(),
    ))
}

/// Camera-frame points projected at the grid scale (spec §1.4 step 9).
#[derive(Debug, Clone, PartialEq)]
pub struct Projection {
    /// `[N]` rounded (half to even) `(x, y)`.
    pub pixels: Vec<[i64; 2]>,
    /// `[N]` float `(u, v)`.
    pub pixels_float: Vec<[f32; 2]>,
    /// `[N]` depth z.
    pub depths: Vec<f32>,
    /// `[N]` rounded pixel inside `grid_width × grid_height` and z > 0.
    pub masks: Vec<bool>,
}

/// `np.dot(K, pc)`, division by the third row (exactly z), `np.round`, and the in-picture test
/// `0 ≤ x ≤ Wc − 1 ∧ 0 ≤ y ≤ Hc − 1 ∧ z > 0`, all in float64 with the float32 `K` widened.
///
/// # Shapes
/// - `points_camera`: `[N, 3]` camera frame; `k_grid`: `[3, 3]` at the grid scale.
pub fn project_points(
    points_camera: &[[f64; 3]],
    k_grid: &Matrix3<f32>,
    grid_width: usize,
    grid_height: usize,
) -> Projection {
    let k = k_grid.cast::<f64>();
    let (max_x, max_y) = (grid_width as f64 - 1.0, grid_height as f64 - 1.0);
    let n = points_camera.len();
    let mut out = Projection {
        pixels: Vec::with_capacity(n),
        pixels_float: Vec::with_capacity(n),
        depths: Vec::with_capacity(n),
        masks: Vec::with_capacity(n),
    };
    for p in points_camera {
        let z = p[2];
        let u = (k[(0, 0)] * p[0] + k[(0, 1)] * p[1] + k[(0, 2)] * z) / z;
        let v = (k[(1, 0)] * p[0] + k[(1, 1)] * p[1] + k[(1, 2)] * z) / z;
        let (x, y) = (u.round_ties_even(), v.round_ties_even());
        out.masks.push(x >= 0.0 && x <= max_x && y >= 0.0 && y <= max_y && z > 0.0);
        out.pixels.push([x as i64, y as i64]);
        out.pixels_float.push([u as f32, v as f32]);
        out.depths.push(z as f32);
    }
    out
}

/// The reference's centre crop `(int((W − w)/2), int((H − h)/2))`.
pub fn centre_crop_offset(
    width: usize,
    height: usize,
    crop_width: usize,
    crop_height: usize,
) -> (usize, usize) {
    ((width - crop_width) / 2, (height - crop_height) / 2)
}

/// Runs spec §1.4 on one frame.
pub fn process_frame(
    frame: &CameraFrame,
    config: &ProcessingConfig,
    mode: Mode,
    draws: &mut dyn SampleDraws,
) -> Result<Sample, DataError> {
    process_frame_traced(frame, config, mode, draws).map(|(sample, _)| sample)
}

/// The largest coordinate magnitude a cloud may have, metres: LiDARs see ≤ 250 m, and a KITTI
/// or nuScenes map fragment stays well within this; beyond it the voxel keys of the raw
/// pipeline would saturate.
pub const MAX_COORDINATE_M: f32 = 1000.0;

/// Checks that every point is finite and within [`MAX_COORDINATE_M`] on each axis; the error
/// names `path` and the first bad point.
pub fn check_cloud(path: &Path, points: &[[f32; 3]]) -> Result<(), DataError> {
    for (index, p) in points.iter().enumerate() {
        if !p.iter().all(|v| v.is_finite()) {
            return Err(DataError::NonFinitePoint { path: path.to_path_buf(), index, value: *p });
        }
        if p.iter().any(|v| v.abs() > MAX_COORDINATE_M) {
            return Err(DataError::PointOutOfRange {
                path: path.to_path_buf(),
                index,
                value: *p,
                limit_m: MAX_COORDINATE_M,
            });
        }
    }
    Ok(())
}

/// How many distinct points `points` has, counting no further than `enough`.
fn distinct_points(points: &[[f32; 3]], enough: usize) -> usize {
    let mut seen = std::collections::HashSet::with_capacity(enough.min(points.len()));
    for p in points {
        seen.insert(p.map(f32::to_bits));
        if seen.len() >= enough {
            break;
        }
    }
    seen.len()
}

/// [`process_frame`], also returning the intermediate values.
pub fn process_frame_traced(
    frame: &CameraFrame,
    config: &ProcessingConfig,
    mode: Mode,
    draws: &mut dyn SampleDraws,
) -> Result<(Sample, ProcessTrace), DataError> {
    config.validate()?;
    if frame.points.is_empty() {
        return Err(DataError::TooFewPoints {
            path: frame.cloud_path.clone(),
            what: "empty cloud".into(),
        });
    }
    check_cloud(&frame.cloud_path, &frame.points)?;
    // FPS picks `num_nodes` nodes: with fewer distinct points, nodes repeat and own nothing
    let distinct = distinct_points(&frame.points, config.num_nodes);
    if distinct < config.num_nodes {
        return Err(DataError::TooFewPoints {
            path: frame.cloud_path.clone(),
            what: format!(
                "{distinct} distinct points; the processing needs at least num_nodes = {}",
                config.num_nodes
            ),
        });
    }

    // 1. Resample to N points (step 4), then into the camera frame (step 2; per point, so the
    //    order of the two does not change any value).
    let point_indices =
        resample_indices(frame.points.len(), config.num_points, |m, n| draws.point_subset(m, n))?;
    let resampled: Vec<[f32; 3]> = point_indices.iter().map(|&i| frame.points[i]).collect();
    let points_camera = transform_points(&resampled, &frame.sensor_to_camera);

    // 2. Resize, crop (steps 5–6).
    let (resized_width, resized_height) =
        scaled_size(frame.image.width, frame.image.height, config.resize_scale);
    if resized_width < config.crop_width || resized_height < config.crop_height {
        return Err(DataError::ImageTooSmall {
            path: frame.image_path.clone(),
            width: resized_width,
            height: resized_height,
            crop_width: config.crop_width,
            crop_height: config.crop_height,
        });
    }
    let resized = frame.image.resize_linear(resized_width, resized_height);
    let crop_offset = match mode {
        Mode::Train => draws
            .crop_offset(resized_width - config.crop_width, resized_height - config.crop_height)?,
        Mode::Eval => {
            centre_crop_offset(resized_width, resized_height, config.crop_width, config.crop_height)
        }
    };
    let mut img = resized
        .crop(crop_offset.0, crop_offset.1, config.crop_width, config.crop_height)
        .expect("crop offset within the resized image");

    // 3. Intrinsics chain (steps 3, 5, 6, 7).
    let intrinsics = IntrinsicsChain::new(
        frame.intrinsics_f32,
        config.resize_scale,
        crop_offset,
        config.grid_scale,
    );
    let (cx, cy) = (intrinsics.cropped[(0, 2)], intrinsics.cropped[(1, 2)]);
    let inside = |c: f32, side: usize| (0.0..side as f32).contains(&c);
    if !inside(cx, config.crop_width) || !inside(cy, config.crop_height) {
        return Err(DataError::ImageCalibrationMismatch {
            path: frame.image_path.clone(),
            width: frame.image.width,
            height: frame.image.height,
            cx,
            cy,
            crop_width: config.crop_width,
            crop_height: config.crop_height,
        });
    }

    // 4. Colour jitter (step 8, train only).
    if mode == Mode::Train {
        draws.color_jitter(&config.color_jitter)?.apply(&mut img);
    }

    // 5. Projection and in-picture mask, before the perturbation (step 9).
    let (grid_width, grid_height) = config.grid_size();
    let projection = project_points(&points_camera, &intrinsics.grid, grid_width, grid_height);
    let num_points = points_camera.len();

    // 6. Perturbation and ground-truth pose (steps 10–11).
    let perturbation = ReferencePerturbation::from_draws(draws.perturbation(&config.perturbation)?);
    let points_perturbed: Vec<[f64; 3]> =
        points_camera.iter().map(|p| perturbation.apply(p)).collect();

    // 7. Nodes: FPS over a random subset, in FPS order (step 12); point → node (step 13).
    let node_candidate_indices = draws.node_subset(num_points, config.node_candidates)?;
    let candidates: Vec<[f64; 3]> =
        node_candidate_indices.iter().map(|&i| points_perturbed[i]).collect();
    let fps_start = draws.fps_start(candidates.len())?;
    let fps_order = farthest_point_sampling(&candidates, config.num_nodes, fps_start);
    let nodes_f64: Vec<[f64; 3]> = fps_order.iter().map(|&i| candidates[i]).collect();
    let pcd_node_indices = nearest_node_indices(&points_perturbed, &nodes_f64);

    let to_f32 = |p: &[f64; 3]| p.map(|v| v as f32);
    let k_grid = intrinsics.grid;
    let sample = Sample {
        id: frame.id.clone(),
        seed: draws.seed(),
        img: img.to_chw_f32(),
        img_height: config.crop_height,
        img_width: config.crop_width,
        grid_height,
        grid_width,
        pcd_points: points_perturbed.iter().map(to_f32).collect(),
        pcd_nodes: nodes_f64.iter().map(to_f32).collect(),
        pcd_node_indices,
        pcd_pixels: projection.pixels,
        pcd_pixels_float: projection.pixels_float,
        pcd_depths: projection.depths,
        pcd_masks: projection.masks,
        intrinsics: PinholeCamera::new(
            k_grid[(0, 0)] as f64,
            k_grid[(1, 1)] as f64,
            k_grid[(0, 2)] as f64,
            k_grid[(1, 2)] as f64,
        ),
        intrinsics_f32: k_grid,
        gt_pose: perturbation.gt_pose,
        gt_pose_f32: perturbation.perturbed_to_camera_f32,
        perturbation,
    };
    let trace = ProcessTrace {
        point_indices,
        points_camera,
        resized_size: (resized_width, resized_height),
        crop_offset,
        intrinsics,
        node_candidate_indices,
        fps_order,
        nodes_f64,
    };
    Ok((sample, trace))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::draws::SeededDraws;
    use crate::{DatasetKind, SampleDraws};
    use cfi2p_geometry::frames::Perturbed;
    use rand::{RngExt, SeedableRng};

    /// Fuzz finding (`cfi2p-fuzz --target experiment-toml --replay 0xabad30ac50becb84`): a
    /// config with `rotation_max_rad = [0.0, 1.5707963, nan]` passed every check and failed
    /// only at a run's first sample; an infinite colour-jitter bound would panic in the range
    /// sampler there.
    #[test]
    fn ranges_the_draws_cannot_use_are_config_errors() {
        let mut config = ProcessingConfig::kitti();
        config.validate().unwrap();
        config.perturbation.rotation_max_rad = [0.0, 1.5, f64::NAN];
        let message = config.validate().unwrap_err().to_string();
        assert!(message.contains("rotation_max_rad[2]"), "{message}");
        for (jitter, name) in [
            (
                ColorJitterConfig { brightness: (0.8, f64::INFINITY), ..Default::default() },
                "brightness",
            ),
            (ColorJitterConfig { hue: (-0.1, f64::NAN), ..Default::default() }, "hue"),
            (ColorJitterConfig { contrast: (-1.0, 1.2), ..Default::default() }, "contrast"),
        ] {
            let config = ProcessingConfig { color_jitter: jitter, ..ProcessingConfig::kitti() };
            let message = config.validate().unwrap_err().to_string();
            assert!(message.contains(&format!("color_jitter.{name}")), "{message}");
        }
    }

    /// A small frame: 3000 points in front of a 200×100 camera, identity extrinsics.
    fn small_frame() -> CameraFrame {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let points = (0..3000)
            .map(|_| {
                [
                    rng.random_range(-20.0..20.0),
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-5.0..40.0),
                ]
            })
            .collect();
        let data = (0..200 * 100 * 3).map(|i| (i % 251) as u8).collect();
        CameraFrame {
            id: SampleId {
                dataset: DatasetKind::Synthetic,
                sequence: "t".into(),
                frame: 0,
                camera: "c".into(),
            },
            image: RgbImage::new(200, 100, data).unwrap(),
            points,
            sensor_to_camera: Rigid3::identity(),
            intrinsics_f32: Matrix3::new(100.0, 0.0, 100.0, 0.0, 100.0, 50.0, 0.0, 0.0, 1.0),
            image_path: "img.png".into(),
            cloud_path: "cloud.bin".into(),
        }
    }

    fn small_config() -> ProcessingConfig {
        ProcessingConfig {
            num_points: 2048,
            crop_width: 64,
            crop_height: 32,
            num_nodes: 64,
            node_candidates: 512,
            ..ProcessingConfig::kitti()
        }
    }

    #[test]
    fn a_moved_cloud_keeps_its_camera_coordinates() {
        let (frame, config) = (small_frame(), small_config());
        let sample = process_frame(&frame, &config, Mode::Train, &mut SeededDraws::new(5)).unwrap();
        let moved: Rigid3<Perturbed, Perturbed> = Rigid3::new(
            cfi2p_geometry::transform::rotation_y(0.7),
            nalgebra::Vector3::new(3.0, -0.5, 8.0),
        );
        let m = sample.with_cloud_moved(&moved);
        // every point and node, mapped to the camera with its sample's GT, lands where it did
        for (a, b) in sample
            .pcd_points
            .iter()
            .chain(&sample.pcd_nodes)
            .zip(m.pcd_points.iter().chain(&m.pcd_nodes))
        {
            let pa = sample.gt_pose.transform_point(&a.map(f64::from).into());
            let pb = m.gt_pose.transform_point(&b.map(f64::from).into());
            // float32 coordinates of points up to tens of metres away
            assert!((pa - pb).norm() < 1e-4, "{pa} vs {pb}");
        }
        let back = m.gt_pose_f32.cast::<f64>() - m.gt_pose.to_matrix4();
        assert!(back.abs().max() < 1e-5);
        assert_eq!((&m.pcd_pixels, &m.pcd_masks), (&sample.pcd_pixels, &sample.pcd_masks));
        assert_ne!(m.pcd_points, sample.pcd_points);
    }

    #[test]
    fn seeded_processing_is_deterministic_and_consistent() {
        let (frame, config) = (small_frame(), small_config());
        let run = |seed| {
            process_frame(&frame, &config, Mode::Train, &mut SeededDraws::new(seed)).unwrap()
        };
        let (a, b, c) = (run(3), run(3), run(4));
        assert_eq!(a.pcd_points, b.pcd_points);
        assert_eq!(a.img, b.img);
        assert_eq!(a.pcd_node_indices, b.pcd_node_indices);
        assert_ne!(a.pcd_points, c.pcd_points);
        assert_eq!(a.seed, Some(3));

        assert_eq!(a.img.len(), 3 * 32 * 64);
        assert_eq!((a.grid_width, a.grid_height), (16, 8));
        assert_eq!((a.num_points(), a.num_nodes()), (2048, 64));
        // Every node owns at least itself; the mask agrees with the rounded pixels and depth.
        let mut owned = vec![0usize; 64];
        a.pcd_node_indices.iter().for_each(|&n| owned[n as usize] += 1);
        assert!(owned.iter().all(|&n| n > 0));
        for i in 0..a.num_points() {
            let [x, y] = a.pcd_pixels[i];
            let inside = (0..16).contains(&x) && (0..8).contains(&y) && a.pcd_depths[i] > 0.0;
            assert_eq!(a.pcd_masks[i], inside);
        }
        assert!(a.num_in_picture() > 0);
        // The GT pose maps the perturbed cloud back onto the camera-frame depths.
        for i in (0..a.num_points()).step_by(97) {
            let p = a.pcd_points[i].map(f64::from);
            let back = a.gt_pose.transform_point(&p.into());
            assert!((back.z - a.pcd_depths[i] as f64).abs() < 1e-3);
        }
    }

    #[test]
    fn eval_mode_uses_the_centre_crop_and_no_jitter_draw() {
        let (frame, config) = (small_frame(), small_config());
        let (_, trace) =
            process_frame_traced(&frame, &config, Mode::Eval, &mut SeededDraws::new(1)).unwrap();
        // 200×100 → 100×50, crop 64×32: ((100 − 64)/2, (50 − 32)/2).
        assert_eq!(trace.resized_size, (100, 50));
        assert_eq!(trace.crop_offset, (18, 9));
        assert_eq!(trace.intrinsics.grid[(0, 2)], ((100.0f32 * 0.5) - 18.0) * 0.25);
    }

    #[test]
    fn bad_frames_are_typed_errors() {
        let config = small_config();
        let mut frame = small_frame();
        frame.points[17][1] = f32::NAN;
        let error =
            process_frame(&frame, &config, Mode::Eval, &mut SeededDraws::new(0)).unwrap_err();
        assert!(matches!(error, DataError::NonFinitePoint { index: 17, .. }), "{error}");

        let mut frame = small_frame();
        frame.image = RgbImage::new(120, 60, vec![0; 120 * 60 * 3]).unwrap();
        let error =
            process_frame(&frame, &config, Mode::Eval, &mut SeededDraws::new(0)).unwrap_err();
        let message = error.to_string();
        assert!(message.contains("img.png") && message.contains("60×30"), "{message}");

        let bad = ProcessingConfig { node_candidates: 10, ..small_config() };
        assert!(process_frame(&small_frame(), &bad, Mode::Eval, &mut SeededDraws::new(0)).is_err());

        // Fewer raw points than N: the tiling rule fills up.
        let mut frame = small_frame();
        frame.points.truncate(900);
        let mut draws = SeededDraws::new(0);
        let (_, trace) =
            process_frame_traced(&frame, &config, Mode::Eval, &mut draws as &mut dyn SampleDraws)
                .unwrap();
        assert_eq!(trace.point_indices.len(), 2048);
        assert_eq!(
            &trace.point_indices[..1800],
            &(0..1800).map(|i| i % 900).collect::<Vec<_>>()[..]
        );
    }
}
