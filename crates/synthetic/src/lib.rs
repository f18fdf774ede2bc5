//! Procedural street scenes: the built-in default dataset.
//!
//! [`generate`] lays out a street from a seed (road with lane markings, curbs and sidewalks,
//! cross streets, buildings with windowed façades, street lights, signs, parked cars and
//! traffic, trees), places the
//! vehicle in a lane, and renders what its two sensors see:
//! - a camera image by ray casting (pinhole, KITTI P2 intrinsics and 1226×370 by default,
//!   Lambertian shading with sun and ambient, cast shadows, sky gradient, texture noise), with
//!   per-pixel depth (camera z), object id and material id buffers;
//! - a LiDAR scan from a spinning 64-beam scanner (KITTI HDL-64E-like: +2° to −24.9°, 2000
//!   firings a turn, 80 m, σ = 2 cm range noise, reflectance per material, dropouts), in the
//!   LiDAR frame (x forward, y left, z up) 1.73 m above the road.
//!
//! Both sensors query the same surfaces, so a material's colour and its reflectance, and an
//! object's silhouette and its points, line up; the camera is placed by the KITTI extrinsic
//! (`P2·Tr` of seq 04), so [`SyntheticFrame::lidar_to_camera`] projects the cloud onto the image
//! exactly as a KITTI calibration does.
//!
//! Defaults ([`SyntheticConfig::default`]):
//! - camera: 1226×370, fx = fy = 707.0912, cx = 601.8873, cy = 183.1104 (KITTI seq 04 P2);
//!   `camera.scale` resizes image and `K` together (×0.5 → 613×185);
//! - LiDAR: 64 beams evenly from +2° to −24.9°, 2000 firings over 360°, 2.5–80 m, range σ 2 cm,
//!   reflectance σ 0.02, 2 % random loss, losses rising from 84° incidence to certain at 90°,
//!   45 % loss on glass and 15 % on foliage, mounted 1.73 m above the road;
//! - extrinsic: KITTI seq 04 `P2·Tr` — `R` = `Tr`'s rotation (re-orthonormalised), `t` =
//!   (0.05625, −0.07481, −0.32779) m; the camera centre is at (0.327, 0.056, −0.076) m in the
//!   LiDAR frame, i.e. 0.33 m ahead of, 6 cm left of and 8 cm below the LiDAR (1.65 m above the
//!   road), as on the KITTI car;
//! - street: 260 m long, two 3.5 m lanes plus 2.3 m parking strips, 2.5–5 m sidewalks with a
//!   15 cm curb, buildings 8–24 m wide and 6–24 m high; per 100 m and side 9 parked cars, 6
//!   trees, 3.5 street lights, 2 signs; per 100 m 3 cars of traffic in the lanes and 0.5 cross
//!   streets (junctions, with their own sidewalks and buildings).
//!
//! [`SyntheticConfig::small_demo`] is the 512×160 crop of the ×0.5 image (fx = 353.5456,
//! cx = 250.9437, cy = 79.5552) with 32 beams × 1024 firings.
//!
//! Everything is deterministic in the seed: the street, the sun, the vehicle pose and the LiDAR
//! noise come from separate streams of it, so e.g. a coarser LiDAR sees the same street.

pub mod camera_render;
pub mod config;
pub mod lidar;
pub mod raycast;
pub mod scene;

use cfi2p_geometry::camera::PinholeCamera;
use cfi2p_geometry::frames::{Camera, Lidar, World};
use cfi2p_geometry::transform::{Rigid3, rotation_x, rotation_y, rotation_z};
use nalgebra::Vector3;
use rand::RngExt;

pub use config::{CameraConfig, LidarConfig, SceneConfig, SyntheticConfig, kitti_lidar_to_camera};
pub use scene::{Material, ObjectKind, ROAD_ID, SKY_ID, TERRAIN_ID};

/// Errors of the synthetic generator.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SyntheticError {
    /// A config value out of its range; `field` is its dotted TOML path.
    #[error("invalid synthetic config: `{field}` {reason}")]
    InvalidConfig { field: &'static str, reason: String },
}

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticFrame {
    pub width: usize,
    pub height: usize,
    /// `height·width·3` bytes, `data[(y·width + x)·3 + c]`, RGB (gamma-encoded).
    pub image_rgb: Vec<u8>,
    /// Per pixel camera-frame z of the surface seen, metres (`f32::INFINITY` for sky).
    pub depth: Vec<f32>,
    /// Per pixel object id (0 = sky; see [`SyntheticFrame::objects`]).
    pub object_ids: Vec<u32>,
    /// Per pixel [`Material`] discriminant (0 = sky).
    pub material_ids: Vec<u8>,
    /// LiDAR points in the LiDAR frame (x forward, y left, z up), metres, in firing order.
    pub points: Vec<[f32; 3]>,
    /// Per point reflectance in [0, 1].
    pub reflectance: Vec<f32>,
    /// Per point object id (never 0).
    pub point_object_ids: Vec<u32>,
    /// Per point [`Material`] discriminant.
    pub point_material_ids: Vec<u8>,
    /// What each object id is: `objects[id]`.
    pub objects: Vec<ObjectKind>,
    /// LiDAR → camera (x right, y down, z forward), as in the config.
    pub lidar_to_camera: Rigid3<Lidar, Camera>,
    /// Intrinsics of `image_rgb` (pixel centres at integer coordinates).
    pub intrinsics: PinholeCamera,
    /// The LiDAR's pose in the scene frame (x along the street, z up, road at z = 0).
    pub lidar_to_world: Rigid3<Lidar, World>,
    pub seed: u64,
}

impl SyntheticFrame {
    /// The image pixel (row-major index) a LiDAR point projects to and its camera depth; `None`
    /// behind the camera or outside the image.
    pub fn pixel_of(&self, p: &[f32; 3]) -> Option<(usize, f32)> {
        let q = self.lidar_to_camera.transform_point(&nalgebra::Point3::new(
            f64::from(p[0]),
            f64::from(p[1]),
            f64::from(p[2]),
        ));
        let uv = self.intrinsics.project_in_front(&q)?;
        let (u, v) = PinholeCamera::round_pixel(&uv);
        ((0..self.width as i64).contains(&u) && (0..self.height as i64).contains(&v))
            .then(|| (v as usize * self.width + u as usize, q.z as f32))
    }
}

/// Seed streams, one per purpose.
const STREAM_SCENE: u64 = 1;
const STREAM_POSE: u64 = 2;
const STREAM_LIDAR: u64 = 3;
const STREAM_TEXTURE: u64 = 4;
/// Vehicle pitch and roll jitter, ±degrees: road camber and suspension.
const MAX_TILT_DEG: f64 = 0.5;

/// Generates the frame of `seed`.
///
/// # Errors
///
/// [`SyntheticError::InvalidConfig`] from [`SyntheticConfig::validate`].
pub fn generate(config: &SyntheticConfig, seed: u64) -> Result<SyntheticFrame, SyntheticError> {
    config.validate()?;
    let texture_seed = scene::mix64(seed ^ scene::mix64(STREAM_TEXTURE));
    // The pose first, so the traffic can keep clear of the vehicle.
    let lidar_to_world = vehicle_pose(config, &mut scene::stream_rng(seed, STREAM_POSE));
    let ego = [lidar_to_world.translation.x, lidar_to_world.translation.y];
    let scene = scene::Scene::generate(
        &config.scene,
        &mut scene::stream_rng(seed, STREAM_SCENE),
        texture_seed,
        config.camera.sun_elevation_deg,
        ego,
    );
    let camera_to_world: Rigid3<Camera, World> = lidar_to_world * config.lidar_to_camera.inverse();
    let (width, height) = config.image_size();
    let intrinsics = config.intrinsics();
    let image =
        camera_render::render(&scene, &config.camera, &intrinsics, width, height, &camera_to_world);
    let scan = lidar::scan(
        &scene,
        &config.lidar,
        &lidar_to_world,
        &mut scene::stream_rng(seed, STREAM_LIDAR),
    );
    Ok(SyntheticFrame {
        width,
        height,
        image_rgb: image.rgb,
        depth: image.depth,
        object_ids: image.object_ids,
        material_ids: image.material_ids,
        points: scan.points,
        reflectance: scan.reflectance,
        point_object_ids: scan.object_ids,
        point_material_ids: scan.material_ids,
        objects: scene.objects,
        lidar_to_camera: config.lidar_to_camera,
        intrinsics,
        lidar_to_world,
        seed,
    })
}

/// The LiDAR pose: in a right-hand lane (driving on the right), heading along ±x with yaw,
/// pitch and roll jitter, `mount_height` above the road.
fn vehicle_pose(config: &SyntheticConfig, rng: &mut rand_pcg::Pcg64) -> Rigid3<Lidar, World> {
    let s = &config.scene;
    // Lanes counted from the right edge when heading +x (y < 0 side).
    let right_lanes = (s.lanes / 2).max(1);
    let lane = rng.random_range(0..right_lanes);
    let lane_y = -0.5 * s.lanes as f64 * s.lane_width + (lane as f64 + 0.5) * s.lane_width;
    let jitter =
        |rng: &mut rand_pcg::Pcg64, a: f64| if a > 0.0 { rng.random_range(-a..=a) } else { 0.0 };
    let y = lane_y + jitter(rng, s.vehicle_lateral_jitter);
    let x = jitter(rng, s.vehicle_x_range);
    let backwards = rng.random_bool(0.5);
    let yaw = jitter(rng, s.vehicle_yaw_deg.to_radians())
        + if backwards { std::f64::consts::PI } else { 0.0 };
    let pitch = jitter(rng, MAX_TILT_DEG.to_radians());
    let roll = jitter(rng, MAX_TILT_DEG.to_radians());
    // Heading −x mirrors the lane to the other side of the centre line.
    let (x, y) = if backwards { (x, -y) } else { (x, y) };
    Rigid3::new(
        rotation_z(yaw) * rotation_y(pitch) * rotation_x(roll),
        Vector3::new(x, y, config.lidar.mount_height),
    )
}

/// Image size of [`SyntheticConfig::tiny`], chosen so both training stages run on two CPU cores
/// in minutes.
pub const TINY_WIDTH: usize = 256;
/// See [`TINY_WIDTH`].
pub const TINY_HEIGHT: usize = 80;

impl SyntheticConfig {
    /// A tiny frame for CPU training in minutes: 256×80 image with the KITTI field of view
    /// (K = 256/1226 · K_KITTI, principal point centred), 32 beams × 720 firings. Use it with
    /// `cfi2p_data::synthetic::tiny_processing`.
    pub fn tiny() -> Self {
        let default = Self::default();
        let s = TINY_WIDTH as f64 / default.camera.width as f64;
        Self {
            camera: CameraConfig {
                width: TINY_WIDTH,
                height: TINY_HEIGHT,
                fx: default.camera.fx * s,
                fy: default.camera.fy * s,
                cx: 0.5 * TINY_WIDTH as f64,
                cy: default.camera.cy * s,
                ..default.camera.clone()
            },
            lidar: LidarConfig { beams: 32, azimuth_steps: 720, ..default.lidar.clone() },
            ..default
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A point counts as seen by the camera when its camera z is within this of the depth
    /// buffer: 2.5σ of the 2 cm range noise plus the depth change across the point's pixel on
    /// surfaces seen at moderate slant.
    const VISIBLE_TOLERANCE_M: f32 = 0.06;
    /// Adjacent pixels whose depths differ by more than this (absolute, metres, and relative)
    /// are a depth edge. The relative part keeps the far road, whose depth grows fast from row
    /// to row, from counting as edges: ground depth changes by z/(f·h) ≈ 7 % per row at 80 m.
    const EDGE_ABS_M: f32 = 0.5;
    const EDGE_REL: f32 = 0.15;

    struct Agreement {
        in_image: usize,
        visible: usize,
        same_id: usize,
    }

    fn agreement(frame: &SyntheticFrame) -> Agreement {
        let mut a = Agreement { in_image: 0, visible: 0, same_id: 0 };
        for (p, id) in frame.points.iter().zip(&frame.point_object_ids) {
            let Some((pixel, z)) = frame.pixel_of(p) else { continue };
            a.in_image += 1;
            if (frame.depth[pixel] - z).abs() < VISIBLE_TOLERANCE_M {
                a.visible += 1;
                a.same_id += usize::from(frame.object_ids[pixel] == *id);
            }
        }
        a
    }

    /// Depth edges between horizontal and vertical neighbours within `max_depth`, and how many
    /// of them separate different objects.
    fn depth_edges(frame: &SyntheticFrame, max_depth: f32) -> (usize, usize) {
        let (w, h) = (frame.width, frame.height);
        let (mut edges, mut id_changes) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                for j in
                    [(x + 1 < w).then(|| i + 1), (y + 1 < h).then(|| i + w)].into_iter().flatten()
                {
                    let (a, b) = (frame.depth[i], frame.depth[j]);
                    if !(a < max_depth && b < max_depth) {
                        continue;
                    }
                    let diff = (a - b).abs();
                    if diff > EDGE_ABS_M && diff > EDGE_REL * a.min(b) {
                        edges += 1;
                        id_changes += usize::from(frame.object_ids[i] != frame.object_ids[j]);
                    }
                }
            }
        }
        (edges, id_changes)
    }

    fn small() -> SyntheticConfig {
        let mut c = SyntheticConfig::small_demo();
        c.camera.width = 200;
        c.camera.height = 64;
        c.camera.fx = 140.0;
        c.camera.fy = 140.0;
        c.camera.cx = 99.5;
        c.camera.cy = 31.5;
        c.lidar.beams = 16;
        c.lidar.azimuth_steps = 360;
        c
    }

    #[test]
    fn same_seed_same_frame_other_seed_other_street() {
        let config = small();
        let a = generate(&config, 42).unwrap();
        let b = generate(&config, 42).unwrap();
        assert!(a == b, "same seed must give a bit-identical frame");
        let c = generate(&config, 43).unwrap();
        assert_ne!(a.image_rgb, c.image_rgb);
        assert_ne!(a.points, c.points);
        assert_ne!(a.lidar_to_world, c.lidar_to_world);
        // Bit identity down to the float bits, not only `==`.
        assert!(
            a.points.iter().zip(&b.points).all(|(p, q)| p.map(f32::to_bits) == q.map(f32::to_bits))
        );
        // A coarser LiDAR sees the same street from the same pose, with the same image.
        let mut coarse = config.clone();
        coarse.lidar.beams = 8;
        let d = generate(&coarse, 42).unwrap();
        assert_eq!((d.image_rgb, d.lidar_to_world), (a.image_rgb, a.lidar_to_world));
    }

    #[test]
    fn image_and_cloud_agree_at_kitti_size() {
        let config = SyntheticConfig::default();
        for seed in [0, 1, 2] {
            let frame = generate(&config, seed).unwrap();
            assert_eq!((frame.width, frame.height), (1226, 370));
            let a = agreement(&frame);
            let fraction = a.in_image as f64 / frame.points.len() as f64;
            let visible = a.visible as f64 / a.in_image as f64;
            let same = a.same_id as f64 / a.visible as f64;
            println!(
                "seed {seed}: {} points, {:.1} % in image, {:.1} % of those visible, {:.2} % same id",
                frame.points.len(),
                100.0 * fraction,
                100.0 * visible,
                100.0 * same
            );
            // KITTI seq 04: ≈ 16 % of a scan lands in image_2.
            assert!((0.08..0.25).contains(&fraction), "{fraction}");
            // The cloud is dense (KITTI: ~124k points, here ~128k firings minus sky and losses).
            assert!(frame.points.len() > 60_000, "{}", frame.points.len());
            // Most projected points are seen by the camera (the rest are hidden behind
            // something from the camera's slightly different viewpoint, or on steep ground).
            assert!(visible > 0.5, "{visible}");
            assert!(same >= 0.95, "{same}");

            let (edges, changes) = depth_edges(&frame, config.lidar.max_range as f32);
            let coincide = changes as f64 / edges as f64;
            println!(
                "seed {seed}: {edges} depth edges, {:.2} % at object-id changes",
                100.0 * coincide
            );
            assert!(edges > 500, "{edges}");
            assert!(coincide >= 0.95, "{coincide}");
        }
    }

    #[test]
    fn image_and_cloud_agree_at_other_sizes() {
        let mut half = SyntheticConfig::default();
        half.camera.scale = 0.5;
        for (name, config) in [("demo", SyntheticConfig::small_demo()), ("half", half)] {
            let frame = generate(&config, 5).unwrap();
            let a = agreement(&frame);
            let fraction = a.in_image as f64 / frame.points.len() as f64;
            let same = a.same_id as f64 / a.visible as f64;
            println!(
                "{name}: {}×{}, {:.1} % in image, {:.2} % same id",
                frame.width,
                frame.height,
                100.0 * fraction,
                100.0 * same
            );
            // The 512×160 crop sees a narrower field than the full image.
            assert!((0.05..0.25).contains(&fraction), "{name}: {fraction}");
            assert!(a.visible as f64 > 0.5 * a.in_image as f64, "{name}");
            assert!(same >= 0.95, "{name}: {same}");
        }
    }

    #[test]
    fn seeds_give_different_streets() {
        let config = small();
        let poses: Vec<_> = (0..20)
            .map(|seed| {
                let mut rng = scene::stream_rng(seed, STREAM_POSE);
                vehicle_pose(&config, &mut rng).to_matrix4()
            })
            .collect();
        for i in 0..poses.len() {
            for j in 0..i {
                assert_ne!(poses[i], poses[j]);
            }
        }
        let layouts: std::collections::BTreeSet<usize> = (0..20)
            .map(|seed| {
                scene::Scene::generate(
                    &config.scene,
                    &mut scene::stream_rng(seed, STREAM_SCENE),
                    seed,
                    [30.0, 60.0],
                    [0.0, 0.0],
                )
                .shapes
                .len()
            })
            .collect();
        // Primitive counts alone already differ between most seeds.
        assert!(layouts.len() >= 8, "{layouts:?}");
    }

    #[test]
    fn cloud_is_well_formed() {
        let config = SyntheticConfig::small_demo();
        for seed in [7, 8] {
            let f = generate(&config, seed).unwrap();
            let n = f.points.len();
            assert!(n > 0 && n <= config.lidar.beams * config.lidar.azimuth_steps);
            assert_eq!(
                (f.reflectance.len(), f.point_object_ids.len(), f.point_material_ids.len()),
                (n, n, n)
            );
            assert_eq!(f.image_rgb.len(), 3 * f.width * f.height);
            assert_eq!(
                (f.depth.len(), f.object_ids.len(), f.material_ids.len()),
                (f.width * f.height, f.width * f.height, f.width * f.height)
            );
            let mut ranges_ok = true;
            for (p, r) in f.points.iter().zip(&f.reflectance) {
                assert!(p.iter().all(|v| v.is_finite()), "{p:?}");
                let range = f64::from(p[0]).hypot(f64::from(p[1])).hypot(f64::from(p[2]));
                // f32 storage of ≤ 80 m.
                ranges_ok &= range <= config.lidar.max_range + 1e-4
                    && range >= config.lidar.min_range - 1e-4;
                assert!((0.0..=1.0).contains(r), "{r}");
            }
            assert!(ranges_ok);
            assert!(
                f.point_object_ids
                    .iter()
                    .all(|&id| id != SKY_ID && (id as usize) < f.objects.len())
            );
            assert!(f.depth.iter().all(|d| !d.is_nan() && *d > 0.0));
            // Upper beams see past the buildings into the sky along the street: fewer points
            // than firings, and no point above the top beam.
            let top = config.lidar.elevation_max_deg.to_radians().tan() as f32;
            assert!(f.points.iter().all(|p| p[2] <= top * p[0].hypot(p[1]) + 0.1));
            // Reflectance carries the material: lane paint is brighter than asphalt.
            let mean_of = |m: Material| {
                let v: Vec<f32> = f
                    .point_material_ids
                    .iter()
                    .zip(&f.reflectance)
                    .filter(|(id, _)| **id == m as u8)
                    .map(|(_, r)| *r)
                    .collect();
                (!v.is_empty()).then(|| v.iter().sum::<f32>() / v.len() as f32)
            };
            let asphalt = mean_of(Material::Asphalt).unwrap();
            if let Some(paint) = mean_of(Material::LaneMarking) {
                assert!(paint > 2.0 * asphalt, "{paint} vs {asphalt}");
            }
        }
    }

    #[test]
    fn image_reads_as_a_street() {
        let f = generate(&SyntheticConfig::small_demo(), 3).unwrap();
        let (w, h) = (f.width, f.height);
        let share = |rows: std::ops::Range<usize>, pred: &dyn Fn(u32) -> bool| {
            let ids: Vec<u32> =
                rows.flat_map(|y| f.object_ids[y * w..(y + 1) * w].to_vec()).collect();
            ids.iter().filter(|&&id| pred(id)).count() as f64 / ids.len() as f64
        };
        // Bottom rows: mostly road; top rows: sky and upright things, hardly any road.
        assert!(share(h - h / 10..h, &|id| id == ROAD_ID) > 0.5);
        assert!(share(0..h / 10, &|id| id == ROAD_ID) < 0.05);
        let kinds: std::collections::BTreeSet<_> =
            f.object_ids.iter().map(|&id| format!("{:?}", f.objects[id as usize])).collect();
        assert!(kinds.len() >= 5, "{kinds:?}");
    }

    type Mutation = Box<dyn Fn(&mut SyntheticConfig)>;

    #[test]
    fn unusual_configs_still_work() {
        let variants: Vec<(&str, Mutation)> = vec![
            (
                "one lane, no parking",
                Box::new(|c| {
                    c.scene.lanes = 1;
                    c.scene.parking_width = 0.0;
                }),
            ),
            ("four lanes", Box::new(|c| c.scene.lanes = 4)),
            (
                "flat and unlit",
                Box::new(|c| {
                    c.camera.texture_noise = 0.0;
                    c.camera.shadows = false;
                    c.camera.ambient = 1.0;
                }),
            ),
            (
                "empty street",
                Box::new(|c| {
                    c.scene.cars_per_100m = 0.0;
                    c.scene.trees_per_100m = 0.0;
                    c.scene.poles_per_100m = 0.0;
                    c.scene.signs_per_100m = 0.0;
                    c.scene.traffic_per_100m = 0.0;
                    c.scene.street_length = 20.0;
                    c.scene.vehicle_x_range = 0.0;
                }),
            ),
            (
                "beams all upwards",
                Box::new(|c| {
                    c.lidar.elevation_min_deg = 60.0;
                    c.lidar.elevation_max_deg = 80.0;
                }),
            ),
            (
                "noise-free sensor",
                Box::new(|c| {
                    c.lidar.range_noise_std = 0.0;
                    c.lidar.reflectance_noise_std = 0.0;
                    c.lidar.dropout_rate = 0.0;
                }),
            ),
            ("quarter scale", Box::new(|c| c.camera.scale = 0.25)),
        ];
        for (name, mutate) in variants {
            let mut config = small();
            mutate(&mut config);
            let f = generate(&config, 9).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(f.image_rgb.len(), 3 * f.width * f.height, "{name}");
            assert!(f.points.iter().flatten().all(|v| v.is_finite()), "{name}");
            let a = agreement(&f);
            if a.visible > 50 {
                assert!(a.same_id as f64 >= 0.95 * a.visible as f64, "{name}");
            }
            if name == "beams all upwards" {
                // Straight up over a street there is mostly sky; what returns is façade or crown.
                assert!(
                    f.point_object_ids.iter().all(|&id| !matches!(
                        f.objects[id as usize],
                        ObjectKind::Road | ObjectKind::Terrain
                    )),
                    "{name}"
                );
            }
        }
    }

    #[test]
    fn bad_config_is_an_error_not_a_panic() {
        let mut c = small();
        c.lidar.beams = 0;
        assert!(matches!(
            generate(&c, 0),
            Err(SyntheticError::InvalidConfig { field: "lidar.beams", .. })
        ));
        let mut c = small();
        c.camera.width = 0;
        assert!(matches!(
            generate(&c, 0),
            Err(SyntheticError::InvalidConfig { field: "camera.width", .. })
        ));
        let mut c = small();
        c.lidar.max_range = -1.0;
        assert!(matches!(
            generate(&c, 0),
            Err(SyntheticError::InvalidConfig { field: "lidar.max_range", .. })
        ));
        // Degenerate but valid sizes work: a 1×1 image and a single firing.
        let mut c = small();
        c.camera.width = 1;
        c.camera.height = 1;
        c.lidar.beams = 1;
        c.lidar.azimuth_steps = 1;
        let f = generate(&c, 0).unwrap();
        assert_eq!(f.image_rgb.len(), 3);
    }
}
