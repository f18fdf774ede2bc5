//! The two rows every evaluation reports beside the model, on the same pairs, thresholds and
//! PnP settings: the **no-motion** pose (the identity in the frame the model's pose is estimated
//! in: doing nothing) and the **oracle** (PnP on ground-truth correspondences, as many per pair
//! as the model hands to PnP and quantised to the same 1/4-scale pixel grid: the ceiling the
//! grid and the camera allow). A model that does not beat the first has not learned to
//! register; the second says how much is left.

use cfi2p_data::Sample;
use cfi2p_geometry::Rigid3;
use cfi2p_geometry::camera::PinholeCamera;
use cfi2p_geometry::frames::{Camera, Perturbed};
use cfi2p_geometry::metrics::{PoseErrors, pose_errors};
use cfi2p_geometry::pnp::PnpError;
use cfi2p_geometry::pnp::RansacParams;
use cfi2p_geometry::pnp::ransac::solve_pnp_ransac_f32;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

/// The pose errors of the no-motion pose: the perturbed cloud taken as already aligned.
pub fn no_motion(gt_pose: &Rigid3<Perturbed, Camera>) -> PoseErrors {
    pose_errors(&Rigid3::identity(), gt_pose)
}

/// The size of one pair's perturbation, as `pairs.csv` reports it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PerturbationSize {
    /// The drawn yaw (rotation about the camera's vertical axis), wrapped to (−180°, 180°].
    pub yaw_deg: f64,
    /// The length of the drawn translation, metres.
    pub translation_m: f64,
}

impl PerturbationSize {
    /// Of a sample's drawn perturbation.
    pub fn of(sample: &Sample) -> Self {
        let [tx, ty, tz, _, yaw, _] = sample.perturbation.draws;
        let mut deg = yaw.to_degrees().rem_euclid(360.0);
        if deg > 180.0 {
            deg -= 360.0;
        }
        Self { yaw_deg: deg, translation_m: (tx * tx + ty * ty + tz * tz).sqrt() }
    }
}

/// The oracle's correspondences of a sample: `count` of its in-picture points (all of them if
/// it has fewer), chosen without replacement from `seed`, each with its GT projection rounded
/// to the 1/4-scale pixel grid (the sample's `pcd_pixels`, the pixels the model predicts on).
pub fn oracle_correspondences(
    sample: &Sample,
    count: usize,
    seed: u64,
) -> (Vec<[f32; 3]>, Vec<[f32; 2]>) {
    let visible: Vec<usize> = (0..sample.num_points()).filter(|&i| sample.pcd_masks[i]).collect();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let chosen = rand::seq::index::sample(&mut rng, visible.len(), count.min(visible.len()));
    chosen
        .iter()
        .map(|k| {
            let i = visible[k];
            let [x, y] = sample.pcd_pixels[i];
            (sample.pcd_points[i], [x as f32, y as f32])
        })
        .unzip()
}

/// PnP on the oracle's correspondences of a sample ([`oracle_correspondences`]) and the pose
/// errors against the sample's GT.
///
/// # Errors
/// The solver's: fewer than 4 correspondences (a model pair with fewer gives the oracle as
/// few), or no consensus.
pub fn oracle(
    sample: &Sample,
    count: usize,
    ransac: &RansacParams,
    seed: u64,
) -> Result<PoseErrors, PnpError> {
    let (world, pixels) = oracle_correspondences(sample, count, seed);
    oracle_pose(&world, &pixels, &sample.intrinsics, ransac)
        .map(|pose| pose_errors(&pose, &sample.gt_pose))
}

/// The solver the model's pairs go through, on given correspondences.
fn oracle_pose(
    world: &[[f32; 3]],
    pixels: &[[f32; 2]],
    camera: &PinholeCamera,
    ransac: &RansacParams,
) -> Result<Rigid3<Perturbed, Camera>, PnpError> {
    solve_pnp_ransac_f32(world, pixels, camera, ransac).map(|s| Rigid3::from_isometry(s.pose))
}

#[cfg(test)]
mod tests {
    use cfi2p_geometry::metrics::{MetricThresholds, PoseSummary};
    use cfi2p_geometry::perturbation::PerturbationConfig;
    use nalgebra::Point3;
    use rand::{Rng, RngExt};

    use super::*;

    /// Perturbations drawn for the closed-form RR: its binomial σ is √(p(1−p)/n) ≈ 0.002.
    const DRAWS: usize = 20_000;
    /// Five binomial σ.
    const RR_TOL: f64 = 0.01;

    fn no_motion_rr(config: &PerturbationConfig) -> f64 {
        let errors: Vec<Option<PoseErrors>> = (0..DRAWS as u64)
            .map(|seed| Some(no_motion(&config.sample_seeded(seed).gt_pose)))
            .collect();
        PoseSummary::from_errors(&errors, &MetricThresholds::default()).unwrap().registration_recall
    }

    #[test]
    fn no_motion_recall_matches_the_closed_form() {
        // Yaw U(±a) and (tx, tz) U(±T)² succeed iff |yaw| < τ_r and ‖t‖ < τ_t (a pure yaw has
        // Euler-sum RRE |yaw|, and RTE = ‖Rᵀt‖ = ‖t‖): RR = (τ_r / a) · π τ_t² / (4 T²) for
        // τ_r ≤ a and τ_t ≤ T.
        let (tau_t, tau_r) = (5.0_f64, 10.0_f64);
        for (yaw_deg, t_max, expected) in [
            (90.0_f64, 5.0_f64, (tau_r / 90.0) * std::f64::consts::FRAC_PI_4),
            (180.0, 10.0, (tau_r / 180.0) * std::f64::consts::PI * tau_t * tau_t / 400.0),
            (20.0, 1.0, 0.5), // the translation always passes
        ] {
            let config = PerturbationConfig {
                rotation_max_rad: [0.0, yaw_deg.to_radians(), 0.0],
                translation_max_m: [t_max, 0.0, t_max],
            };
            let rr = no_motion_rr(&config);
            assert!((rr - expected).abs() < RR_TOL, "±{yaw_deg}°, ±{t_max} m: {rr} vs {expected}");
        }
        // The identity perturbation is always registered.
        let none = PerturbationConfig { rotation_max_rad: [0.0; 3], translation_max_m: [0.0; 3] };
        assert_eq!(no_motion_rr(&none), 1.0);
    }

    /// A camera at 1/4 scale of a KITTI-like crop (fx 88 px, 128 × 40 grid).
    fn camera() -> PinholeCamera {
        PinholeCamera::new(88.4, 88.4, 62.7, 19.9)
    }

    /// The GT pose, points in the perturbed frame, and their exact projections.
    type Scene = (Rigid3<Perturbed, Camera>, Vec<[f32; 3]>, Vec<[f64; 2]>);

    /// `n` points in front of the camera, 5–40 m deep and inside the grid, in a perturbed frame
    /// 70° of yaw and 6.3 m away.
    fn scene(rng: &mut impl Rng, n: usize) -> Scene {
        let k = camera();
        let perturbation: Rigid3<Camera, Perturbed> = Rigid3::new(
            cfi2p_geometry::transform::rotation_y(70f64.to_radians()),
            nalgebra::Vector3::new(6.0, 0.0, -2.0),
        );
        let gt = perturbation.inverse();
        let (mut world, mut pixels) = (Vec::new(), Vec::new());
        for _ in 0..n {
            let z = 5.0 + 35.0 * rng.random::<f64>();
            let (u, v) = (127.0 * rng.random::<f64>(), 39.0 * rng.random::<f64>());
            let w = perturbation.transform_point(&Point3::new(
                (u - k.cx) / k.fx * z,
                (v - k.cy) / k.fy * z,
                z,
            ));
            let w = [w.x as f32, w.y as f32, w.z as f32];
            // project the f32 point the solver sees
            let c = gt.transform_point(&Point3::new(w[0] as f64, w[1] as f64, w[2] as f64));
            world.push(w);
            pixels.push([k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy]);
        }
        (gt, world, pixels)
    }

    /// Median RTE / RRE over `trials` scenes of 40 correspondences with pixels rounded to a
    /// multiple of `step` (0: exact), the RANSAC gates scaled with the step so that rounding
    /// alone never makes an outlier.
    fn oracle_error(step: f64, trials: u64) -> (f64, f64) {
        let base = RansacParams::default();
        let scale = step.max(1.0);
        let ransac = RansacParams {
            threshold_px: base.threshold_px * scale,
            lo_thresholds_px: base.lo_thresholds_px.iter().map(|t| t * scale).collect(),
            ..base
        };
        let (mut rte, mut rre) = (Vec::new(), Vec::new());
        for t in 0..trials {
            let mut rng = rand_pcg::Pcg64::seed_from_u64(t);
            let (gt, world, pixels) = scene(&mut rng, 40);
            let q = |v: f64| if step > 0.0 { (v / step).round_ties_even() * step } else { v };
            let pixels: Vec<[f32; 2]> =
                pixels.iter().map(|p| [q(p[0]) as f32, q(p[1]) as f32]).collect();
            let pose = oracle_pose(&world, &pixels, &camera(), &ransac).unwrap();
            let e = pose_errors(&pose, &gt);
            rte.push(e.rte_m);
            rre.push(e.rre_geodesic_deg);
        }
        let median = |v: &[f64]| cfi2p_geometry::pnp::problems::median(v).unwrap();
        (median(&rte), median(&rre))
    }

    #[test]
    fn oracle_is_exact_without_quantisation() {
        // Only the f32 rounding of the inputs is left (measured: 1e-7 m, 3e-7°).
        let (rte, rre) = oracle_error(0.0, 8);
        assert!(rte < 1e-5 && rre < 1e-5, "{rte} m {rre}°");
    }

    #[test]
    fn quantisation_degrades_the_oracle_in_proportion() {
        let trials = 24;
        let exact = oracle_error(0.0, trials);
        let grid = oracle_error(1.0, trials);
        let coarse = oracle_error(4.0, trials);
        // Rounding to the grid moves each pixel by up to 0.5 px (σ = 1/√12 px): with 40 points the
        // pose stays well inside the success thresholds but far from exact.
        assert!(grid.0 > 10.0 * exact.0 && grid.1 > 10.0 * exact.1, "{exact:?} {grid:?}");
        assert!(grid.0 < 1.0 && grid.1 < 1.0, "{grid:?}");
        // Four times the step gives about four times the error (measured 4.0× and 3.3×).
        for (g, c) in [(grid.0, coarse.0), (grid.1, coarse.1)] {
            assert!((2.5..5.5).contains(&(c / g)), "1 px {grid:?} vs 4 px {coarse:?}");
        }
    }
}
