//! Targets of the data crate: npy, `calib.txt`, velodyne `.bin`, `.pcd.bin`, the nuScenes
//! tables, PNG / JPEG images and KITTI pose text.

use std::collections::BTreeSet;
use std::path::Path;

use cfi2p_data::kitti::{read_cloud_npy, read_image_npy};
use cfi2p_data::kitti_raw::{
    NORMAL_MAX_NEIGHBOURS, NORMAL_RADIUS_M, REFERENCE_VOXEL_SIZE, estimate_normals, read_poses,
    read_velodyne_bin, voxel_down_sample,
};
use cfi2p_data::npy::NpyArray;
use cfi2p_data::nuscenes::{NuScenesConfig, NuScenesDevkit, read_pcd_bin};
use cfi2p_data::{KittiCalib, KittiCamera, RgbImage};
use image::{ColorType, ImageFormat};
use serde_json::json;

use super::{JPEG, PNG, RECORDS, Seed, SeedFile, TEXT, Target, Verdict, rejected};
use crate::mutate::Format;
use crate::seeds::{
    self, SCAN_SEED_RECORDS, npy_file, read, reduce_image, reduce_npy, reduce_scan,
};

/// Clouds up to this size also get their normals estimated (the kd-tree build and the
/// per-point search are what the raw layout's `preprocessed_cloud` runs; larger seeds would
/// only make cases slow).
const NORMALS_MAX_POINTS: usize = 4096;
/// Samples of one nuScenes case that are loaded completely (image, clouds, transforms).
const NUSCENES_LOADS: usize = 4;

pub(super) fn targets(shared: Option<&Path>) -> Vec<Target> {
    let data = shared.map(|s| s.join("data"));
    let data = data.as_deref();
    vec![
        npy(data),
        calib(data),
        velodyne(data),
        pcd(data),
        nuscenes(data),
        png(data),
        jpeg(data),
        poses(data),
    ]
}

/// The first error of `results`, or `Ok` when any succeeded (several readers try one file).
fn any_ok(results: Vec<Result<(), String>>) -> Result<(), Verdict> {
    if results.iter().any(Result::is_ok) {
        return Ok(());
    }
    Err(Verdict::Rejected(
        results.into_iter().filter_map(Result::err).collect::<Vec<_>>().join("; "),
    ))
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

// ---------------------------------------------------------------------------------------------
// npy

fn npy(data: Option<&Path>) -> Target {
    let mut seeds = Vec::new();
    if let Some(data) = data {
        let root = data.join("kitti-odometry-npy");
        let clouds = root.join("data_odometry_velodyne_npy/sequences/09/voxel0.1-SNr0.6");
        let images = root.join("data_odometry_color_npy/sequences/09/image_2");
        for path in seeds::files_with(&clouds, ".npy", 1)
            .into_iter()
            .chain(seeds::files_with(&images, ".npy", 1))
        {
            if let Some(bytes) = read(&path).and_then(|b| reduce_npy(&b)) {
                seeds.push(Seed::one(path.display().to_string(), "array.npy", Format::Npy, bytes));
            }
        }
    }
    let cloud: Vec<f32> = (0..7 * 8).map(|v| v as f32 * 0.25).collect();
    let builtin = [
        npy_file("<f4", true, &[7, 8], &f32_bytes(&cloud)),
        npy_file("<f4", false, &[3, 8], &f32_bytes(&cloud[..24])),
        npy_file("|u1", false, &[2, 4, 3], &(0..24).collect::<Vec<u8>>()),
        npy_file(
            ">f8",
            false,
            &[2],
            &[1.5f64, -2.0].iter().flat_map(|v| v.to_be_bytes()).collect::<Vec<_>>(),
        ),
        npy_file(
            "<i8",
            true,
            &[2, 2],
            &[1i64, 2, 3, 4].iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<_>>(),
        ),
    ];
    for bytes in builtin {
        seeds.push(Seed::one("built-in npy", "array.npy", Format::Npy, bytes));
    }
    Target {
        name: "npy",
        feeds: "NpyArray::<f32|f64|u8|i32|i64>::read, kitti::read_cloud_npy, kitti::read_image_npy",
        seeds,
        alloc: RECORDS,
        run: run_npy,
    }
}

fn run_npy(dir: &Path) -> Result<(), Verdict> {
    let path = dir.join("array.npy");
    let e = |r: Result<(), cfi2p_data::DataError>| r.map_err(|e| e.to_string());
    any_ok(vec![
        e(NpyArray::<f32>::read(&path).map(drop)),
        e(NpyArray::<f64>::read(&path).map(drop)),
        e(NpyArray::<u8>::read(&path).map(drop)),
        e(NpyArray::<i32>::read(&path).map(drop)),
        e(NpyArray::<i64>::read(&path).map(drop)),
        e(read_cloud_npy(&path).map(drop)),
        e(read_image_npy(&path).map(drop)),
    ])
}

// ---------------------------------------------------------------------------------------------
// calib.txt

/// A KITTI object-detection `calib/000000.txt`: `P0`–`P3`, `R0_rect`, `Tr_velo_to_cam`,
/// `Tr_imu_to_velo` (no `Tr`, so the odometry reader must reject it cleanly).
const OBJECT_CALIB: &str = "\
P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P1: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 -2.717806e-01
Tr_imu_to_velo: 9.999976e-01 7.553071e-04 -2.035826e-03 -8.086759e-01 -7.854027e-04 9.998898e-01 -1.482298e-02 3.195559e-01 2.024406e-03 1.482454e-02 9.998881e-01 -7.997231e-01
";

/// A KITTI raw `calib_cam_to_cam.txt` (abridged) and `calib_velo_to_cam.txt`: other keys and
/// row lengths, a date line with colons.
const RAW_CALIB: &str = "\
calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_00: 1.392000e+03 5.120000e+02
K_00: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00
D_00: -3.728755e-01 2.037299e-01 2.219027e-03 1.383707e-03 -7.233722e-02
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
";

fn calib(data: Option<&Path>) -> Target {
    let mut seeds = Vec::new();
    let mut seen = BTreeSet::new();
    if let Some(data) = data {
        let mut paths = vec![data.join("kitti-odometry/sequences/04/calib.txt")];
        for seq in 0..22 {
            paths.push(data.join(format!("kitti-odometry-npy/calib/{seq:02}/calib.txt")));
        }
        for path in paths {
            if let Some(bytes) = read(&path).filter(|b| seen.insert(b.clone())) {
                seeds.push(Seed::one(path.display().to_string(), "calib.txt", Format::Text, bytes));
            }
        }
    }
    let odometry: String = OBJECT_CALIB
        .lines()
        .take(4)
        .chain(std::iter::once(
            OBJECT_CALIB
                .lines()
                .nth(5)
                .expect("Tr_velo_to_cam line")
                .replacen("Tr_velo_to_cam", "Tr", 1)
                .as_str(),
        ))
        .map(|l| format!("{l}\n"))
        .collect();
    seeds.push(Seed::one(
        "built-in odometry calib",
        "calib.txt",
        Format::Text,
        odometry.into_bytes(),
    ));
    seeds.push(
        Seed::one("built-in KITTI object calib", "calib.txt", Format::Text, OBJECT_CALIB.into())
            .foreign(),
    );
    seeds.push(
        Seed::one("built-in KITTI raw calib", "calib.txt", Format::Text, RAW_CALIB.into())
            .foreign(),
    );
    Target {
        name: "calib",
        feeds: "KittiCalib::from_file, then intrinsics / camera_offset / velodyne_to_camera of P0–P3 (odometry, object and raw layouts)",
        seeds,
        alloc: TEXT,
        run: run_calib,
    }
}

fn run_calib(dir: &Path) -> Result<(), Verdict> {
    let calib = KittiCalib::from_file(dir.join("calib.txt")).map_err(rejected)?;
    for camera in KittiCamera::ALL {
        let _ = calib.camera_offset(camera);
        let _ = calib.velodyne_to_camera_matrix(camera);
        calib.intrinsics(camera).map_err(rejected)?;
        calib.velodyne_to_camera(camera).map_err(rejected)?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// velodyne .bin and nuScenes .pcd.bin

fn scan_seeds(
    data: Option<&Path>,
    folder: &str,
    suffix: &str,
    record: usize,
    name: &str,
) -> Vec<Seed> {
    let mut seeds = Vec::new();
    if let Some(data) = data {
        for path in seeds::files_with(&data.join(folder), suffix, 2) {
            if let Some(bytes) = read(&path) {
                let bytes = reduce_scan(&bytes, record, SCAN_SEED_RECORDS);
                seeds.push(Seed::one(path.display().to_string(), name, Format::Binary, bytes));
            }
        }
    }
    let values = record / 4;
    let points: Vec<f32> = (0..8 * values).map(|i| ((i * 37) % 101) as f32 * 0.3 - 15.0).collect();
    seeds.push(Seed::one("built-in scan", name, Format::Binary, f32_bytes(&points)));
    seeds
}

fn velodyne(data: Option<&Path>) -> Target {
    Target {
        name: "velodyne-bin",
        feeds: "kitti_raw::read_velodyne_bin, voxel_down_sample (0.1 m), estimate_normals",
        seeds: scan_seeds(data, "kitti-odometry/sequences/04/velodyne", ".bin", 16, "scan.bin"),
        alloc: RECORDS,
        run: run_velodyne,
    }
}

fn run_velodyne(dir: &Path) -> Result<(), Verdict> {
    let scan = read_velodyne_bin(&dir.join("scan.bin")).map_err(rejected)?;
    let voxels = voxel_down_sample(&scan, REFERENCE_VOXEL_SIZE);
    if voxels.points.len() <= NORMALS_MAX_POINTS {
        estimate_normals(&voxels.points, NORMAL_RADIUS_M, NORMAL_MAX_NEIGHBOURS);
    }
    Ok(())
}

fn pcd(data: Option<&Path>) -> Target {
    Target {
        name: "pcd-bin",
        feeds: "nuscenes::read_pcd_bin, voxel_down_sample (0.3 m)",
        seeds: scan_seeds(data, "nuscenes-mini/samples/LIDAR_TOP", ".pcd.bin", 20, "scan.pcd.bin"),
        alloc: RECORDS,
        run: run_pcd,
    }
}

fn run_pcd(dir: &Path) -> Result<(), Verdict> {
    let scan = read_pcd_bin(&dir.join("scan.pcd.bin")).map_err(rejected)?;
    voxel_down_sample(&scan, NuScenesConfig::default().voxel_size);
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// nuScenes tables

const VERSION: &str = "v1.0-mini";

/// Small built-in tables: one scene of two keyframes, LIDAR_TOP and CAM_FRONT.
fn builtin_tables() -> Vec<(String, serde_json::Value)> {
    let q = json!([1.0, 0.0, 0.0, 0.0]);
    let k = json!([[100.0, 0.0, 32.0], [0.0, 100.0, 60.0], [0.0, 0.0, 1.0]]);
    let data_row = |token: &str, sample: &str, calib: &str, file: &str, prev: &str, next: &str| {
        json!({"token": token, "sample_token": sample, "ego_pose_token": format!("e{token}"),
               "calibrated_sensor_token": calib, "timestamp": 1000, "is_key_frame": true,
               "filename": file, "prev": prev, "next": next})
    };
    vec![
        (
            "scene".into(),
            json!([{"token": "sc", "name": "scene-0001", "first_sample_token": "s1", "nbr_samples": 2}]),
        ),
        (
            "sample".into(),
            json!([
            {"token": "s1", "timestamp": 1000, "prev": "", "next": "s2", "scene_token": "sc"},
            {"token": "s2", "timestamp": 1500, "prev": "s1", "next": "", "scene_token": "sc"}]),
        ),
        (
            "sample_data".into(),
            json!([
                data_row("l1", "s1", "cl", "samples/LIDAR_TOP/a.pcd.bin", "", "l2"),
                data_row("l2", "s2", "cl", "samples/LIDAR_TOP/b.pcd.bin", "l1", ""),
                data_row("c1", "s1", "cc", "samples/CAM_FRONT/a.jpg", "", "c2"),
                data_row("c2", "s2", "cc", "samples/CAM_FRONT/b.jpg", "c1", "")
            ]),
        ),
        (
            "ego_pose".into(),
            json!(
                ["el1", "el2", "ec1", "ec2"]
                    .iter()
                    .map(|t| json!({"token": t, "translation": [1.0, 2.0, 0.0], "rotation": q}))
                    .collect::<Vec<_>>()
            ),
        ),
        (
            "calibrated_sensor".into(),
            json!([
            {"token": "cl", "sensor_token": "sl", "translation": [0.0, 0.0, 1.8], "rotation": q, "camera_intrinsic": []},
            {"token": "cc", "sensor_token": "sc", "translation": [1.0, 0.0, 1.5], "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": k}]),
        ),
        (
            "sensor".into(),
            json!([{"token": "sl", "channel": "LIDAR_TOP"}, {"token": "sc", "channel": "CAM_FRONT"}]),
        ),
    ]
}

/// The files a case needs beside the tables: each keyframe's scan and image, small.
fn nuscenes_seed(
    origin: String,
    tables: Vec<(String, serde_json::Value)>,
    scan: &[u8],
    jpeg: &[u8],
) -> Seed {
    let mut files: Vec<SeedFile> = tables
        .iter()
        .map(|(name, rows)| SeedFile {
            name: format!("{VERSION}/{name}.json"),
            format: Format::Json,
            mutable: true,
            bytes: serde_json::to_vec_pretty(rows).expect("a Value serialises"),
        })
        .collect();
    let data = tables.iter().find(|(n, _)| n == "sample_data").map(|(_, rows)| rows.clone());
    for row in data.as_ref().and_then(|d| d.as_array()).into_iter().flatten() {
        if row["is_key_frame"] != json!(true) {
            continue;
        }
        let file = row["filename"].as_str().unwrap_or_default().to_string();
        let bytes = if file.ends_with(".pcd.bin") { scan.to_vec() } else { jpeg.to_vec() };
        files.push(SeedFile { name: file, format: Format::Binary, mutable: false, bytes });
    }
    Seed { origin, files, expect_ok: true }
}

fn nuscenes(data: Option<&Path>) -> Target {
    // CorrI2P's image crop drops 100 rows: the image must be taller than that
    let small_jpeg =
        seeds::encode(&seeds::synthetic_image(64, 120), ImageFormat::Jpeg, ColorType::Rgb8)
            .expect("encodes");
    let points: Vec<f32> = (0..64 * 5).map(|i| ((i * 53) % 97) as f32 * 0.4 - 19.0).collect();
    let small_scan = f32_bytes(&points);
    let mut seeds = Vec::new();
    if let Some(root) = data.map(|d| d.join("nuscenes-mini")) {
        let scan = seeds::files_with(&root.join("samples/LIDAR_TOP"), ".pcd.bin", 1)
            .first()
            .and_then(|p| read(p))
            .map(|b| reduce_scan(&b, 20, SCAN_SEED_RECORDS))
            .unwrap_or_else(|| small_scan.clone());
        let jpeg = seeds::files_with(&root.join("samples/CAM_FRONT"), ".jpg", 1)
            .first()
            .and_then(|p| read(p))
            .and_then(|b| reduce_image(&b, 64, 120, ImageFormat::Jpeg, ColorType::Rgb8))
            .unwrap_or_else(|| small_jpeg.clone());
        if let Some(tables) = seeds::reduce_nuscenes(&root.join(VERSION), 3) {
            seeds.push(nuscenes_seed(
                root.join(VERSION).display().to_string(),
                tables,
                &scan,
                &jpeg,
            ));
        }
    }
    seeds.push(nuscenes_seed(
        "built-in nuScenes tables".into(),
        builtin_tables(),
        &small_scan,
        &small_jpeg,
    ));
    Target {
        name: "nuscenes-tables",
        feeds: "NuScenesDevkit::open, samples, lidar_to_camera, camera_intrinsics, channel, load (keyframe accumulation, image crop) of the first samples",
        seeds,
        alloc: TEXT,
        run: run_nuscenes,
    }
}

fn run_nuscenes(dir: &Path) -> Result<(), Verdict> {
    let devkit = NuScenesDevkit::open(dir, VERSION).map_err(rejected)?;
    let names: Vec<String> = devkit.scene_names().into_iter().map(str::to_string).collect();
    let samples = devkit.samples(&names).map_err(rejected)?;
    for sample in samples.iter().take(NUSCENES_LOADS) {
        devkit.lidar_to_camera(&sample.lidar_token, &sample.camera_token).map_err(rejected)?;
        devkit.camera_intrinsics(&sample.camera_token).map_err(rejected)?;
        devkit.channel(&sample.lidar_token).map_err(rejected)?;
        devkit.timestamp(&sample.camera_token).map_err(rejected)?;
        devkit.load(sample, &NuScenesConfig::default()).map_err(rejected)?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// PNG and JPEG

fn image_target(
    data: Option<&Path>,
    name: &'static str,
    folder: &str,
    suffix: &str,
    format: ImageFormat,
    file_format: Format,
    colors: &[ColorType],
) -> Target {
    let file = format!("image.{}", suffix.trim_start_matches('.'));
    let mut seeds = Vec::new();
    let real = data.and_then(|d| {
        seeds::files_with(&d.join(folder), suffix, 1)
            .first()
            .and_then(|p| read(p).map(|b| (p.clone(), b)))
    });
    for &color in colors {
        if let Some((path, bytes)) = &real
            && let Some(small) = reduce_image(bytes, 24, 12, format, color)
        {
            seeds.push(Seed::one(
                format!("{} ({color:?} crop)", path.display()),
                &file,
                file_format,
                small,
            ));
        }
        let built = seeds::encode(&seeds::synthetic_image(8, 4), format, color).expect("encodes");
        seeds.push(Seed::one(format!("built-in {color:?}"), &file, file_format, built));
    }
    Target {
        name,
        feeds: "RgbImage::load (the image crate's decoder under the loader's limits)",
        seeds,
        alloc: if file_format == Format::Png { PNG } else { JPEG },
        run: if file_format == Format::Png { run_png } else { run_jpeg },
    }
}

fn png(data: Option<&Path>) -> Target {
    let colors =
        [ColorType::Rgb8, ColorType::L8, ColorType::La8, ColorType::Rgba8, ColorType::Rgb16];
    image_target(
        data,
        "png",
        "kitti-odometry/sequences/04/image_2",
        ".png",
        ImageFormat::Png,
        Format::Png,
        &colors,
    )
}

fn jpeg(data: Option<&Path>) -> Target {
    let colors = [ColorType::Rgb8, ColorType::L8];
    image_target(
        data,
        "jpeg",
        "nuscenes-mini/samples/CAM_FRONT",
        ".jpg",
        ImageFormat::Jpeg,
        Format::Jpeg,
        &colors,
    )
}

fn run_png(dir: &Path) -> Result<(), Verdict> {
    RgbImage::load(dir.join("image.png")).map(drop).map_err(rejected)
}

fn run_jpeg(dir: &Path) -> Result<(), Verdict> {
    RgbImage::load(dir.join("image.jpg")).map(drop).map_err(rejected)
}

// ---------------------------------------------------------------------------------------------
// poses

fn poses(data: Option<&Path>) -> Target {
    let mut seeds = Vec::new();
    if let Some(text) = data.and_then(|d| read(&d.join("kitti-odometry/poses/04.txt"))) {
        let head: Vec<u8> = String::from_utf8_lossy(&text)
            .lines()
            .take(8)
            .flat_map(|l| format!("{l}\n").into_bytes())
            .collect();
        seeds.push(Seed::one(
            "shared/data/kitti-odometry/poses/04.txt (8 lines)",
            "poses.txt",
            Format::Text,
            head,
        ));
    }
    let builtin = "1 0 0 0 0 1 0 0 0 0 1 0\n\n9.999996e-01 -9.035185e-04 -2.101169e-04 1.289128e-03 9.037964e-04 9.999987e-01 1.325646e-03 -1.821616e-02 2.089193e-04 -1.325834e-03 9.999991e-01 1.310643e+00\n";
    seeds.push(Seed::one("built-in poses", "poses.txt", Format::Text, builtin.into()));
    Target {
        name: "kitti-poses",
        feeds: "kitti_raw::read_poses",
        seeds,
        alloc: TEXT,
        run: |dir| read_poses(&dir.join("poses.txt")).map(drop).map_err(rejected),
    }
}
