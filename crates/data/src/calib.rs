//! KITTI Odometry `calib.txt` (spec §1.2, `KittiCalibHelper`).
//!
//! Each line is `KEY: v0 … v11`, a 3×4 row-major matrix. `P0`…`P3` are the rectified camera
//! projections, `Tr` maps Velodyne to rectified camera 0. The reference parses the numbers as
//! float64 and stores them as float32; the values here are those float32 numbers.

use std::path::{Path, PathBuf};

use cfi2p_geometry::frames::{Camera, Lidar};
use cfi2p_geometry::{PinholeCamera, Rigid3};
use nalgebra::{Matrix3, Matrix4, Vector3};

use crate::DataError;
use crate::process::rigid_from_matrix_as_is;

/// One of the four rectified KITTI cameras (`P0`…`P3`); the colour cameras are `P2`
/// (`image_2`, left) and `P3` (`image_3`, right).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum KittiCamera {
    P0,
    P1,
    P2,
    P3,
}

impl KittiCamera {
    /// All four, in file order.
    pub const ALL: [KittiCamera; 4] = [Self::P0, Self::P1, Self::P2, Self::P3];

    /// The calibration key (`"P2"`).
    pub fn key(self) -> &'static str {
        ["P0", "P1", "P2", "P3"][self.index()]
    }

    /// The image folder of the sequence (`"image_2"`).
    pub fn image_folder(self) -> &'static str {
        ["image_0", "image_1", "image_2", "image_3"][self.index()]
    }

    fn index(self) -> usize {
        self as usize
    }
}

impl std::str::FromStr for KittiCamera {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self, DataError> {
        Self::ALL
            .into_iter()
            .find(|c| c.key() == s)
            .ok_or_else(|| DataError::Config(format!("unknown KITTI camera {s:?} (P0…P3)")))
    }
}

/// The contents of one sequence's `calib.txt`.
#[derive(Debug, Clone, PartialEq)]
pub struct KittiCalib {
    /// Where it was read from (for error messages).
    pub path: PathBuf,
    /// `P0`…`P3`: 3×4 row-major, as float32 like the reference.
    projections: [[f32; 12]; 4],
    /// `Tr`: Velodyne → rectified camera 0, 3×4 row-major, float32.
    velodyne_to_cam0: [f32; 12],
}

impl KittiCalib {
    /// Reads and parses a `calib.txt`.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        Self::parse(&text, path)
    }

    /// Parses calibration text; `path` only names the source in errors. Keys other than
    /// `P0`…`P3` and `Tr` are ignored; each of those five must be present exactly once.
    pub fn parse(text: &str, path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let mut found: [Option<[f32; 12]>; 5] = [None; 5];
        for (line_index, line) in text.lines().enumerate() {
            let line_number = line_index + 1;
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let calib_error = |reason: String| DataError::Calib {
                path: path.to_path_buf(),
                line: line_number,
                reason,
            };
            let (key, values) = line
                .split_once(':')
                .ok_or_else(|| calib_error(format!("no `KEY:` in {line:?}")))?;
            let key = key.trim();
            let slot = match key {
                "P0" => 0,
                "P1" => 1,
                "P2" => 2,
                "P3" => 3,
                "Tr" => 4,
                _ => continue,
            };
            let numbers = values
                .split_whitespace()
                // float64 parse then cast, as `np.fromstring(..).astype(np.float32)`.
                .map(|v| v.parse::<f64>().map(|x| x as f32))
                .collect::<Result<Vec<f32>, _>>()
                .map_err(|e| calib_error(format!("`{key}`: {e}")))?;
            let matrix: [f32; 12] = numbers.as_slice().try_into().map_err(|_| {
                calib_error(format!("`{key}` has {} numbers, 12 expected", numbers.len()))
            })?;
            if matrix.iter().any(|v| !v.is_finite()) {
                return Err(calib_error(format!("`{key}` has a non-finite number")));
            }
            if found[slot].replace(matrix).is_some() {
                return Err(calib_error(format!("`{key}` appears twice")));
            }
        }
        let mut take = |slot: usize, key: &str| {
            found[slot].take().ok_or_else(|| DataError::MissingCalibKey {
                path: path.to_path_buf(),
                key: key.to_string(),
            })
        };
        let projections = [take(0, "P0")?, take(1, "P1")?, take(2, "P2")?, take(3, "P3")?];
        let velodyne_to_cam0 = take(4, "Tr")?;
        Ok(Self { path: path.to_path_buf(), projections, velodyne_to_cam0 })
    }

    /// The 3×4 projection `P_key` (float32, row-major).
    pub fn projection(&self, camera: KittiCamera) -> [f32; 12] {
        self.projections[camera.index()]
    }

    /// `K = P_key[:, :3]` in float32, the reference's `<key>_K` (spec §1.4 step 3).
    pub fn intrinsics_f32(&self, camera: KittiCamera) -> Matrix3<f32> {
        let p = &self.projections[camera.index()];
        Matrix3::new(p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10])
    }

    /// The same `K` as a pinhole camera (the float32 values widened).
    ///
    /// Errors when `K` has skew or a bad bottom row, which the reference would silently use.
    pub fn intrinsics(&self, camera: KittiCamera) -> Result<PinholeCamera, DataError> {
        PinholeCamera::from_matrix(&self.intrinsics_f32(camera).cast::<f64>()).map_err(|e| {
            DataError::Calib {
                path: self.path.clone(),
                line: 0,
                reason: format!("{}: {e}", camera.key()),
            }
        })
    }

    /// The translation from rectified camera 0 to camera `key`, such that `K·[I | t] = P`:
    /// `tz = P[2,3]`, `tx = (P[0,3] − cx·tz)/fx`, `ty = (P[1,3] − cy·tz)/fy`.
    ///
    /// Computed in float32 like the reference (numpy float32 scalars), then widened.
    pub fn camera_offset(&self, camera: KittiCamera) -> Vector3<f64> {
        let p = &self.projections[camera.index()];
        let (fx, fy, cx, cy) = (p[0], p[5], p[2], p[6]);
        let tz = p[11];
        let tx = (p[3] - cx * tz) / fx;
        let ty = (p[7] - cy * tz) / fy;
        Vector3::new(tx as f64, ty as f64, tz as f64)
    }

    /// The reference's 4×4 `P_key = [I | t]` (cam0 → camera `key`), float64.
    pub fn camera_offset_matrix(&self, camera: KittiCamera) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.camera_offset(camera));
        m
    }

    /// `Tr` as a 4×4 float64 matrix with bottom row `[0 0 0 1]` (Velodyne → rectified cam0).
    pub fn velodyne_to_cam0_matrix(&self) -> Matrix4<f64> {
        rows_3x4_to_matrix4(&self.velodyne_to_cam0)
    }

    /// `P_Tr = P_key(4×4) · Tr(4×4)` in float64: Velodyne → camera `key` (x right, y down,
    /// z forward). The product only adds `t` to `Tr`'s translation, so it is exact.
    pub fn velodyne_to_camera_matrix(&self, camera: KittiCamera) -> Matrix4<f64> {
        self.camera_offset_matrix(camera) * self.velodyne_to_cam0_matrix()
    }
}

impl KittiCalib {
    /// `P_Tr` as a typed transform, Velodyne → camera `key` (numbers kept as read; see
    /// [`crate::process::rigid_from_matrix_as_is`]). Errors when `Tr` is not rigid.
    pub fn velodyne_to_camera(
        &self,
        camera: KittiCamera,
    ) -> Result<Rigid3<Lidar, Camera>, DataError> {
        rigid_from_matrix_as_is(&self.velodyne_to_camera_matrix(camera)).map_err(|e| {
            DataError::Calib {
                path: self.path.clone(),
                line: 0,
                reason: format!("`Tr`·`{}`: {e}", camera.key()),
            }
        })
    }
}

/// A 3×4 row-major float32 matrix as a 4×4 float64 one with bottom row `[0 0 0 1]`.
pub(crate) fn rows_3x4_to_matrix4(rows: &[f32; 12]) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    for r in 0..3 {
        for c in 0..4 {
            m[(r, c)] = rows[4 * r + c] as f64;
        }
    }
    m
}

/// The calibrations of a dataset's sequences, each file read once (both KITTI layouts).
#[derive(Debug, Clone, Default)]
pub struct CalibCache {
    calibs: std::collections::BTreeMap<u32, KittiCalib>,
}

impl CalibCache {
    /// The calibration of `sequence`, read from `path` the first time and cached.
    pub fn get(&mut self, sequence: u32, path: impl AsRef<Path>) -> Result<&KittiCalib, DataError> {
        match self.calibs.entry(sequence) {
            std::collections::btree_map::Entry::Occupied(entry) => Ok(entry.into_mut()),
            std::collections::btree_map::Entry::Vacant(entry) => {
                Ok(entry.insert(KittiCalib::from_file(path.as_ref())?))
            }
        }
    }

    /// The cached calibration, or a fresh read of `path` when [`Self::get`] has not cached it
    /// (loaders share `&self` across threads).
    pub fn get_shared(
        &self,
        sequence: u32,
        path: impl AsRef<Path>,
    ) -> Result<std::borrow::Cow<'_, KittiCalib>, DataError> {
        match self.calibs.get(&sequence) {
            Some(calib) => Ok(std::borrow::Cow::Borrowed(calib)),
            None => KittiCalib::from_file(path.as_ref()).map(std::borrow::Cow::Owned),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The real seq 04–12 calibration (2011_09_30), as in the KITTI `calib.txt` files.
    const CALIB_09: &str = "\
P0: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 0.000000000000e+00 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 -3.798145000000e+02 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 4.688783000000e+01 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 1.178601000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 6.203223000000e-03
P3: 7.070912000000e+02 0.000000000000e+00 6.018873000000e+02 -3.334597000000e+02 0.000000000000e+00 7.070912000000e+02 1.831104000000e+02 1.930130000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.318498000000e-03
Tr: -1.511485000000e-03 -9.999881000000e-01 -4.474645000000e-03 -6.864125000000e-03 -3.961123000000e-03 6.258716000000e-03 -9.999983000000e-01 -6.776315000000e-02 9.999886000000e-01 -1.486285000000e-03 -3.869029000000e-03 -7.385082000000e-01
";

    /// The spec prints the camera offsets to five decimals (§1.2).
    const SPEC_PRINT_TOL: f64 = 1e-5;

    #[test]
    fn parses_the_seq09_calibration_as_the_spec_describes() {
        let calib = KittiCalib::parse(CALIB_09, "calib.txt").unwrap();
        let k = calib.intrinsics(KittiCamera::P2).unwrap();
        assert_eq!(
            (k.fx, k.cx, k.cy),
            (707.0912f32 as f64, 601.8873f32 as f64, 183.1104f32 as f64)
        );
        let t2 = calib.camera_offset(KittiCamera::P2);
        let t3 = calib.camera_offset(KittiCamera::P3);
        for (a, b) in t2.iter().zip([0.06103, -0.00144, 0.00620]) {
            assert!((a - b).abs() < SPEC_PRINT_TOL, "{t2}");
        }
        for (a, b) in t3.iter().zip([-0.47442, 0.00187, 0.00332]) {
            assert!((a - b).abs() < SPEC_PRINT_TOL, "{t3}");
        }
        // K·[I | t] reproduces P (float32 rounding of the division).
        let p = calib.projection(KittiCamera::P2);
        let kt = calib.intrinsics_f32(KittiCamera::P2).cast::<f64>() * t2;
        for r in 0..3 {
            assert!((kt[r] - p[4 * r + 3] as f64).abs() < 1e-4, "row {r}: {kt}");
        }
        let p_tr = calib.velodyne_to_camera_matrix(KittiCamera::P2);
        let tr = calib.velodyne_to_cam0_matrix();
        assert_eq!(p_tr.fixed_view::<3, 3>(0, 0), tr.fixed_view::<3, 3>(0, 0));
        assert_eq!(p_tr[(0, 3)], tr[(0, 3)] + t2.x);
        assert_eq!(p_tr.row(3), Matrix4::<f64>::identity().row(3));
    }

    #[test]
    fn missing_key_names_file_and_key() {
        let without_tr: String =
            CALIB_09.lines().filter(|l| !l.starts_with("Tr")).collect::<Vec<_>>().join("\n");
        let error = KittiCalib::parse(&without_tr, "seq/09/calib.txt").unwrap_err();
        let message = error.to_string();
        assert!(matches!(error, DataError::MissingCalibKey { ref key, .. } if key == "Tr"));
        assert!(message.contains("seq/09/calib.txt") && message.contains("`Tr`"), "{message}");

        let without_p3: String =
            CALIB_09.lines().filter(|l| !l.starts_with("P3")).collect::<Vec<_>>().join("\n");
        let message = KittiCalib::parse(&without_p3, "c.txt").unwrap_err().to_string();
        assert!(message.contains("`P3`"), "{message}");
    }

    #[test]
    fn malformed_lines_are_errors_with_line_numbers() {
        let short = CALIB_09.replace("P1: 7.070912000000e+02 ", "P1: ");
        let message = KittiCalib::parse(&short, "c.txt").unwrap_err().to_string();
        assert!(message.contains("line 2") && message.contains("11 numbers"), "{message}");
        let garbage = CALIB_09.replace("6.203223000000e-03", "six");
        let message = KittiCalib::parse(&garbage, "c.txt").unwrap_err().to_string();
        assert!(message.contains("line 3") && message.contains("`P2`"), "{message}");
        let twice = format!("{CALIB_09}P2: {}\n", ["1"; 12].join(" "));
        assert!(KittiCalib::parse(&twice, "c.txt").unwrap_err().to_string().contains("twice"));
        assert!("P7".parse::<KittiCamera>().is_err());
        assert_eq!("P3".parse::<KittiCamera>().unwrap().image_folder(), "image_3");
    }
}
