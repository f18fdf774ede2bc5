//! One image and one point cloud in, the pose out (the paper's Fig. 7 use): the cloud is fed
//! as it is (no perturbation, its own frame), so the estimate maps the cloud's frame into the
//! camera. With a ground-truth pose the errors are reported and the correspondences coloured
//! (green within [`OVERLAY_INLIER_PX`] of the GT projection, red beyond).

use std::path::Path;
use std::time::Instant;

use cfi2p_data::kitti_raw::read_velodyne_bin;
use cfi2p_data::npy::NpyArray;
use cfi2p_data::nuscenes::read_pcd_bin;
use cfi2p_data::perturb::PerturbationConfig;
use cfi2p_data::{CameraFrame, DatasetKind, Mode, RgbImage, SampleId, SeededDraws, process_frame};
use cfi2p_geometry::Rigid3;
use cfi2p_geometry::frames::{Camera, Lidar};
use cfi2p_geometry::metrics::{PoseErrors, pose_errors};
use cfi2p_geometry::pnp::ransac::solve_pnp_ransac_f32;
use nalgebra::{Matrix3, Point3};
use serde::{Deserialize, Serialize};

use crate::config::ExperimentConfig;
use crate::error::{Result, TrainError};
use crate::trainer::batcher;

/// A correspondence is drawn green when its predicted pixel lies within this distance of the
/// GT projection (pixels at 1/4 scale; the largest τ_d of the paper's Table 1).
pub const OVERLAY_INLIER_PX: f32 = 3.0;

/// The fewest cloud points in the picture a pose can be solved from (PnP's minimum).
pub const MIN_IN_PICTURE: usize = 4;

/// The pose file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegistrationResult {
    /// Rotation, cloud frame → camera, row-major 3×3.
    pub rotation: [[f64; 3]; 3],
    /// Translation (m), `x_cam = R·x + t`.
    pub translation: [f64; 3],
    /// Correspondences handed to PnP.
    pub correspondences: usize,
    /// RANSAC inliers.
    pub inliers: usize,
    /// Loading and preprocessing, network, PnP, ms.
    pub time_ms: [f64; 3],
    /// Errors against the given ground truth.
    pub errors: Option<PoseErrors>,
}

/// Reads a cloud: KITTI `.bin` (x, y, z, reflectance), nuScenes `.pcd.bin` (5 floats), or an
/// `.npy` of shape `[N, ≥3]` (or `[≥3, N]`) float32.
pub fn read_cloud(path: &Path) -> Result<Vec<[f32; 3]>> {
    let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
    if name.ends_with(".pcd.bin") {
        return read_pcd_bin(path).map(|s| s.points).map_err(TrainError::Data);
    }
    if name.ends_with(".bin") {
        return read_velodyne_bin(path).map(|s| s.points).map_err(TrainError::Data);
    }
    if name.ends_with(".npy") {
        let a = NpyArray::<f32>::read(path).map_err(TrainError::Data)?;
        let bad = || {
            TrainError::Other(format!(
                "{}: shape {:?}, expected [N, ≥3] or [≥3, N]",
                path.display(),
                a.shape
            ))
        };
        return match *a.shape.as_slice() {
            [n, c] if c >= 3 && (c <= 5 || c < n) => {
                Ok((0..n).map(|i| [a.data[i * c], a.data[i * c + 1], a.data[i * c + 2]]).collect())
            }
            [c, n] if c >= 3 => {
                Ok((0..n).map(|i| [a.data[i], a.data[n + i], a.data[2 * n + i]]).collect())
            }
            _ => Err(bad()),
        };
    }
    Err(TrainError::Other(format!(
        "{}: unknown cloud format (expected .bin, .pcd.bin or .npy)",
        path.display()
    )))
}

/// Registers `image` (full resolution, intrinsics `fx, fy, cx, cy` in its pixels) against
/// `cloud`; writes `pose.json`, [`OVERLAY`] and [`OVERLAY_POINTS`] into `out_dir`.
///
/// `prior` is a rough cloud → camera pose (a nominal mounting, the last frame's pose): the
/// network is trained on clouds in camera axes (y down, z forward) up to a perturbation about
/// the vertical axis, so a cloud in another sensor's axes (KITTI's Velodyne: x forward, z up) is
/// first mapped with the prior, and the returned pose is the refinement composed with it.
/// `None` feeds the cloud as it is.
pub fn register(
    config: &ExperimentConfig,
    model: &cfi2p_model::fine::FineI2P,
    image: &Path,
    cloud: &Path,
    intrinsics: [f64; 4],
    prior: Option<Rigid3<Lidar, Camera>>,
    gt: Option<Rigid3<Lidar, Camera>>,
    out_dir: &Path,
) -> Result<RegistrationResult> {
    let prior_given = if prior.is_some() { "with the prior pose" } else { "without a prior pose" };
    let prior = prior.unwrap_or_else(Rigid3::identity);
    let t0 = Instant::now();
    let rgb = RgbImage::load(image).map_err(TrainError::Data)?;
    let points = read_cloud(cloud)?;
    let [fx, fy, cx, cy] = intrinsics.map(|v| v as f32);
    let frame = CameraFrame {
        id: SampleId {
            dataset: DatasetKind::KittiOdometry,
            sequence: "register".into(),
            frame: 0,
            camera: "cam".into(),
        },
        image: rgb,
        points,
        sensor_to_camera: prior,
        intrinsics_f32: Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0),
        image_path: image.to_path_buf(),
        cloud_path: cloud.to_path_buf(),
    };
    let mut processing = config.data.processing();
    processing.perturbation =
        PerturbationConfig { rotation_max_rad: [0.0; 3], translation_max_m: [0.0; 3] };
    let sample =
        process_frame(&frame, &processing, Mode::Eval, &mut SeededDraws::new(config.data.seed))
            .map_err(TrainError::Data)?;
    // with fewer, PnP cannot run; say so before the network, naming the inputs
    if sample.num_in_picture() < MIN_IN_PICTURE {
        return Err(TrainError::Other(format!(
            "{}: {} of its {} sampled points project into {} (in front of the camera, inside the \
             crop) {prior_given}; registration needs at least {MIN_IN_PICTURE}",
            cloud.display(),
            sample.num_in_picture(),
            sample.num_points(),
            image.display()
        )));
    }
    let device = model.bin_score.val().device();
    let batch = batcher(config)?.try_batch(vec![sample.clone()], &device)?;
    let data_ms = t0.elapsed().as_secs_f64() * 1e3;
    let t1 = Instant::now();
    let (_, ex) =
        model.correspondences(batch.input, config.evaluation.count_rule, config.data.seed);
    let network_ms = t1.elapsed().as_secs_f64() * 1e3;
    let t2 = Instant::now();
    let ransac = config.evaluation.ransac();
    let solved =
        solve_pnp_ransac_f32(&ex.pts3d, &ex.pts2d, &sample.intrinsics, &ransac).map_err(|e| {
            TrainError::Other(format!("{} ↔ {}: no pose: {e}", image.display(), cloud.display()))
        })?;
    let pnp_ms = t2.elapsed().as_secs_f64() * 1e3;
    // the network's cloud is in the prior's camera frame: PnP refines that frame into the camera
    let first: Rigid3<Camera, Camera> = Rigid3::from_isometry(solved.pose);
    let first_matches = (&ex.pts3d[..], &ex.pts2d[..]);
    let refined = crate::eval::refine(
        model,
        config,
        &sample,
        &device,
        &ransac,
        config.data.seed,
        first,
        first_matches,
    )?;
    let refinement = refined.pose;
    let (network_ms, pnp_ms) = (network_ms + refined.network_ms, pnp_ms + refined.pnp_ms);
    let pose: Rigid3<Lidar, Camera> = refinement * prior;
    let m = pose.to_matrix4();
    let result = RegistrationResult {
        rotation: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
        translation: [m[(0, 3)], m[(1, 3)], m[(2, 3)]],
        correspondences: ex.pts3d.len(),
        inliers: solved.inliers.len(),
        time_ms: [data_ms, network_ms, pnp_ms],
        errors: gt.as_ref().map(|g| pose_errors(&pose, g)),
    };
    std::fs::create_dir_all(out_dir).map_err(|e| TrainError::io(out_dir, e))?;
    let json = serde_json::to_vec_pretty(&result).expect("result serialises");
    crate::checkpoint::write_atomic(&out_dir.join("pose.json"), &json)?;
    let gt_refinement = gt.map(|g| g * prior.inverse());
    for (background, name) in [(Background::Image, OVERLAY), (Background::Black, OVERLAY_POINTS)] {
        let path = out_dir.join(name);
        overlay(
            &sample,
            &refinement,
            gt_refinement.as_ref(),
            &ex.pts3d,
            &ex.pts2d,
            background,
            &path,
        )?;
    }
    Ok(result)
}

/// The overlay on the camera image.
pub const OVERLAY: &str = "overlay.png";

/// The same drawing on black: it holds none of the image's pixels, so it can be shown where
/// the dataset's licence keeps its files out (the README's KITTI picture).
pub const OVERLAY_POINTS: &str = "overlay-points.png";

#[derive(Clone, Copy)]
enum Background {
    Image,
    Black,
}

/// `pose` and `gt` map the network's cloud (the prior's camera frame) into the camera.
fn overlay(
    sample: &cfi2p_data::Sample,
    pose: &Rigid3<Camera, Camera>,
    gt: Option<&Rigid3<Camera, Camera>>,
    pts3d: &[[f32; 3]],
    pts2d: &[[f32; 2]],
    background: Background,
    path: &Path,
) -> Result<()> {
    let (w, h) = (sample.img_width, sample.img_height);
    let scale = w as f32 / sample.grid_width as f32; // 1/4-scale grid → network image
    let mut img = image::RgbImage::new(2 * w as u32, h as u32);
    if let Background::Image = background {
        for y in 0..h {
            for x in 0..w {
                let px: [u8; 3] = std::array::from_fn(|c| {
                    (sample.img[(c * h + y) * w + x] * 255.0).clamp(0.0, 255.0) as u8
                });
                img.put_pixel(x as u32, y as u32, image::Rgb(px));
                img.put_pixel((x + w) as u32, y as u32, image::Rgb(px));
            }
        }
    }
    let mut dot = |x: f32, y: f32, off: usize, color: [u8; 3], r: i64| {
        for dy in -r..=r {
            for dx in -r..=r {
                let (u, v) = (x.round() as i64 + dx, y.round() as i64 + dy);
                if (0..w as i64).contains(&u) && (0..h as i64).contains(&v) {
                    img.put_pixel((u as usize + off) as u32, v as u32, image::Rgb(color));
                }
            }
        }
    };
    // left: the cloud projected with the estimated pose, coloured by depth (near red, far blue)
    let k = &sample.intrinsics;
    for p in &sample.pcd_points {
        let c = pose.transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
        if let Some(uv) = k.project_in_front(&c) {
            let t = (c.z / 40.0).clamp(0.0, 1.0);
            let color = [
                (255.0 * (1.0 - t)) as u8,
                (255.0 * (1.0 - (2.0 * t - 1.0).abs())) as u8,
                (255.0 * t) as u8,
            ];
            dot(uv.x as f32 * scale, uv.y as f32 * scale, 0, color, 0);
        }
    }
    // right: the correspondences' predicted pixels, judged against the GT projection if any
    for (p3, p2) in pts3d.iter().zip(pts2d) {
        let color = match gt {
            Some(g) => {
                let c = g.transform_point(&Point3::new(p3[0] as f64, p3[1] as f64, p3[2] as f64));
                let ok = k.project_in_front(&c).is_some_and(|uv| {
                    ((uv.x as f32 - p2[0]).powi(2) + (uv.y as f32 - p2[1]).powi(2)).sqrt()
                        < OVERLAY_INLIER_PX
                });
                if ok { [0, 220, 0] } else { [230, 0, 0] }
            }
            None => [255, 220, 0],
        };
        dot(p2[0] * scale, p2[1] * scale, w, color, 1);
    }
    let tmp = path.with_extension("tmp.png");
    img.save(&tmp).map_err(|e| TrainError::Other(format!("{}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| TrainError::io(path, e))
}

/// Parses `fx,fy,cx,cy` (pixels): four finite numbers, the focal lengths positive.
pub fn parse_intrinsics(text: &str) -> std::result::Result<[f64; 4], String> {
    const NAMES: [&str; 4] = ["fx", "fy", "cx", "cy"];
    if text.trim().is_empty() {
        return Err("empty; expected 4 numbers fx,fy,cx,cy".into());
    }
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != 4 {
        return Err(format!("expected 4 numbers fx,fy,cx,cy, got {}", parts.len()));
    }
    let mut values = [0.0; 4];
    for ((value, part), name) in values.iter_mut().zip(&parts).zip(NAMES) {
        *value = part.parse::<f64>().map_err(|_| format!("{name} = `{part}` is not a number"))?;
        // Rust parses `nan` and `inf`: a camera has neither
        if !value.is_finite() {
            return Err(format!("{name} = {part} is not finite"));
        }
    }
    for (value, name) in values.iter().zip(NAMES).take(2) {
        if !(*value > 0.0) {
            return Err(format!("{name} = {value} must be positive"));
        }
    }
    Ok(values)
}

/// Reads a cloud → camera pose: 12 numbers (a 3×4 `[R | t]`, row-major, KITTI style) or 16
/// (a 4×4 with the last row `0 0 0 1`), separated by spaces, commas or newlines. Every error
/// names `path`.
pub fn read_pose(path: &Path) -> Result<Rigid3<Lidar, Camera>> {
    let bad = |what: String| TrainError::Other(format!("{}: {what}", path.display()));
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    let words: Vec<&str> =
        text.split(|c: char| c.is_whitespace() || c == ',').filter(|s| !s.is_empty()).collect();
    let mut v = Vec::with_capacity(words.len());
    for (i, word) in words.iter().enumerate() {
        let value = word
            .parse::<f64>()
            .map_err(|_| bad(format!("number {} `{word}` is not a number", i + 1)))?;
        if !value.is_finite() {
            return Err(bad(format!("number {} is {word}, not finite", i + 1)));
        }
        v.push(value);
    }
    let pose = match v.len() {
        12 => Rigid3::from_rows_3x4(&std::array::from_fn(|i| v[i])),
        16 => Rigid3::from_matrix4(&nalgebra::Matrix4::from_row_slice(&v)),
        n => return Err(bad(format!("{n} numbers, expected 12 (3×4) or 16 (4×4)"))),
    };
    // the geometry error ends with the matrix over several lines; the file has the numbers
    pose.map_err(|e| {
        bad(e
            .to_string()
            .lines()
            .next()
            .unwrap_or_default()
            .trim_end_matches([':', ' '])
            .to_string())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_are_four_finite_numbers_with_positive_focal_lengths() {
        assert_eq!(parse_intrinsics("707.1, 707.1,601.9 ,183.1"), Ok([707.1, 707.1, 601.9, 183.1]));
        for (text, reason) in [
            ("1,2,3", "expected 4 numbers fx,fy,cx,cy, got 3"),
            ("1,2,3,4,5", "got 5"),
            ("1,2,3,4,", "cy"),
            ("", "empty"),
            ("nan,1,2,3", "fx = nan is not finite"),
            ("1,inf,2,3", "fy = inf is not finite"),
            ("1,1,2,-infinity", "cy = -infinity is not finite"),
            ("1,1,x,3", "cx = `x` is not a number"),
            ("0,1,2,3", "fx = 0 must be positive"),
            ("1,-2,2,3", "fy = -2 must be positive"),
        ] {
            let err = parse_intrinsics(text).unwrap_err();
            assert!(err.contains(reason), "{text:?}: {err}");
        }
    }

    #[test]
    fn a_pose_file_is_12_or_16_numbers_of_a_rigid_transform() {
        let dir = std::env::temp_dir().join(format!("cfi2p-read-pose-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, text: &str| {
            let path = dir.join(name);
            std::fs::write(&path, text).unwrap();
            path
        };
        let rows = "1 0 0 0.5\n0 1 0 -1\n0 0 1 2\n";
        let pose = read_pose(&write("ok12.txt", rows)).unwrap();
        assert_eq!(pose.to_matrix4()[(1, 3)], -1.0);
        let pose = read_pose(&write("ok16.txt", &format!("{rows}0 0 0 1"))).unwrap();
        assert_eq!(pose.to_matrix4()[(2, 3)], 2.0);
        let eleven = "1 0 0 0.5 0 1 0 -1 0 0 1";
        for (name, text, reason) in [
            ("eleven.txt", eleven, "11 numbers, expected 12 (3×4) or 16 (4×4)"),
            ("thirteen.txt", &format!("{rows} 7") as &str, "13 numbers"),
            ("nan.txt", "1 0 0 0.5 0 1 0 NaN 0 0 1 2", "number 8 is NaN, not finite"),
            ("word.txt", "1 0 0 0.5 0 1 0 x 0 0 1 2", "number 8 `x` is not a number"),
            ("scaled.txt", "2 0 0 0 0 1 0 0 0 0 1 0", "not orthonormal"),
            ("mirror.txt", "-1 0 0 0 0 1 0 0 0 0 1 0", "reflection"),
            ("bottom.txt", &format!("{rows}0 0 1 1") as &str, "bottom row"),
        ] {
            let path = write(name, text);
            let err = read_pose(&path).unwrap_err().to_string();
            assert!(err.contains(reason) && err.contains(name), "{name}: {err}");
            assert!(!err.contains('\n'), "{name}: one line: {err}");
        }
        let err = read_pose(&dir.join("missing.txt")).unwrap_err().to_string();
        assert!(err.contains("missing.txt"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
