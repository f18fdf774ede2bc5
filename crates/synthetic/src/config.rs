//! Configuration of the synthetic street-scene generator, with KITTI-like defaults.
//!
//! Every section has `#[serde(default)]`, so a TOML file only names what it changes, and
//! `deny_unknown_fields`, so a misspelt key is an error instead of a silently ignored setting.

use cfi2p_geometry::frames::{Camera, Lidar};
use cfi2p_geometry::transform::Rigid3;
use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::SyntheticError;

/// KITTI P2 (seq 04–12) focal length in pixels, at full resolution.
pub const KITTI_FOCAL: f64 = 707.0912;
/// KITTI P2 principal point column, at full resolution.
pub const KITTI_CX: f64 = 601.8873;
/// KITTI P2 principal point row, at full resolution.
pub const KITTI_CY: f64 = 183.1104;

/// KITTI Odometry `Tr` (Velodyne → rectified cam0), identical in `calib.txt` of seq 04 and 09,
/// row-major `[R | t]`.
pub const KITTI_TR: [f64; 12] = [
    -1.857739385241e-03,
    -9.999659513510e-01,
    -8.039975204516e-03,
    -4.784029760483e-03,
    -6.481465826011e-03,
    8.051860151134e-03,
    -9.999466081774e-01,
    -7.337429464231e-02,
    9.999773098287e-01,
    -1.805528627661e-03,
    -6.496203536139e-03,
    -3.339968064433e-01,
];

/// The cam0 → cam2 translation of KITTI seq 04's `P2` (`K·[I | t] = P2`, spec §1.2), in metres.
pub const KITTI_P2_OFFSET: [f64; 3] = [
    (4.688783e+01 - KITTI_CX * 6.203223e-03) / KITTI_FOCAL,
    (1.178601e-01 - KITTI_CY * 6.203223e-03) / KITTI_FOCAL,
    6.203223e-03,
];

/// Largest image side and other size caps: far above any sensible frame, low enough that a
/// typo cannot ask for terabytes (which would abort, not return an error).
const MAX_IMAGE_SIDE: usize = 16_384;
const MAX_BEAMS: usize = 1_024;
const MAX_AZIMUTH_STEPS: usize = 65_536;
const MAX_STREET_LENGTH: f64 = 10_000.0;
const MAX_DENSITY_PER_100M: f64 = 1_000.0;

/// `P_Tr = P2(4×4)·Tr` of KITTI seq 04: Velodyne (x forward, y left, z up) → camera 2 (x right,
/// y down, z forward). The camera centre sits ≈ 0.33 m ahead of, 0.06 m left of and 0.075 m
/// below the LiDAR, as on the KITTI car.
pub fn kitti_lidar_to_camera() -> Rigid3<Lidar, Camera> {
    let r = &KITTI_TR;
    let m = Matrix3::new(r[0], r[1], r[2], r[4], r[5], r[6], r[8], r[9], r[10]);
    let o = KITTI_P2_OFFSET;
    let translation = Vector3::new(r[3] + o[0], r[7] + o[1], r[11] + o[2]);
    // `Tr` is orthonormal only to its printed digits; `from_parts` re-orthonormalises it (polar
    // decomposition). It cannot fail on these constants (a test checks), but a fallback beats a
    // panic in a `Default`.
    Rigid3::from_parts(&m, &translation)
        .unwrap_or_else(|_| Rigid3::new(Rotation3::from_matrix(&m), translation))
}

/// Everything the generator needs. [`SyntheticConfig::default`] is a KITTI-sized frame;
/// [`SyntheticConfig::small_demo`] a 512×160, 32-beam frame for fast CPU training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SyntheticConfig {
    pub camera: CameraConfig,
    pub lidar: LidarConfig,
    pub scene: SceneConfig,
    /// Velodyne → camera extrinsic. Default: KITTI seq 04 `P2·Tr` ([`kitti_lidar_to_camera`]).
    pub lidar_to_camera: Rigid3<Lidar, Camera>,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        Self {
            camera: CameraConfig::default(),
            lidar: LidarConfig::default(),
            scene: SceneConfig::default(),
            lidar_to_camera: kitti_lidar_to_camera(),
        }
    }
}

/// Pinhole camera and shading. The rendered image is `round(width·scale) × round(height·scale)`
/// (half to even) with intrinsics `scale·K`, the reference's ×0.5 convention (spec §1.4 step 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Image width in pixels before `scale`.
    pub width: usize,
    /// Image height in pixels before `scale`.
    pub height: usize,
    /// Horizontal focal length in pixels before `scale`.
    pub fx: f64,
    /// Vertical focal length in pixels before `scale`.
    pub fy: f64,
    /// Principal point column in pixels before `scale` (pixel centres at integers).
    pub cx: f64,
    /// Principal point row in pixels before `scale`.
    pub cy: f64,
    /// Multiplies the image size and all of `K`.
    pub scale: f64,
    /// Ambient light as a fraction of full sun, in [0, 1].
    pub ambient: f64,
    /// Sun elevation range in degrees above the horizon; the sun's azimuth is drawn from the seed.
    pub sun_elevation_deg: [f64; 2],
    /// Cast shadow rays towards the sun (about doubles the camera's cost).
    pub shadows: bool,
    /// Amplitude of the procedural texture noise on albedo, in [0, 1] (0 = flat colours).
    pub texture_noise: f64,
    /// Distance in metres over which colours fade halfway to the horizon haze.
    pub haze_half_distance: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width: 1226,
            height: 370,
            fx: KITTI_FOCAL,
            fy: KITTI_FOCAL,
            cx: KITTI_CX,
            cy: KITTI_CY,
            scale: 1.0,
            ambient: 0.35,
            sun_elevation_deg: [25.0, 65.0],
            shadows: true,
            texture_noise: 0.15,
            haze_half_distance: 300.0,
        }
    }
}

/// A spinning multi-beam LiDAR (KITTI's Velodyne HDL-64E by default), in the LiDAR frame:
/// x forward, y left, z up, origin at the sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    /// Number of beams, spread evenly over `[elevation_min_deg, elevation_max_deg]`.
    pub beams: usize,
    /// Firings per revolution (360°).
    pub azimuth_steps: usize,
    /// Elevation of the top beam in degrees (positive up).
    pub elevation_max_deg: f64,
    /// Elevation of the bottom beam in degrees.
    pub elevation_min_deg: f64,
    /// Returns further than this (after noise) are lost, metres.
    pub max_range: f64,
    /// Returns nearer than this are lost (the sensor's blind zone), metres.
    pub min_range: f64,
    /// Gaussian range noise σ, metres.
    pub range_noise_std: f64,
    /// Gaussian reflectance noise σ (reflectance is in [0, 1]).
    pub reflectance_noise_std: f64,
    /// Probability that any return is lost, on top of the material and grazing-angle losses.
    pub dropout_rate: f64,
    /// Incidence angle (from the surface normal) in degrees beyond which returns start to drop,
    /// reaching certain loss at 90°.
    pub grazing_angle_deg: f64,
    /// Height of the LiDAR above the road, metres (KITTI: 1.73 m).
    pub mount_height: f64,
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            beams: 64,
            azimuth_steps: 2000,
            elevation_max_deg: 2.0,
            elevation_min_deg: -24.9,
            max_range: 80.0,
            min_range: 2.5,
            range_noise_std: 0.02,
            reflectance_noise_std: 0.02,
            dropout_rate: 0.02,
            grazing_angle_deg: 84.0,
            mount_height: 1.73,
        }
    }
}

/// The procedural street: a straight road along the scene's x axis with sidewalks, buildings
/// on both sides and street furniture; every length in metres, densities per 100 m of street
/// and side.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SceneConfig {
    /// Length of the populated street, centred on the origin.
    pub street_length: f64,
    /// Driving lanes (the vehicle drives in one of the right-hand ones).
    pub lanes: usize,
    /// Width of one driving lane.
    pub lane_width: f64,
    /// Parking strip on each side of the carriageway (0 = none; cars then stand on it anyway).
    pub parking_width: f64,
    /// Sidewalk width range (drawn per side).
    pub sidewalk_width: [f64; 2],
    /// Curb height (sidewalk top above the road).
    pub curb_height: f64,
    /// Building front setback behind the sidewalk, range.
    pub building_setback: [f64; 2],
    /// Building frontage range (along the street).
    pub building_width: [f64; 2],
    /// Building depth range (away from the street).
    pub building_depth: [f64; 2],
    /// Building height range, rounded to whole floors of 2.9–3.6 m.
    pub building_height: [f64; 2],
    /// Probability of a gap (alley) after each building.
    pub building_gap_probability: f64,
    /// Parked cars per 100 m and side.
    pub cars_per_100m: f64,
    /// Trees per 100 m and side.
    pub trees_per_100m: f64,
    /// Street lights per 100 m and side.
    pub poles_per_100m: f64,
    /// Traffic signs per 100 m and side.
    pub signs_per_100m: f64,
    /// Cross streets (junctions) per 100 m of street, at least a 40 m block apart.
    pub cross_streets_per_100m: f64,
    /// Cars in the driving lanes per 100 m (all lanes together), kept clear of the vehicle.
    pub traffic_per_100m: f64,
    /// The vehicle's position along the street is drawn from `[-r, r]`.
    pub vehicle_x_range: f64,
    /// Lateral jitter of the vehicle about its lane centre, ±metres.
    pub vehicle_lateral_jitter: f64,
    /// Yaw jitter about the street direction, ±degrees.
    pub vehicle_yaw_deg: f64,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            street_length: 260.0,
            lanes: 2,
            lane_width: 3.5,
            parking_width: 2.3,
            sidewalk_width: [2.5, 5.0],
            curb_height: 0.15,
            building_setback: [0.0, 3.0],
            building_width: [8.0, 24.0],
            building_depth: [8.0, 16.0],
            building_height: [6.0, 24.0],
            building_gap_probability: 0.3,
            cars_per_100m: 9.0,
            trees_per_100m: 6.0,
            poles_per_100m: 3.5,
            signs_per_100m: 2.0,
            cross_streets_per_100m: 0.5,
            traffic_per_100m: 3.0,
            vehicle_x_range: 30.0,
            vehicle_lateral_jitter: 0.3,
            vehicle_yaw_deg: 6.0,
        }
    }
}

impl SyntheticConfig {
    /// A small frame for CPU demos: the network's 512×160 crop of a ×0.5 KITTI image (K =
    /// 0.5·K_KITTI shifted by the centre crop (50, 12), spec §1.4 steps 5–6), 32 beams and
    /// 1024 firings a turn.
    pub fn small_demo() -> Self {
        Self {
            camera: CameraConfig {
                width: 512,
                height: 160,
                fx: 0.5 * KITTI_FOCAL,
                fy: 0.5 * KITTI_FOCAL,
                cx: 0.5 * KITTI_CX - 50.0,
                cy: 0.5 * KITTI_CY - 12.0,
                ..CameraConfig::default()
            },
            lidar: LidarConfig { beams: 32, azimuth_steps: 1024, ..LidarConfig::default() },
            ..Self::default()
        }
    }

    /// Output image size after `camera.scale`, rounded half to even.
    pub fn image_size(&self) -> (usize, usize) {
        let c = &self.camera;
        cfi2p_geometry::camera::scaled_size(c.width, c.height, c.scale)
    }

    /// Intrinsics of the output image: `scale·K`.
    pub fn intrinsics(&self) -> cfi2p_geometry::camera::PinholeCamera {
        let c = &self.camera;
        cfi2p_geometry::camera::PinholeCamera::new(c.fx, c.fy, c.cx, c.cy).scaled(c.scale)
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), SyntheticError> {
        let c = &self.camera;
        count("camera.width", c.width, 1, MAX_IMAGE_SIDE)?;
        count("camera.height", c.height, 1, MAX_IMAGE_SIDE)?;
        positive("camera.fx", c.fx)?;
        positive("camera.fy", c.fy)?;
        finite("camera.cx", c.cx)?;
        finite("camera.cy", c.cy)?;
        positive("camera.scale", c.scale)?;
        let (w, h) = self.image_size();
        if w == 0 || h == 0 || w > MAX_IMAGE_SIDE || h > MAX_IMAGE_SIDE {
            return Err(invalid(
                "camera.scale",
                format!("gives a {w}×{h} image (each side must be 1..={MAX_IMAGE_SIDE})"),
            ));
        }
        unit("camera.ambient", c.ambient)?;
        range("camera.sun_elevation_deg", c.sun_elevation_deg, 0.0, 90.0)?;
        if !(c.sun_elevation_deg[0] > 0.0) {
            return Err(invalid("camera.sun_elevation_deg", "must be above the horizon (> 0)"));
        }
        unit("camera.texture_noise", c.texture_noise)?;
        positive("camera.haze_half_distance", c.haze_half_distance)?;

        let l = &self.lidar;
        count("lidar.beams", l.beams, 1, MAX_BEAMS)?;
        count("lidar.azimuth_steps", l.azimuth_steps, 1, MAX_AZIMUTH_STEPS)?;
        range("lidar.elevation", [l.elevation_min_deg, l.elevation_max_deg], -89.0, 89.0)
            .map_err(|e| rename(e, "lidar.elevation_min_deg / elevation_max_deg"))?;
        positive("lidar.max_range", l.max_range)?;
        non_negative("lidar.min_range", l.min_range)?;
        if !(l.min_range < l.max_range) {
            return Err(invalid("lidar.min_range", "must be below lidar.max_range"));
        }
        non_negative("lidar.range_noise_std", l.range_noise_std)?;
        non_negative("lidar.reflectance_noise_std", l.reflectance_noise_std)?;
        unit("lidar.dropout_rate", l.dropout_rate)?;
        if !(l.grazing_angle_deg > 0.0 && l.grazing_angle_deg <= 90.0) {
            return Err(invalid("lidar.grazing_angle_deg", "must be in (0, 90]"));
        }
        positive("lidar.mount_height", l.mount_height)?;

        let s = &self.scene;
        positive("scene.street_length", s.street_length)?;
        if s.street_length > MAX_STREET_LENGTH {
            return Err(invalid("scene.street_length", format!("must be ≤ {MAX_STREET_LENGTH}")));
        }
        count("scene.lanes", s.lanes, 1, 16)?;
        positive("scene.lane_width", s.lane_width)?;
        non_negative("scene.parking_width", s.parking_width)?;
        positive_range("scene.sidewalk_width", s.sidewalk_width)?;
        positive("scene.curb_height", s.curb_height)?;
        if s.curb_height >= l.mount_height {
            return Err(invalid("scene.curb_height", "must be below lidar.mount_height"));
        }
        range("scene.building_setback", s.building_setback, 0.0, f64::MAX)?;
        positive_range("scene.building_width", s.building_width)?;
        positive_range("scene.building_depth", s.building_depth)?;
        positive_range("scene.building_height", s.building_height)?;
        unit("scene.building_gap_probability", s.building_gap_probability)?;
        for (field, v) in [
            ("scene.cars_per_100m", s.cars_per_100m),
            ("scene.trees_per_100m", s.trees_per_100m),
            ("scene.poles_per_100m", s.poles_per_100m),
            ("scene.signs_per_100m", s.signs_per_100m),
            ("scene.traffic_per_100m", s.traffic_per_100m),
            ("scene.cross_streets_per_100m", s.cross_streets_per_100m),
        ] {
            non_negative(field, v)?;
            if v > MAX_DENSITY_PER_100M {
                return Err(invalid(field, format!("must be ≤ {MAX_DENSITY_PER_100M}")));
            }
        }
        non_negative("scene.vehicle_x_range", s.vehicle_x_range)?;
        if s.vehicle_x_range > 0.5 * s.street_length {
            return Err(invalid("scene.vehicle_x_range", "must be ≤ half of scene.street_length"));
        }
        non_negative("scene.vehicle_lateral_jitter", s.vehicle_lateral_jitter)?;
        if !(s.vehicle_yaw_deg >= 0.0 && s.vehicle_yaw_deg < 90.0) {
            return Err(invalid("scene.vehicle_yaw_deg", "must be in [0, 90)"));
        }
        Ok(())
    }
}

fn invalid(field: &'static str, reason: impl Into<String>) -> SyntheticError {
    SyntheticError::InvalidConfig { field, reason: reason.into() }
}

fn rename(e: SyntheticError, field: &'static str) -> SyntheticError {
    match e {
        SyntheticError::InvalidConfig { reason, .. } => {
            SyntheticError::InvalidConfig { field, reason }
        }
    }
}

fn count(field: &'static str, v: usize, lo: usize, hi: usize) -> Result<(), SyntheticError> {
    if v < lo || v > hi {
        return Err(invalid(field, format!("is {v}, must be in {lo}..={hi}")));
    }
    Ok(())
}

fn finite(field: &'static str, v: f64) -> Result<(), SyntheticError> {
    if !v.is_finite() {
        return Err(invalid(field, format!("is {v}, must be finite")));
    }
    Ok(())
}

fn positive(field: &'static str, v: f64) -> Result<(), SyntheticError> {
    if !(v > 0.0 && v.is_finite()) {
        return Err(invalid(field, format!("is {v}, must be positive and finite")));
    }
    Ok(())
}

fn non_negative(field: &'static str, v: f64) -> Result<(), SyntheticError> {
    if !(v >= 0.0 && v.is_finite()) {
        return Err(invalid(field, format!("is {v}, must be non-negative and finite")));
    }
    Ok(())
}

fn unit(field: &'static str, v: f64) -> Result<(), SyntheticError> {
    if !(0.0..=1.0).contains(&v) {
        return Err(invalid(field, format!("is {v}, must be in [0, 1]")));
    }
    Ok(())
}

/// `[min, max]` with `lo ≤ min ≤ max ≤ hi`, all finite.
fn range(field: &'static str, v: [f64; 2], lo: f64, hi: f64) -> Result<(), SyntheticError> {
    let [a, b] = v;
    if !(a.is_finite() && b.is_finite() && lo <= a && a <= b && b <= hi) {
        return Err(invalid(
            field,
            format!("is [{a}, {b}], must be finite with {lo} ≤ min ≤ max ≤ {hi}"),
        ));
    }
    Ok(())
}

fn positive_range(field: &'static str, v: [f64; 2]) -> Result<(), SyntheticError> {
    range(field, v, 0.0, f64::MAX)?;
    if !(v[0] > 0.0) {
        return Err(invalid(field, format!("is [{}, {}], min must be positive", v[0], v[1])));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn field_of(config: &SyntheticConfig) -> &'static str {
        match config.validate() {
            Err(SyntheticError::InvalidConfig { field, .. }) => field,
            Ok(()) => "<accepted>",
        }
    }

    #[test]
    fn defaults_are_valid_and_kitti_like() {
        let config = SyntheticConfig::default();
        config.validate().unwrap();
        SyntheticConfig::small_demo().validate().unwrap();
        assert_eq!(config.image_size(), (1226, 370));
        assert_eq!(SyntheticConfig::small_demo().image_size(), (512, 160));
        let mut half = config.clone();
        half.camera.scale = 0.5;
        assert_eq!(half.image_size(), (613, 185));
        assert_eq!(half.intrinsics().fx, 0.5 * KITTI_FOCAL);
    }

    #[test]
    fn kitti_extrinsic_matches_tr_and_p2() {
        let t = kitti_lidar_to_camera();
        let r = &KITTI_TR;
        let m3 = Matrix3::new(r[0], r[1], r[2], r[4], r[5], r[6], r[8], r[9], r[10]);
        assert!(Rigid3::<Lidar, Camera>::from_parts(&m3, &t.translation).is_ok());
        let m = m3;
        let before = (m.transpose() * m - Matrix3::identity()).amax();
        // Re-orthonormalisation moves `Tr`'s printed entries by about their error.
        assert!(
            (t.rotation.matrix() - m).amax() < 10.0 * before.max(1e-12),
            "{before:e} {}",
            (t.rotation.matrix() - m).amax()
        );
        // Known seq 04 P_Tr translation (Tr.t + t(P2), spec §1.2 gives t(P2) ≈ (0.061, −0.0014, 0.0062)).
        let expected = Vector3::new(0.056246, -0.074814, -0.327794);
        assert!((t.translation - expected).amax() < 1e-5, "{}", t.translation);
        // The camera centre in the LiDAR frame: ahead, slightly left, slightly below.
        let c = t.inverse().transform_point(&Point3::origin());
        assert!((0.30..0.35).contains(&c.x) && (0.0..0.1).contains(&c.y), "{c}");
        assert!((-0.1..-0.05).contains(&c.z), "{c}");
        // LiDAR forward is camera forward, LiDAR up is camera up (−y).
        assert!(t.transform_vector(&Vector3::x()).z > 0.999);
        assert!(t.transform_vector(&Vector3::z()).y < -0.999);
    }

    type Mutation = Box<dyn Fn(&mut SyntheticConfig)>;

    #[test]
    fn validation_names_the_bad_field() {
        let cases: Vec<(&str, Mutation)> = vec![
            ("camera.width", Box::new(|c| c.camera.width = 0)),
            ("camera.height", Box::new(|c| c.camera.height = 0)),
            ("camera.fx", Box::new(|c| c.camera.fx = -1.0)),
            ("camera.cy", Box::new(|c| c.camera.cy = f64::NAN)),
            ("camera.scale", Box::new(|c| c.camera.scale = 1e-6)),
            ("camera.ambient", Box::new(|c| c.camera.ambient = 1.5)),
            ("camera.sun_elevation_deg", Box::new(|c| c.camera.sun_elevation_deg = [0.0, 10.0])),
            ("lidar.beams", Box::new(|c| c.lidar.beams = 0)),
            ("lidar.azimuth_steps", Box::new(|c| c.lidar.azimuth_steps = 0)),
            ("lidar.max_range", Box::new(|c| c.lidar.max_range = 0.0)),
            ("lidar.max_range", Box::new(|c| c.lidar.max_range = f64::INFINITY)),
            ("lidar.min_range", Box::new(|c| c.lidar.min_range = 100.0)),
            (
                "lidar.elevation_min_deg / elevation_max_deg",
                Box::new(|c| c.lidar.elevation_min_deg = 5.0),
            ),
            ("lidar.dropout_rate", Box::new(|c| c.lidar.dropout_rate = -0.1)),
            ("lidar.range_noise_std", Box::new(|c| c.lidar.range_noise_std = f64::NAN)),
            ("scene.street_length", Box::new(|c| c.scene.street_length = 0.0)),
            ("scene.lanes", Box::new(|c| c.scene.lanes = 0)),
            ("scene.building_height", Box::new(|c| c.scene.building_height = [10.0, 5.0])),
            ("scene.cars_per_100m", Box::new(|c| c.scene.cars_per_100m = -1.0)),
            ("scene.vehicle_x_range", Box::new(|c| c.scene.vehicle_x_range = 1e4)),
        ];
        for (expected, mutate) in cases {
            let mut config = SyntheticConfig::default();
            mutate(&mut config);
            assert_eq!(field_of(&config), expected);
            let message = config.validate().unwrap_err().to_string();
            assert!(message.contains(expected), "{message}");
        }
    }

    #[test]
    fn toml_round_trip_and_unknown_keys() {
        let config = SyntheticConfig::small_demo();
        let text = toml::to_string(&config).unwrap();
        let back: SyntheticConfig = toml::from_str(&text).unwrap();
        // The extrinsic goes through decimal text; everything else is exact.
        assert!(
            (back.lidar_to_camera.to_matrix4() - config.lidar_to_camera.to_matrix4()).amax()
                < 1e-15
        );
        let mut back_fixed = back.clone();
        back_fixed.lidar_to_camera = config.lidar_to_camera;
        assert_eq!(back_fixed, config);

        // Partial files fill in the defaults.
        let partial: SyntheticConfig = toml::from_str("[lidar]\nbeams = 16\n").unwrap();
        assert_eq!(partial.lidar.beams, 16);
        assert_eq!(partial.camera, CameraConfig::default());

        for bad in ["[lidar]\nbeamz = 16\n", "colour = 1\n", "[scene]\nstreet = 3.0\n"] {
            assert!(toml::from_str::<SyntheticConfig>(bad).is_err(), "{bad}");
        }
    }
}
