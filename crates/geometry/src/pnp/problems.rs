//! Pose-problem sets in the format of `shared/fixtures/pnp` (`problems.json` manifest +
//! `problems.bin` point data), the result records written for them, and the per-group summary
//! used by `cfi2p-pnp` and the solver acceptance test.
//!
//! `problems.bin`, little-endian, per problem at `byte_offset`: world n×3 f32, pixels n×2 f32,
//! inlier n u8 (1 = true match), zero padding to a multiple of 4 bytes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{
    Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

use crate::camera::PinholeCamera;

/// Why a problem set or result file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ProblemSetError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Json { path: PathBuf, source: serde_json::Error },
    #[error("{path}: problem {id}: {problem}")]
    Invalid { path: PathBuf, id: u64, problem: String },
}

/// Bytes of one correspondence in `problems.bin`: world xyz and pixel uv as f32, the inlier
/// flag as u8.
const BYTES_PER_POINT: usize = 12 + 8 + 1;

#[derive(Debug, Deserialize)]
struct Manifest {
    cameras: BTreeMap<String, ManifestCamera>,
    problems: Vec<ManifestProblem>,
}

#[derive(Debug, Deserialize)]
struct ManifestCamera {
    #[serde(rename = "K")]
    k: [[f64; 3]; 3],
    width: u32,
    height: u32,
}

#[derive(Debug, Deserialize)]
struct ManifestProblem {
    id: u64,
    camera: String,
    n: usize,
    n_outliers: usize,
    outlier_ratio: f64,
    #[serde(rename = "R_gt")]
    r_gt: [f64; 9],
    t_gt: [f64; 3],
    byte_offset: usize,
}

/// A camera of the problem set.
#[derive(Debug, Clone, PartialEq)]
pub struct ProblemCamera {
    pub name: String,
    pub intrinsics: PinholeCamera,
    pub width: u32,
    pub height: u32,
}

/// One pose problem: `n` correspondences of which `n_outliers` are not true matches.
#[derive(Debug, Clone)]
pub struct PnpProblem {
    pub id: u64,
    pub camera: ProblemCamera,
    pub n_outliers: usize,
    pub outlier_ratio: f64,
    /// `X_cam = R_gt·X_world + t_gt`.
    pub pose_gt: Isometry3<f64>,
    pub world: Vec<Point3<f64>>,
    pub pixels: Vec<Point2<f64>>,
    pub is_true_match: Vec<bool>,
}

/// Reads `problems.json` and `problems.bin` from `dir`.
///
/// # Errors
/// A missing or unreadable file, malformed JSON, an unknown camera, a rotation that is not
/// orthonormal, or point data past the end of `problems.bin` (named with the problem id).
pub fn load_problem_set(dir: &Path) -> Result<Vec<PnpProblem>, ProblemSetError> {
    let manifest_path = dir.join("problems.json");
    let manifest: Manifest = read_json(&manifest_path)?;
    let bin_path = dir.join("problems.bin");
    let bytes = std::fs::read(&bin_path)
        .map_err(|source| ProblemSetError::Io { path: bin_path.clone(), source })?;
    let mut problems = Vec::with_capacity(manifest.problems.len());
    for p in manifest.problems {
        let invalid = |problem: String| ProblemSetError::Invalid {
            path: manifest_path.clone(),
            id: p.id,
            problem,
        };
        let camera = manifest
            .cameras
            .get(&p.camera)
            .ok_or_else(|| invalid(format!("unknown camera `{}`", p.camera)))?;
        let k = Matrix3::from_row_slice(&camera.k.concat());
        let intrinsics = PinholeCamera::from_matrix(&k).map_err(|e| invalid(e.to_string()))?;
        let rotation = Matrix3::from_row_slice(&p.r_gt);
        if (rotation.transpose() * rotation - Matrix3::identity()).norm() > 1e-6
            || rotation.determinant() < 0.0
        {
            return Err(invalid("R_gt is not a rotation".into()));
        }
        let pose_gt = Isometry3::from_parts(
            Translation3::from(Vector3::from(p.t_gt)),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation)),
        );
        // checked: an `n` near usize::MAX / 21 wraps to a small size in release builds, and
        // the points would then be read (and 2^60 of them reserved) past the data
        let end = p.n.checked_mul(BYTES_PER_POINT).and_then(|size| p.byte_offset.checked_add(size));
        let data = end.and_then(|end| bytes.get(p.byte_offset..end)).ok_or_else(|| {
            ProblemSetError::Invalid {
                path: bin_path.clone(),
                id: p.id,
                problem: format!(
                    "n = {} points at byte {} need {} bytes, file has {}",
                    p.n,
                    p.byte_offset,
                    end.map_or_else(|| "more than 2^64".to_string(), |e| e.to_string()),
                    bytes.len()
                ),
            }
        })?;
        let f32_at = |i: usize| {
            f32::from_le_bytes([data[4 * i], data[4 * i + 1], data[4 * i + 2], data[4 * i + 3]])
                as f64
        };
        let world = (0..p.n)
            .map(|i| Point3::new(f32_at(3 * i), f32_at(3 * i + 1), f32_at(3 * i + 2)))
            .collect();
        let pixels = (0..p.n)
            .map(|i| Point2::new(f32_at(3 * p.n + 2 * i), f32_at(3 * p.n + 2 * i + 1)))
            .collect();
        let is_true_match: Vec<bool> = data[20 * p.n..21 * p.n].iter().map(|&b| b != 0).collect();
        if is_true_match.iter().filter(|&&b| !b).count() != p.n_outliers {
            return Err(invalid(format!(
                "inlier mask disagrees with n_outliers = {}",
                p.n_outliers
            )));
        }
        problems.push(PnpProblem {
            id: p.id,
            camera: ProblemCamera {
                name: p.camera.clone(),
                intrinsics,
                width: camera.width,
                height: camera.height,
            },
            n_outliers: p.n_outliers,
            outlier_ratio: p.outlier_ratio,
            pose_gt,
            world,
            pixels,
            is_true_match,
        });
    }
    Ok(problems)
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ProblemSetError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| ProblemSetError::Io { path: path.to_path_buf(), source })?;
    serde_json::from_str(&text)
        .map_err(|source| ProblemSetError::Json { path: path.to_path_buf(), source })
}

/// One solve, in the shape of `results_opencv-4.12.0.json`'s records (failed solves carry only
/// `id`, `method`, `ok` and `time_ms`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResultRecord {
    pub id: u64,
    pub method: String,
    pub ok: bool,
    pub time_ms: f64,
    /// Geodesic rotation error, degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rre_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rte_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_inliers: Option<usize>,
}

/// A results file: `{"records": [...]}` (other keys are ignored when reading).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ResultFile {
    pub records: Vec<ResultRecord>,
}

/// Reads a results file such as `results_opencv-4.12.0.json`.
///
/// # Errors
/// A missing file or malformed JSON.
pub fn load_results(path: &Path) -> Result<ResultFile, ProblemSetError> {
    read_json(path)
}

/// The fixtures' success rule: a pose, geodesic rotation error < 5° and translation error < 2 m.
pub const SUCCESS_MAX_ROTATION_DEG: f64 = 5.0;
pub const SUCCESS_MAX_TRANSLATION_M: f64 = 2.0;

impl ResultRecord {
    pub fn is_success(&self) -> bool {
        self.ok
            && self.rre_deg.is_some_and(|r| r < SUCCESS_MAX_ROTATION_DEG)
            && self.rte_m.is_some_and(|t| t < SUCCESS_MAX_TRANSLATION_M)
    }
}

/// Errors of an estimate against the truth: (geodesic rotation error °, translation error m).
pub fn pose_errors(estimate: &Isometry3<f64>, truth: &Isometry3<f64>) -> (f64, f64) {
    (
        estimate.rotation.angle_to(&truth.rotation).to_degrees(),
        (estimate.translation.vector - truth.translation.vector).norm(),
    )
}

/// Statistics of one (camera, outlier ratio) group.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GroupSummary {
    pub camera: String,
    pub outlier_ratio: f64,
    pub n_problems: usize,
    pub n_success: usize,
    /// Medians over the successful solves; `None` without any.
    pub median_rre_deg: Option<f64>,
    pub median_rte_m: Option<f64>,
    pub mean_time_ms: f64,
}

impl GroupSummary {
    pub fn success_rate(&self) -> f64 {
        self.n_success as f64 / self.n_problems.max(1) as f64
    }
}

/// Groups `records` of one method by (camera, outlier ratio) of their problems. Records whose
/// id is not among `problems`, and problems without a record, are errors (a silently smaller
/// group would fake a success rate).
///
/// # Errors
/// A record without a problem or a problem without a record.
pub fn summarise(
    problems: &[PnpProblem],
    records: &[&ResultRecord],
) -> Result<Vec<GroupSummary>, String> {
    let by_id: BTreeMap<u64, &PnpProblem> = problems.iter().map(|p| (p.id, p)).collect();
    let mut seen = BTreeMap::new();
    let mut groups: BTreeMap<(String, u64), Vec<&ResultRecord>> = BTreeMap::new();
    for record in records {
        let problem =
            by_id.get(&record.id).ok_or(format!("record for unknown problem {}", record.id))?;
        if seen.insert(record.id, ()).is_some() {
            return Err(format!("two records for problem {}", record.id));
        }
        // Ratios are multiples of 0.1: key them exactly.
        let key = (problem.camera.name.clone(), (problem.outlier_ratio * 1000.0).round() as u64);
        groups.entry(key).or_default().push(record);
    }
    if let Some(missing) = problems.iter().find(|p| !seen.contains_key(&p.id)) {
        return Err(format!("no record for problem {}", missing.id));
    }
    Ok(groups
        .into_iter()
        .map(|((camera, ratio), records)| {
            let success: Vec<_> = records.iter().filter(|r| r.is_success()).collect();
            let rre: Vec<f64> = success.iter().filter_map(|r| r.rre_deg).collect();
            let rte: Vec<f64> = success.iter().filter_map(|r| r.rte_m).collect();
            GroupSummary {
                camera,
                outlier_ratio: ratio as f64 / 1000.0,
                n_problems: records.len(),
                n_success: success.len(),
                median_rre_deg: median(&rre),
                median_rte_m: median(&rte),
                mean_time_ms: records.iter().map(|r| r.time_ms).sum::<f64>() / records.len() as f64,
            }
        })
        .collect())
}

/// Median (mean of the middle two for an even count); `None` for an empty slice.
pub fn median(values: &[f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let mid = sorted.len() / 2;
    Some(if sorted.len().is_multiple_of(2) {
        0.5 * (sorted[mid - 1] + sorted[mid])
    } else {
        sorted[mid]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_even_and_empty() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
    }

    #[test]
    fn success_rule_is_strict_and_needs_a_pose() {
        let record = |ok, rre, rte| ResultRecord {
            id: 0,
            method: "m".into(),
            ok,
            time_ms: 1.0,
            rre_deg: rre,
            rte_m: rte,
            n_inliers: None,
        };
        assert!(record(true, Some(4.99), Some(1.99)).is_success());
        assert!(!record(true, Some(5.0), Some(1.0)).is_success());
        assert!(!record(true, Some(1.0), Some(2.0)).is_success());
        assert!(!record(false, Some(1.0), Some(1.0)).is_success());
        assert!(!record(true, None, None).is_success());
    }

    #[test]
    fn failed_records_serialise_like_opencv_ones() {
        let record = ResultRecord {
            id: 96,
            method: "default".into(),
            ok: false,
            time_ms: 2.5,
            rre_deg: None,
            rte_m: None,
            n_inliers: None,
        };
        let json = serde_json::to_string(&record).unwrap();
        assert_eq!(json, r#"{"id":96,"method":"default","ok":false,"time_ms":2.5}"#);
    }

    /// `n · 21` wrapped for `n = ⌈2^64 / 21⌉` (to 5 bytes), which the data then covered, and
    /// the 2^60 points were reserved and read past the data: now an error naming the problem.
    #[test]
    fn a_point_count_that_overflows_is_an_error() {
        let dir = std::env::temp_dir().join(format!("cfi2p-pnp-overflow-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let n = usize::MAX / BYTES_PER_POINT + 1;
        assert!(n.wrapping_mul(BYTES_PER_POINT) < 64, "the count wraps to a few bytes");
        let manifest = format!(
            r#"{{"cameras": {{"c": {{"K": [[90, 0, 64], [0, 90, 20], [0, 0, 1]], "width": 128,
            "height": 40}}}}, "problems": [{{"id": 3, "camera": "c", "n": {n}, "n_outliers": 0,
            "outlier_ratio": 0, "R_gt": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t_gt": [0, 0, 0],
            "byte_offset": 0}}]}}"#
        );
        std::fs::write(dir.join("problems.json"), manifest).unwrap();
        std::fs::write(dir.join("problems.bin"), [0u8; 64]).unwrap();
        let message = load_problem_set(&dir).unwrap_err().to_string();
        assert!(
            message.contains("problems.bin")
                && message.contains("problem 3")
                && message.contains("2^64"),
            "{message}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn missing_files_name_the_path() {
        let err = load_problem_set(Path::new("/nonexistent/pnp")).unwrap_err();
        assert!(err.to_string().contains("/nonexistent/pnp/problems.json"), "{err}");
    }
}
