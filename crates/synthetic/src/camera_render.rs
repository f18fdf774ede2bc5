//! The camera image, depth and id buffers, by ray casting one ray through each pixel centre.

use cfi2p_geometry::camera::PinholeCamera;
use cfi2p_geometry::frames::{Camera, World};
use cfi2p_geometry::transform::Rigid3;
use nalgebra::{Point3, Vector3};

use super::config::CameraConfig;
use super::raycast::Ray;
use super::scene::{Material, SKY_ID, Scene};

/// Shadow rays start this far off the surface along its normal, so a surface does not shadow
/// itself through round-off (metres; far below any modelled detail).
const SHADOW_BIAS: f64 = 1e-4;
/// Smallest incidence cosine used for a pixel's footprint on a surface.
const MIN_FOOTPRINT_COS: f64 = 0.2;
/// Display gamma applied to the linear radiance.
const GAMMA: f64 = 2.2;
/// Sky colours (linear RGB) at the horizon and the zenith.
const HORIZON: [f64; 3] = [0.66, 0.74, 0.86];
const ZENITH: [f64; 3] = [0.16, 0.32, 0.70];

/// The camera's output: every buffer is row-major, `data[y·width + x]` (×3 channels for RGB).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraBuffers {
    pub rgb: Vec<u8>,
    /// Camera-frame z of the surface seen at each pixel centre, metres; `INFINITY` for sky.
    pub depth: Vec<f32>,
    pub object_ids: Vec<u32>,
    /// [`Material`] discriminants (0 = sky).
    pub material_ids: Vec<u8>,
}

/// Sky radiance in direction `dir` (scene frame, unit).
fn sky(dir: &Vector3<f64>) -> [f64; 3] {
    let e = dir.z.max(0.0).sqrt();
    [0, 1, 2].map(|c| HORIZON[c] + (ZENITH[c] - HORIZON[c]) * e)
}

/// Renders the scene seen from `camera_to_world` with `intrinsics`, pixel centres at integer
/// coordinates.
pub fn render(
    scene: &Scene,
    config: &CameraConfig,
    intrinsics: &PinholeCamera,
    width: usize,
    height: usize,
    camera_to_world: &Rigid3<Camera, World>,
) -> CameraBuffers {
    let n = width * height;
    let mut out = CameraBuffers {
        rgb: vec![0; 3 * n],
        depth: vec![f32::INFINITY; n],
        object_ids: vec![SKY_ID; n],
        material_ids: vec![Material::Sky as u8; n],
    };
    let origin = camera_to_world.transform_point(&Point3::origin());
    let rotation = camera_to_world.rotation;
    let sun = scene.sun;
    let diffuse = 1.0 - config.ambient;
    let haze_rate = std::f64::consts::LN_2 / config.haze_half_distance;
    let encode = |v: f64| (v.clamp(0.0, 1.0).powf(1.0 / GAMMA) * 255.0).round() as u8;
    for y in 0..height {
        for x in 0..width {
            let d_cam = Vector3::new(
                (x as f64 - intrinsics.cx) / intrinsics.fx,
                (y as f64 - intrinsics.cy) / intrinsics.fy,
                1.0,
            );
            let ray = Ray::new(origin, rotation * d_cam);
            let i = y * width + x;
            let colour = match scene.trace(&ray, 0.0, f64::INFINITY) {
                None => sky(&ray.dir),
                Some(hit) => {
                    // Metres one pixel spans on the surface, growing with slant (capped: a
                    // grazing view only needs "much larger than any detail").
                    let slant = (-hit.normal.dot(&ray.dir)).max(MIN_FOOTPRINT_COS);
                    let footprint = hit.t / (intrinsics.fx.min(intrinsics.fy) * slant);
                    let surface = scene.surface(&hit, config.texture_noise, footprint);
                    out.depth[i] = (hit.t / d_cam.norm()) as f32;
                    out.object_ids[i] = hit.object_id;
                    out.material_ids[i] = surface.material as u8;
                    let n = hit.normal;
                    let cos_sun = n.dot(&sun).max(0.0);
                    let lit = cos_sun > 0.0
                        && !(config.shadows
                            && scene.occluded(
                                &Ray::new(hit.point + n * SHADOW_BIAS, sun),
                                0.0,
                                f64::INFINITY,
                            ));
                    // Sky light comes mostly from above: up-facing surfaces get the full ambient.
                    let light = config.ambient * (0.75 + 0.25 * n.z)
                        + if lit { diffuse * cos_sun } else { 0.0 };
                    let mirror = ray.dir - n * (2.0 * ray.dir.dot(&n));
                    let reflected = sky(&mirror);
                    let haze = 1.0 - (-haze_rate * hit.t).exp();
                    [0, 1, 2].map(|c| {
                        let lit = surface.albedo[c] * light * (1.0 - surface.specular)
                            + surface.specular * reflected[c];
                        lit + (HORIZON[c] - lit) * haze
                    })
                }
            };
            for c in 0..3 {
                out.rgb[3 * i + c] = encode(colour[c]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::config::SceneConfig;
    use super::super::scene::{ROAD_ID, stream_rng};
    use super::*;
    use cfi2p_geometry::transform::rotation_x;
    use nalgebra::{Rotation3, Vector3};

    /// A camera 1.65 m above the road centre looking along +x (camera z = scene x, camera
    /// x = scene −y, camera y = scene −z).
    fn forward_camera() -> Rigid3<Camera, World> {
        let r = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(
            0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
        ));
        Rigid3::new(r * rotation_x(0.0), Vector3::new(0.0, 0.0, 1.65))
    }

    #[test]
    fn road_depth_matches_the_ground_plane() {
        let scene = Scene::generate(
            &SceneConfig::default(),
            &mut stream_rng(11, 1),
            11,
            [40.0, 40.0],
            [0.0, 0.0],
        );
        let k = PinholeCamera::new(100.0, 100.0, 64.0, 20.0);
        let (w, h) = (128, 40);
        let out = render(&scene, &CameraConfig::default(), &k, w, h, &forward_camera());
        assert_eq!(out.rgb.len(), 3 * w * h);
        // Bottom-centre pixel: on the road; camera-frame z of the plane z = 0 through row y is
        // fy·h / (y − cy).
        let y = h - 1;
        let i = y * w + w / 2;
        assert_eq!(out.object_ids[i], ROAD_ID);
        let expected = 100.0 * 1.65 / (y as f64 - 20.0);
        // f32 storage of a ~8.7 m depth.
        assert!(
            (f64::from(out.depth[i]) - expected).abs() < 1e-5,
            "{} vs {expected}",
            out.depth[i]
        );
        // The row through the principal point looks at the horizon: sky or something upright,
        // never the road.
        assert!((0..w).all(|x| out.object_ids[20 * w + x] != ROAD_ID));
        // Sky pixels have infinite depth and sky colour (blue channel brightest).
        for i in 0..w * h {
            assert_eq!(out.object_ids[i] == SKY_ID, out.depth[i].is_infinite());
            if out.object_ids[i] == SKY_ID {
                assert!(out.rgb[3 * i + 2] >= out.rgb[3 * i]);
            }
        }
    }
}
