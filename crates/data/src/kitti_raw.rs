//! KITTI Odometry in its official layout, with the reference preprocessing of spec §1.1 done
//! on the fly (nothing converted offline):
//!
//! ```text
//! <root>/sequences/<SS>/image_2/<NNNNNN>.png   (image_3 likewise)
//! <root>/sequences/<SS>/velodyne/<NNNNNN>.bin  float32 records x, y, z, reflectance
//! <root>/sequences/<SS>/calib.txt
//! <root>/poses/<SS>.txt                        optional: 3×4 pose of camera 0 per line
//! ```
//!
//! Each scan is voxel-down-sampled at 0.1 m (voxel centroid, intensity of the nearest raw
//! point), as Open3D's `voxel_down_sample` and the reference's cKDTree do. Normals (unused by
//! the model) are optional: [`KittiRawLayout::preprocessed_cloud`].

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::path::{Path, PathBuf};

use cfi2p_geometry::Rigid3;
use cfi2p_geometry::frames::{Camera, World};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::calib::{CalibCache, KittiCalib};
use crate::kitti::{KittiSampleRef, NpyCloud, count_files};
use crate::process::CameraFrame;
use crate::{DataError, DatasetKind, RgbImage, SampleId};

/// Voxel size of the reference preprocessing (m).
pub const REFERENCE_VOXEL_SIZE: f64 = 0.1;

/// Bits of one axis in a packed voxel key (2²¹ voxels: 200 km at 0.1 m).
const KEY_MASK: u64 = (1 << 21) - 1;

/// A multiplicative hash for packed voxel keys (the default SipHash is several times slower and
/// these keys come from the scan, not from an adversary).
#[derive(Debug, Default)]
struct VoxelKeyHasher(u64);

impl Hasher for VoxelKeyHasher {
    fn finish(&self) -> u64 {
        self.0 ^ (self.0 >> 29)
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_u64(&mut self, value: u64) {
        self.0 = (self.0 ^ value).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

/// Bytes of one Velodyne record (4 × float32).
const VELODYNE_RECORD: usize = 16;

/// A Velodyne scan: `[M, 3]` points in the Velodyne frame (x forward, y left, z up) and `[M]`
/// reflectances.
#[derive(Debug, Clone, PartialEq)]
pub struct VelodyneScan {
    pub points: Vec<[f32; 3]>,
    pub reflectance: Vec<f32>,
}

/// Reads a `.bin` scan; an odd size (truncated file) or a non-finite point is an error.
pub fn read_velodyne_bin(path: &Path) -> Result<VelodyneScan, DataError> {
    if !path.is_file() {
        return Err(DataError::MissingFile {
            path: path.to_path_buf(),
            what: "velodyne scan".into(),
        });
    }
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    if bytes.len() % VELODYNE_RECORD != 0 {
        return Err(DataError::OddSizedScan {
            path: path.to_path_buf(),
            what: "velodyne scan",
            len: bytes.len() as u64,
            record: VELODYNE_RECORD,
        });
    }
    let mut points = Vec::with_capacity(bytes.len() / VELODYNE_RECORD);
    let mut reflectance = Vec::with_capacity(bytes.len() / VELODYNE_RECORD);
    for record in bytes.chunks_exact(VELODYNE_RECORD) {
        let value = |k: usize| f32::from_le_bytes(record[4 * k..4 * k + 4].try_into().unwrap());
        points.push([value(0), value(1), value(2)]);
        reflectance.push(value(3));
    }
    crate::process::check_cloud(path, &points)?;
    Ok(VelodyneScan { points, reflectance })
}

/// Voxel down-sampling as Open3D's `voxel_down_sample`: voxel indices
/// `floor((p − (min − s/2)) / s)`, each occupied voxel replaced by the float64 centroid of its
/// points; the intensity of a centroid is the reflectance of its nearest raw point (exact 1-NN,
/// as the reference's cKDTree; ties between equidistant points go either way).
///
/// Voxels are returned in increasing index order (Open3D's order is a hash map's, and the
/// resampling that follows is random anyway).
///
/// # Shapes
/// - `scan`: `[M]` points → `[V]` centroids and intensities, `V ≤ M`.
pub fn voxel_down_sample(scan: &VelodyneScan, voxel_size: f64) -> VelodyneScan {
    if scan.points.is_empty() {
        return scan.clone();
    }
    let mut min = [f64::INFINITY; 3];
    for p in &scan.points {
        for c in 0..3 {
            min[c] = min[c].min(p[c] as f64);
        }
    }
    let origin = min.map(|m| m - voxel_size * 0.5);
    // `v as u64` is `floor(v) as u64` for every v (the cast truncates, and saturates anything
    // below 0 to 0), without `floor`'s libm call on baseline x86-64
    let cell = |p: &[f32; 3]| -> [u64; 3] {
        std::array::from_fn(|c| (((p[c] as f64 - origin[c]) / voxel_size) as u64).min(KEY_MASK))
    };
    // Group by sorting packed voxel keys (21 bits an axis: 2 km at 1 mm voxels) — several times
    // faster than hashing for one scan.
    let mut keyed: Vec<(u64, u32)> = scan
        .points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let [x, y, z] = cell(p);
            ((x << 42) | (y << 21) | z, i as u32)
        })
        .collect();
    keyed.sort_unstable();

    let groups: Vec<&[(u64, u32)]> = keyed.chunk_by(|a, b| a.0 == b.0).collect();
    let index: HashMap<u64, usize, BuildHasherDefault<VoxelKeyHasher>> =
        groups.iter().enumerate().map(|(g, group)| (group[0].0, g)).collect();
    let unpack = |key: u64| [key >> 42, (key >> 21) & KEY_MASK, key & KEY_MASK];

    let mut points = Vec::with_capacity(groups.len());
    let mut reflectance = Vec::with_capacity(groups.len());
    for group in &groups {
        let mut sum = [0f64; 3];
        for &(_, i) in *group {
            for c in 0..3 {
                sum[c] += scan.points[i as usize][c] as f64;
            }
        }
        let centroid = sum.map(|s| (s / group.len() as f64) as f32);
        let squared = |p: &[f32; 3]| (0..3).map(|c| (p[c] - centroid[c]).powi(2)).sum::<f32>();
        let nearest_in = |group: &[(u64, u32)], best: (usize, f32)| {
            group
                .iter()
                .map(|&(_, i)| (i as usize, squared(&scan.points[i as usize])))
                .fold(best, |a, b| if b.1 < a.1 { b } else { a })
        };
        // The nearest raw point: first among the voxel's own points, then among the
        // neighbouring voxels whose box is closer than that (exact 1-NN, no tree needed).
        let mut best = nearest_in(group, (usize::MAX, f32::INFINITY));
        let key = unpack(group[0].0);
        // The centroid lies in its voxel's box, so its nearest own point is within the box
        // diagonal √3·s: two voxels each way suffice (and bound the search whatever the input).
        let reach = (((best.1 as f64).sqrt() / voxel_size).ceil() as i64).min(2);
        for dx in -reach..=reach {
            for dy in -reach..=reach {
                for dz in -reach..=reach {
                    let offset = [dx, dy, dz];
                    if offset == [0, 0, 0] {
                        continue;
                    }
                    let cell: [i64; 3] = std::array::from_fn(|c| key[c] as i64 + offset[c]);
                    if cell.iter().any(|&v| v < 0) {
                        continue;
                    }
                    // Squared distance from the centroid to the neighbour's box.
                    let gap: f64 = (0..3)
                        .map(|c| {
                            let low = origin[c] + cell[c] as f64 * voxel_size;
                            let v = centroid[c] as f64;
                            let d = (low - v).max(v - (low + voxel_size)).max(0.0);
                            d * d
                        })
                        .sum();
                    if gap >= best.1 as f64 {
                        continue;
                    }
                    let packed =
                        ((cell[0] as u64) << 42) | ((cell[1] as u64) << 21) | cell[2] as u64;
                    if let Some(&g) = index.get(&packed) {
                        best = nearest_in(groups[g], best);
                    }
                }
            }
        }
        // no finite distance at all (a NaN or infinite coordinate, which the readers reject
        // but a caller's cloud may hold): the voxel's first point, rather than no point
        let nearest = if best.0 == usize::MAX { group[0].1 as usize } else { best.0 };
        points.push(centroid);
        reflectance.push(scan.reflectance[nearest]);
    }
    VelodyneScan { points, reflectance }
}

/// Radius and neighbour cap of the reference's normal estimation (Open3D hybrid search).
pub const NORMAL_RADIUS_M: f64 = 0.6;
pub const NORMAL_MAX_NEIGHBOURS: usize = 30;

/// Surface normals as Open3D's `estimate_normals(KDTreeSearchParamHybrid(radius, max_nn))`
/// followed by `orient_normals_to_align_with_direction([0, 0, 1])` (spec §1.1 step 3): the
/// eigenvector of the smallest eigenvalue of the covariance of the up to `max_nn` nearest points
/// within `radius`, flipped so that `n_z ≥ 0`; `(0, 0, 1)` where fewer than 3 points are found.
/// The reference stores these but the model never reads them.
///
/// # Shapes
/// - `points`: `[M, 3]` → `[M, 3]` unit normals, same frame.
pub fn estimate_normals(points: &[[f32; 3]], radius: f64, max_nn: usize) -> Vec<[f32; 3]> {
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    if points.is_empty() {
        return Vec::new();
    }
    let tree: ImmutableKdTree<f32, 3> =
        ImmutableKdTree::new_from_slice(points).expect("cloud tree");
    let max_nn = std::num::NonZeroUsize::new(max_nn.max(1)).expect("positive");
    points
        .par_iter()
        .map(|p| {
            let neighbours = tree
                .query(p)
                .nearest_n::<SquaredEuclidean<f32>>(max_nn)
                .within((radius * radius) as f32)
                .execute();
            if neighbours.len() < 3 {
                return [0.0, 0.0, 1.0];
            }
            let count = neighbours.len() as f64;
            let mut mean = Vector3::zeros();
            for n in &neighbours {
                mean += Vector3::from(points[n.item as usize].map(f64::from));
            }
            mean /= count;
            let mut covariance = Matrix3::zeros();
            for n in &neighbours {
                let d = Vector3::from(points[n.item as usize].map(f64::from)) - mean;
                covariance += d * d.transpose();
            }
            let eigen = SymmetricEigen::new(covariance / count);
            let smallest = eigen.eigenvalues.imin();
            let mut normal = eigen.eigenvectors.column(smallest).normalize();
            if normal.z < 0.0 {
                normal = -normal;
            }
            if !normal.iter().all(|v| v.is_finite()) {
                return [0.0, 0.0, 1.0];
            }
            [normal.x as f32, normal.y as f32, normal.z as f32]
        })
        .collect()
}

/// Reads `poses/SS.txt`: line `i` is the pose of camera 0 at frame `i` in the frame of camera 0
/// at frame 0 (here [`World`]).
pub fn read_poses(path: &Path) -> Result<Vec<Rigid3<Camera, World>>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let mut poses = Vec::new();
    for (index, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let error =
            |reason: String| DataError::Poses { path: path.to_path_buf(), line: index + 1, reason };
        let numbers = line
            .split_whitespace()
            .map(str::parse::<f64>)
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| error(e.to_string()))?;
        let rows: [f64; 12] = numbers
            .as_slice()
            .try_into()
            .map_err(|_| error(format!("{} numbers, 12 expected", numbers.len())))?;
        poses.push(Rigid3::from_rows_3x4(&rows).map_err(|e| error(e.to_string()))?);
    }
    Ok(poses)
}

/// The official KITTI Odometry layout under `root` (the folder holding `sequences/` and
/// optionally `poses/`).
#[derive(Debug, Clone)]
pub struct KittiRawLayout {
    pub root: PathBuf,
    /// Voxel size of the down-sampling (`None`: use the raw scan).
    pub voxel_size: Option<f64>,
    calibs: CalibCache,
}

impl KittiRawLayout {
    /// A layout with the reference's 0.1 m voxels.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self {
            root: root.into(),
            voxel_size: Some(REFERENCE_VOXEL_SIZE),
            calibs: CalibCache::default(),
        }
    }

    pub fn sequence_dir(&self, sequence: u32) -> PathBuf {
        self.root.join("sequences").join(format!("{sequence:02}"))
    }

    pub fn calib_path(&self, sequence: u32) -> PathBuf {
        self.sequence_dir(sequence).join("calib.txt")
    }

    pub fn image_path(&self, sample: KittiSampleRef) -> PathBuf {
        self.sequence_dir(sample.sequence)
            .join(sample.camera.image_folder())
            .join(format!("{:06}.png", sample.frame))
    }

    pub fn scan_path(&self, sequence: u32, frame: usize) -> PathBuf {
        self.sequence_dir(sequence).join("velodyne").join(format!("{frame:06}.bin"))
    }

    pub fn poses_path(&self, sequence: u32) -> PathBuf {
        self.root.join("poses").join(format!("{sequence:02}.txt"))
    }

    /// Frames of a sequence: the number of PNG files in `image_2`.
    pub fn num_frames(&self, sequence: u32) -> Result<usize, DataError> {
        count_files(&self.sequence_dir(sequence).join("image_2"), "png")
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

    /// The ground-truth poses of a sequence, `None` when `poses/SS.txt` is absent.
    pub fn poses(&self, sequence: u32) -> Result<Option<Vec<Rigid3<Camera, World>>>, DataError> {
        let path = self.poses_path(sequence);
        if !path.is_file() {
            return Ok(None);
        }
        read_poses(&path).map(Some)
    }

    /// The reference's preprocessed cloud of a frame (spec §1.1): voxel centroids, nearest-point
    /// intensity and, if asked, oriented normals; what the npy layout stores.
    pub fn preprocessed_cloud(
        &self,
        sequence: u32,
        frame: usize,
        with_normals: bool,
    ) -> Result<NpyCloud, DataError> {
        let scan = self.scan(sequence, frame)?;
        let voxels = voxel_down_sample(&scan, self.voxel_size.unwrap_or(REFERENCE_VOXEL_SIZE));
        let normals = if with_normals {
            estimate_normals(&voxels.points, NORMAL_RADIUS_M, NORMAL_MAX_NEIGHBOURS)
        } else {
            vec![[0.0; 3]; voxels.points.len()]
        };
        Ok(NpyCloud { points: voxels.points, intensity: voxels.reflectance, normals })
    }

    /// The raw scan of a frame (no down-sampling).
    pub fn scan(&self, sequence: u32, frame: usize) -> Result<VelodyneScan, DataError> {
        read_velodyne_bin(&self.scan_path(sequence, frame))
    }

    /// Loads one frame: the PNG, the scan down-sampled at `voxel_size`, `P_key·Tr` and `K`.
    pub fn load(&self, sample: KittiSampleRef) -> Result<CameraFrame, DataError> {
        let calib = self.calib_shared(sample.sequence)?;
        let sensor_to_camera = calib.velodyne_to_camera(sample.camera)?;
        let intrinsics_f32 = calib.intrinsics_f32(sample.camera);
        let image_path = self.image_path(sample);
        let cloud_path = self.scan_path(sample.sequence, sample.frame);
        let image = RgbImage::load(&image_path)?;
        let scan = read_velodyne_bin(&cloud_path)?;
        let scan = match self.voxel_size {
            Some(size) => voxel_down_sample(&scan, size),
            None => scan,
        };
        Ok(CameraFrame {
            id: SampleId {
                dataset: DatasetKind::KittiOdometry,
                sequence: format!("{:02}", sample.sequence),
                frame: sample.frame,
                camera: sample.camera.key().to_string(),
            },
            image,
            points: scan.points,
            sensor_to_camera,
            intrinsics_f32,
            image_path,
            cloud_path,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("cfi2p-kitti-raw-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn write_bin(path: &Path, records: &[[f32; 4]]) {
        let bytes: Vec<u8> = records.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(path, bytes).unwrap();
    }

    #[test]
    fn bin_scans_are_read_and_bad_ones_rejected() {
        let dir = temp_dir("bin");
        let path = dir.join("000000.bin");
        write_bin(&path, &[[1.0, 2.0, 3.0, 0.5], [4.0, 5.0, 6.0, 0.25]]);
        let scan = read_velodyne_bin(&path).unwrap();
        assert_eq!(scan.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(scan.reflectance, vec![0.5, 0.25]);

        let mut bytes = std::fs::read(&path).unwrap();
        bytes.truncate(30);
        std::fs::write(&path, &bytes).unwrap();
        let message = read_velodyne_bin(&path).unwrap_err().to_string();
        assert!(message.contains("000000.bin") && message.contains("30 bytes"), "{message}");

        write_bin(&path, &[[1.0, 2.0, 3.0, 0.5], [f32::INFINITY, 5.0, 6.0, 0.25]]);
        let error = read_velodyne_bin(&path).unwrap_err();
        assert!(matches!(error, DataError::NonFinitePoint { index: 1, .. }), "{error}");
        assert!(matches!(
            read_velodyne_bin(&dir.join("none.bin")),
            Err(DataError::MissingFile { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn voxels_hold_centroids_and_nearest_intensity() {
        let scan = VelodyneScan {
            // Two points share a voxel (min − 0.05 origin: x ∈ [−0.05, 0.05) is voxel 0).
            points: vec![[0.0, 0.0, 0.0], [0.04, 0.0, 0.0], [1.0, 1.0, 1.0]],
            reflectance: vec![0.1, 0.9, 0.5],
        };
        let voxels = voxel_down_sample(&scan, 0.1);
        assert_eq!(voxels.points.len(), 2);
        assert_eq!(voxels.points[0], [0.02, 0.0, 0.0]);
        assert_eq!(voxels.points[1], [1.0, 1.0, 1.0]);
        // 0.02 is equidistant from both raw points: either reflectance is a nearest one.
        assert!([0.1, 0.9].contains(&voxels.reflectance[0]));
        assert_eq!(voxels.reflectance[1], 0.5);

        let asymmetric = VelodyneScan {
            points: vec![[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.03, 0.0, 0.0]],
            reflectance: vec![0.1, 0.2, 0.3],
        };
        // Centroid 0.01333 → nearest raw point is the second.
        assert_eq!(voxel_down_sample(&asymmetric, 0.1).reflectance, vec![0.2]);
    }

    #[test]
    fn missing_or_corrupt_images_and_calibs_are_errors() {
        use crate::KittiCamera;
        let root = temp_dir("layout");
        let layout = KittiRawLayout::new(&root);
        let sample = KittiSampleRef { sequence: 0, frame: 0, camera: KittiCamera::P2 };
        let seq = layout.sequence_dir(0);
        std::fs::create_dir_all(seq.join("velodyne")).unwrap();
        std::fs::create_dir_all(seq.join("image_2")).unwrap();
        write_bin(&layout.scan_path(0, 0), &[[5.0, 0.0, 0.0, 0.5]; 8]);
        // No calib.txt yet.
        assert!(matches!(layout.load(sample), Err(DataError::Io { .. })));
        let line = |key: &str| format!("{key}: 700 0 600 0 0 700 180 0 0 0 1 0\n");
        let calib: String =
            ["P0", "P1", "P2", "P3"].map(line).concat() + "Tr: 0 -1 0 0 0 0 -1 0 1 0 0 0\n";
        std::fs::write(layout.calib_path(0), calib).unwrap();
        let message = layout.load(sample).unwrap_err().to_string();
        assert!(message.contains("missing image") && message.contains("000000.png"), "{message}");
        std::fs::write(layout.image_path(sample), b"not a png").unwrap();
        let error = layout.load(sample).unwrap_err();
        assert!(matches!(error, DataError::Image { .. }), "{error}");
        image::RgbImage::new(1226, 370).save(layout.image_path(sample)).unwrap();
        let frame = layout.load(sample).unwrap();
        assert_eq!(frame.points.len(), 1); // eight identical points share one voxel
        assert_eq!(layout.num_frames(0).unwrap(), 1);
        assert!(layout.poses(0).unwrap().is_none());
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// Fuzz finding (`cfi2p-fuzz --target nuscenes-tables --replay 0x81987385bc9c3cd3`): a
    /// cloud with NaN points (a neighbour keyframe moved by a zero quaternion) left every
    /// distance NaN, and the intensity was read at index `usize::MAX`.
    #[test]
    fn a_voxel_without_any_finite_distance_keeps_its_first_point() {
        let scan = VelodyneScan {
            points: vec![[1.0, 2.0, 3.0], [f32::NAN, 0.0, 0.0], [f32::NAN, f32::NAN, f32::NAN]],
            reflectance: vec![0.5, 0.25, 0.75],
        };
        let voxels = voxel_down_sample(&scan, REFERENCE_VOXEL_SIZE);
        assert_eq!(voxels.points.len(), voxels.reflectance.len());
        assert!(voxels.reflectance.iter().all(|r| scan.reflectance.contains(r)));
    }

    #[test]
    fn voxel_intensity_is_the_exact_nearest_raw_point() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        // Clustered points, so that many centroids sit near voxel faces.
        let points: Vec<[f32; 3]> = (0..4000)
            .map(|_| {
                std::array::from_fn(|_| {
                    rng.random_range(0..40) as f32 * 0.05 + rng.random_range(-0.01..0.01)
                })
            })
            .collect();
        let reflectance: Vec<f32> = (0..points.len()).map(|i| i as f32).collect();
        let scan = VelodyneScan { points: points.clone(), reflectance };
        let voxels = voxel_down_sample(&scan, 0.1);
        for (c, &r) in voxels.points.iter().zip(&voxels.reflectance) {
            let d2 = |p: &[f32; 3]| (0..3).map(|k| (p[k] - c[k]).powi(2)).sum::<f32>();
            let best = points.iter().map(d2).fold(f32::INFINITY, f32::min);
            assert_eq!(d2(&points[r as usize]), best, "centroid {c:?}");
        }
    }

    #[test]
    fn poses_parse_and_bad_lines_name_the_line() {
        let dir = temp_dir("poses");
        let path = dir.join("04.txt");
        std::fs::write(&path, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1 2\n").unwrap();
        let poses = read_poses(&path).unwrap();
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[1].translation.z, 2.0);
        std::fs::write(&path, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1\n").unwrap();
        let message = read_poses(&path).unwrap_err().to_string();
        assert!(message.contains("04.txt") && message.contains("line 2"), "{message}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
