//! A spinning multi-beam LiDAR: one ray per (azimuth step, beam), range noise, reflectance per
//! material, dropouts at grazing incidence, on glass and foliage, and into the sky.

use cfi2p_geometry::frames::{Lidar, World};
use cfi2p_geometry::transform::Rigid3;
use nalgebra::{Point3, Vector3};
use rand::RngExt;
use rand_pcg::Pcg64;

use super::config::LidarConfig;
use super::raycast::Ray;
use super::scene::Scene;

/// How far past `max_range` a surface is still traced, in noise σ: a surface just beyond the
/// range can come back inside it with noise, and one just inside can leave it.
const RANGE_MARGIN_SIGMAS: f64 = 5.0;
/// Reflectance at grazing incidence relative to normal incidence (Lambertian-like falloff,
/// softened as real sensors' calibrated intensities are).
const GRAZING_REFLECTANCE: f64 = 0.5;

/// The scan, in firing order (azimuth-major, top beam first), in the LiDAR frame (x forward,
/// y left, z up), metres.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    pub points: Vec<[f32; 3]>,
    /// In [0, 1].
    pub reflectance: Vec<f32>,
    pub object_ids: Vec<u32>,
    pub material_ids: Vec<u8>,
}

/// A standard normal draw (Box–Muller; rand without rand_distr).
fn gaussian(rng: &mut Pcg64) -> f64 {
    // 1 − u ∈ (0, 1], so the logarithm is finite.
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Beam elevations in radians, top first, evenly spaced.
pub fn beam_elevations(config: &LidarConfig) -> Vec<f64> {
    let (hi, lo) = (config.elevation_max_deg, config.elevation_min_deg);
    let n = config.beams;
    (0..n)
        .map(|b| if n == 1 { 0.5 * (hi + lo) } else { hi - (hi - lo) * b as f64 / (n - 1) as f64 })
        .map(f64::to_radians)
        .collect()
}

/// Simulates one revolution from `lidar_to_world`.
pub fn scan(
    scene: &Scene,
    config: &LidarConfig,
    lidar_to_world: &Rigid3<Lidar, World>,
    rng: &mut Pcg64,
) -> Scan {
    let elevations = beam_elevations(config);
    let capacity = config.beams * config.azimuth_steps;
    let mut out = Scan {
        points: Vec::with_capacity(capacity),
        reflectance: Vec::with_capacity(capacity),
        object_ids: Vec::with_capacity(capacity),
        material_ids: Vec::with_capacity(capacity),
    };
    let origin = lidar_to_world.transform_point(&Point3::origin());
    let rotation = lidar_to_world.rotation;
    let trace_limit = config.max_range + RANGE_MARGIN_SIGMAS * config.range_noise_std;
    let grazing = config.grazing_angle_deg.to_radians();
    let (cos_el, sin_el): (Vec<f64>, Vec<f64>) =
        elevations.iter().map(|e| (e.cos(), e.sin())).unzip();
    for step in 0..config.azimuth_steps {
        let azimuth = -std::f64::consts::PI
            + std::f64::consts::TAU * (step as f64 + 0.5) / config.azimuth_steps as f64;
        let (sin_az, cos_az) = azimuth.sin_cos();
        for b in 0..elevations.len() {
            let dir = Vector3::new(cos_el[b] * cos_az, cos_el[b] * sin_az, sin_el[b]);
            let ray = Ray::new(origin, rotation * dir);
            // No return from the sky or beyond the range.
            let Some(hit) = scene.trace(&ray, 0.0, trace_limit) else { continue };
            let range = hit.t + config.range_noise_std * gaussian(rng);
            if !(range >= config.min_range && range <= config.max_range) {
                continue;
            }
            let surface = scene.surface(&hit, 0.0, 0.0);
            let cos_inc = (-hit.normal.dot(&ray.dir)).clamp(0.0, 1.0);
            let incidence = cos_inc.acos();
            let grazing_loss = if incidence > grazing {
                ((incidence - grazing) / (std::f64::consts::FRAC_PI_2 - grazing).max(f64::EPSILON))
                    .min(1.0)
            } else {
                0.0
            };
            let keep = (1.0 - config.dropout_rate)
                * (1.0 - surface.material.dropout())
                * (1.0 - grazing_loss);
            if rng.random::<f64>() >= keep {
                continue;
            }
            let falloff = GRAZING_REFLECTANCE + (1.0 - GRAZING_REFLECTANCE) * cos_inc;
            let reflectance = (surface.reflectance * falloff
                + config.reflectance_noise_std * gaussian(rng))
            .clamp(0.0, 1.0);
            let p = dir * range;
            out.points.push([p.x as f32, p.y as f32, p.z as f32]);
            out.reflectance.push(reflectance as f32);
            out.object_ids.push(hit.object_id);
            out.material_ids.push(surface.material as u8);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::config::SceneConfig;
    use super::super::scene::{ROAD_ID, stream_rng};
    use super::*;

    #[test]
    fn elevations_span_the_field() {
        let config = LidarConfig::default();
        let e = beam_elevations(&config);
        assert_eq!(e.len(), 64);
        assert!(
            (e[0].to_degrees() - 2.0).abs() < 1e-12 && (e[63].to_degrees() + 24.9).abs() < 1e-12
        );
        let one = LidarConfig { beams: 1, ..config };
        assert!((beam_elevations(&one)[0].to_degrees() + 11.45).abs() < 1e-12);
    }

    #[test]
    fn ground_rings_sit_at_the_mount_height() {
        // On a street with nothing but road, every return of the lowest beam is road at
        // z = −mount_height in the LiDAR frame, at horizontal distance h / tan(24.9°).
        let scene_config = SceneConfig {
            cars_per_100m: 0.0,
            trees_per_100m: 0.0,
            poles_per_100m: 0.0,
            signs_per_100m: 0.0,
            traffic_per_100m: 0.0,
            building_height: [1.0, 1.0],
            building_setback: [30.0, 30.0],
            ..SceneConfig::default()
        };
        let scene =
            Scene::generate(&scene_config, &mut stream_rng(2, 1), 2, [40.0, 40.0], [0.0, -1.75]);
        let config = LidarConfig {
            beams: 1,
            elevation_max_deg: -24.9,
            elevation_min_deg: -24.9,
            range_noise_std: 0.0,
            dropout_rate: 0.0,
            ..LidarConfig::default()
        };
        let pose = Rigid3::new(
            nalgebra::Rotation3::identity(),
            Vector3::new(0.0, -1.75, config.mount_height),
        );
        let s = scan(&scene, &config, &pose, &mut stream_rng(2, 3));
        assert_eq!(s.points.len(), config.azimuth_steps);
        let expected = config.mount_height / 24.9_f64.to_radians().tan();
        for (p, id) in s.points.iter().zip(&s.object_ids) {
            assert_eq!(*id, ROAD_ID);
            // f32 storage at a few metres.
            assert!((f64::from(p[2]) + config.mount_height).abs() < 1e-5, "{p:?}");
            assert!((f64::from(p[0]).hypot(f64::from(p[1])) - expected).abs() < 1e-5);
        }
        // Reflectance of asphalt at this incidence, with noise, stays near its base.
        let mean =
            s.reflectance.iter().map(|&r| f64::from(r)).sum::<f64>() / s.reflectance.len() as f64;
        assert!((0.05..0.15).contains(&mean), "{mean}");
    }

    #[test]
    fn gaussian_has_unit_variance() {
        let mut rng = stream_rng(4, 4);
        let draws: Vec<f64> = (0..20_000).map(|_| gaussian(&mut rng)).collect();
        let mean = draws.iter().sum::<f64>() / draws.len() as f64;
        let var = draws.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / draws.len() as f64;
        // 20k draws: the standard errors are ≈ 0.007 (mean) and ≈ 0.01 (variance).
        assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.05, "{mean} {var}");
    }
}
