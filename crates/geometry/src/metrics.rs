//! The CFI2P evaluation metrics exactly as the reference computes them (spec §5): RTE, RRE,
//! registration recall (RR), inlier ratio (IR, paper Eq. A1) and feature match recall (FMR,
//! Eq. A2).

use nalgebra::Rotation3;
use serde::{Deserialize, Serialize};

use crate::GeometryError;
use crate::transform::Rigid3;

/// Relative translation error in metres: `‖t_pred − t_gt‖`, which is also the translation norm
/// of `inv(T_pred)·T_gt` (the reference's `get_P_diff`).
pub fn rte_m<A, B>(pred: &Rigid3<A, B>, gt: &Rigid3<A, B>) -> f64 {
    (pred.translation - gt.translation).norm()
}

/// Relative rotation error in degrees as the reference reports it: `|α| + |β| + |γ|` of
/// `R_diff = R_predᵀ·R_gt` in scipy's extrinsic `'xzy'` Euler convention (see
/// [`euler_xzy_rad`]).
///
/// This is not a geodesic distance: beyond the principal ranges it can exceed 180°
/// (e.g. `Rz(120°)` decomposes as `α = γ = 180°, β = 60°`, giving 420°), and it depends on the
/// order of `pred` and `gt` for rotations about several axes.
pub fn rre_deg<A, B>(pred: &Rigid3<A, B>, gt: &Rigid3<A, B>) -> f64 {
    let [a, b, g] = euler_xzy_rad(&rotation_diff(pred, gt));
    (a.abs() + b.abs() + g.abs()).to_degrees()
}

/// The rotation angle of `R_diff = R_predᵀ·R_gt` in degrees, in `[0, 180]`: the geodesic
/// rotation error, reported next to the reference's [`rre_deg`].
pub fn rre_geodesic_deg<A, B>(pred: &Rigid3<A, B>, gt: &Rigid3<A, B>) -> f64 {
    let r = rotation_diff(pred, gt);
    let m = r.matrix();
    // atan2(sin θ, cos θ) stays accurate near 0 and π, where acos of the trace loses digits.
    let sin2 =
        nalgebra::Vector3::new(m[(2, 1)] - m[(1, 2)], m[(0, 2)] - m[(2, 0)], m[(1, 0)] - m[(0, 1)])
            .norm();
    let cos2 = m.trace() - 1.0;
    sin2.atan2(cos2).to_degrees()
}

/// `R_predᵀ·R_gt`, the rotation part of `inv(T_pred)·T_gt`.
fn rotation_diff<A, B>(pred: &Rigid3<A, B>, gt: &Rigid3<A, B>) -> Rotation3<f64> {
    pred.rotation.inverse() * gt.rotation
}

/// The angles `[α, β, γ]` (radians) of `R = Ry(γ)·Rz(β)·Rx(α)`, scipy's
/// `as_euler('xzy')` (lowercase: extrinsic, x first): `α = atan2(−R₁₂, R₁₁)`,
/// `β = asin(R₁₀)`, `γ = atan2(−R₂₀, R₀₀)`, with `α, γ ∈ [−π, π]` and `β ∈ [−π/2, π/2]`.
///
/// The `asin` argument is clamped to `[−1, 1]` so that round-off cannot produce NaN.
pub fn euler_xzy_rad(r: &Rotation3<f64>) -> [f64; 3] {
    let m = r.matrix();
    let alpha = (-m[(1, 2)]).atan2(m[(1, 1)]);
    let beta = m[(1, 0)].clamp(-1.0, 1.0).asin();
    let gamma = (-m[(2, 0)]).atan2(m[(0, 0)]);
    [alpha, beta, gamma]
}

/// The pose errors of one pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseErrors {
    /// [`rte_m`], metres.
    pub rte_m: f64,
    /// [`rre_deg`], degrees (the reference's Euler-sum RRE).
    pub rre_deg: f64,
    /// [`rre_geodesic_deg`], degrees.
    pub rre_geodesic_deg: f64,
}

/// All three pose errors of a predicted pose against the GT, both mapping `A` into `B`.
pub fn pose_errors<A, B>(pred: &Rigid3<A, B>, gt: &Rigid3<A, B>) -> PoseErrors {
    PoseErrors {
        rte_m: rte_m(pred, gt),
        rre_deg: rre_deg(pred, gt),
        rre_geodesic_deg: rre_geodesic_deg(pred, gt),
    }
}

/// The inlier ratio of one pair (paper Eq. A1): the fraction of correspondences whose predicted
/// 2D location lies **strictly** within `tau_px` of the GT projection, `‖e_j − x_j‖ < τ`.
///
/// Pixels are in whatever scale both inputs use (1/4 scale in the reference). An empty set has
/// IR 0 (a pair without correspondences has no inliers). A non-finite prediction is never an
/// inlier.
///
/// # Errors
///
/// [`GeometryError::InvalidMetricInput`] when the two slices differ in length or `tau_px` is
/// non-finite or negative.
pub fn inlier_ratio(
    pred_xy: &[[f64; 2]],
    gt_xy: &[[f64; 2]],
    tau_px: f64,
) -> Result<f64, GeometryError> {
    if pred_xy.len() != gt_xy.len() {
        return Err(GeometryError::InvalidMetricInput(format!(
            "inlier_ratio: {} predicted vs {} GT locations",
            pred_xy.len(),
            gt_xy.len()
        )));
    }
    if !(tau_px.is_finite() && tau_px >= 0.0) {
        return Err(GeometryError::InvalidMetricInput(format!("inlier_ratio: tau_px = {tau_px}")));
    }
    if pred_xy.is_empty() {
        return Ok(0.0);
    }
    let inliers = pred_xy
        .iter()
        .zip(gt_xy)
        .filter(|(p, g)| {
            let (dx, dy) = (p[0] - g[0], p[1] - g[1]);
            (dx * dx + dy * dy).sqrt() < tau_px
        })
        .count();
    Ok(inliers as f64 / pred_xy.len() as f64)
}

/// Thresholds of the evaluation. Defaults are the paper's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MetricThresholds {
    /// Success needs RTE < `tau_t_m` (metres). Default 5.
    pub tau_t_m: f64,
    /// Success needs RRE < `tau_r_deg` (degrees, the Euler-sum RRE). Default 10.
    pub tau_r_deg: f64,
    /// Inlier distances τ_d for IR and FMR, in pixels at 1/4 scale. Default `[1, 2, 3]`.
    pub tau_d_px: Vec<f64>,
    /// A pair counts towards FMR when its IR > `tau_m`. Default 0.2.
    pub tau_m: f64,
}

impl Default for MetricThresholds {
    fn default() -> Self {
        Self { tau_t_m: 5.0, tau_r_deg: 10.0, tau_d_px: vec![1.0, 2.0, 3.0], tau_m: 0.2 }
    }
}

impl MetricThresholds {
    /// Checks that every threshold is finite and non-negative.
    ///
    /// # Errors
    ///
    /// [`GeometryError::InvalidMetricInput`] naming the first bad threshold.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let scalars =
            [("tau_t_m", self.tau_t_m), ("tau_r_deg", self.tau_r_deg), ("tau_m", self.tau_m)];
        let per_d = self.tau_d_px.iter().map(|&v| ("tau_d_px", v));
        for (name, v) in scalars.into_iter().chain(per_d) {
            if !(v.is_finite() && v >= 0.0) {
                return Err(GeometryError::InvalidMetricInput(format!(
                    "threshold {name} = {v} must be finite and non-negative"
                )));
            }
        }
        Ok(())
    }
}

/// Whether a pose counts as a successful registration: RTE < τ_t **and** RRE < τ_r, both strict
/// (NaN errors are failures).
pub fn is_success(errors: &PoseErrors, thresholds: &MetricThresholds) -> bool {
    errors.rte_m < thresholds.tau_t_m && errors.rre_deg < thresholds.tau_r_deg
}

/// What the evaluation keeps of one pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairRecord {
    /// The pair's IR at each of [`MetricThresholds::tau_d_px`], in the same order.
    pub inlier_ratios: Vec<f64>,
    /// The pose errors, or `None` when the solver returned no pose (counted as a failure).
    pub errors: Option<PoseErrors>,
}

/// Mean and population standard deviation (ddof 0, as `np.std`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    /// Arithmetic mean.
    pub mean: f64,
    /// Population standard deviation, `sqrt(mean((x − mean)²))`.
    pub std: f64,
}

impl MeanStd {
    /// Mean and population std of `values`; `None` when empty.
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Some(Self { mean, std: var.sqrt() })
    }
}

/// IR and FMR at one τ_d.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InlierStats {
    /// The inlier distance τ_d, pixels.
    pub tau_d_px: f64,
    /// Mean over all pairs of the per-pair IR (solver failures included: IR is measured before
    /// RANSAC).
    pub mean_inlier_ratio: f64,
    /// Fraction of all pairs with IR > τ_m (strict).
    pub feature_match_recall: f64,
}

/// Pose statistics of one pose estimate per pair (a method, or a baseline such as the no-motion
/// pose): the registration recall, the paper's RTE / RRE over the successes, and medians over
/// all pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseSummary {
    /// Number of pairs.
    pub n_pairs: usize,
    /// Number of successful registrations ([`is_success`]).
    pub n_success: usize,
    /// Number of pairs without a pose.
    pub n_no_pose: usize,
    /// Registration recall `n_success / n_pairs`.
    pub registration_recall: f64,
    /// RTE (m) over the successful pairs only, as the reference prints it; `None` (JSON `null`)
    /// without a success.
    pub rte_m: Option<MeanStd>,
    /// Euler-sum RRE (°) over the successful pairs only; `None` without a success.
    pub rre_deg: Option<MeanStd>,
    /// Geodesic RRE (°) over the successful pairs only; `None` without a success.
    pub rre_geodesic_deg: Option<MeanStd>,
    /// Median RTE (m) over **all** pairs, a pair without a pose counting as infinitely far:
    /// unlike the success-only statistics it shows how far off a failing method is. `None`
    /// when the median falls on pairs without a pose.
    pub median_rte_m: Option<f64>,
    /// Median Euler-sum RRE (°) over all pairs, as [`PoseSummary::median_rte_m`].
    pub median_rre_deg: Option<f64>,
}

impl PoseSummary {
    /// Aggregates one pose estimate per pair (`None`: no pose).
    ///
    /// # Errors
    ///
    /// [`GeometryError::InvalidMetricInput`] for zero pairs or invalid thresholds.
    pub fn from_errors(
        errors: &[Option<PoseErrors>],
        thresholds: &MetricThresholds,
    ) -> Result<Self, GeometryError> {
        thresholds.validate()?;
        if errors.is_empty() {
            return Err(GeometryError::InvalidMetricInput("no pairs to summarise".into()));
        }
        let successes: Vec<&PoseErrors> =
            errors.iter().flatten().filter(|e| is_success(e, thresholds)).collect();
        let stat = |f: fn(&PoseErrors) -> f64| {
            MeanStd::of(&successes.iter().map(|e| f(e)).collect::<Vec<_>>())
        };
        // NaN errors (never a success) sort with the missing poses, as infinitely far.
        let all_median = |f: fn(&PoseErrors) -> f64| {
            let values: Vec<f64> = errors
                .iter()
                .map(|e| e.as_ref().map(f).filter(|v| !v.is_nan()).unwrap_or(f64::INFINITY))
                .collect();
            crate::pnp::problems::median(&values).filter(|m| m.is_finite())
        };
        Ok(Self {
            n_pairs: errors.len(),
            n_success: successes.len(),
            n_no_pose: errors.iter().filter(|e| e.is_none()).count(),
            registration_recall: successes.len() as f64 / errors.len() as f64,
            rte_m: stat(|e| e.rte_m),
            rre_deg: stat(|e| e.rre_deg),
            rre_geodesic_deg: stat(|e| e.rre_geodesic_deg),
            median_rte_m: all_median(|e| e.rte_m),
            median_rre_deg: all_median(|e| e.rre_deg),
        })
    }
}

/// The metrics of an evaluation run over many pairs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegistrationSummary {
    /// RR, RTE and RRE (flattened into this object's JSON).
    #[serde(flatten)]
    pub pose: PoseSummary,
    /// IR and FMR at each τ_d, in the order of [`MetricThresholds::tau_d_px`].
    pub inliers: Vec<InlierStats>,
    /// The thresholds used.
    pub thresholds: MetricThresholds,
}

impl RegistrationSummary {
    /// Aggregates per-pair records.
    ///
    /// # Errors
    ///
    /// [`GeometryError::InvalidMetricInput`] for zero pairs, invalid thresholds, a record whose
    /// number of inlier ratios differs from the number of τ_d, or an inlier ratio that is not a
    /// number in `[0, 1]`.
    pub fn from_pairs(
        pairs: &[PairRecord],
        thresholds: &MetricThresholds,
    ) -> Result<Self, GeometryError> {
        let errors: Vec<Option<PoseErrors>> = pairs.iter().map(|p| p.errors).collect();
        let pose = PoseSummary::from_errors(&errors, thresholds)?;
        let n_d = thresholds.tau_d_px.len();
        for (i, pair) in pairs.iter().enumerate() {
            if pair.inlier_ratios.len() != n_d {
                return Err(GeometryError::InvalidMetricInput(format!(
                    "pair {i} has {} inlier ratios for {n_d} thresholds",
                    pair.inlier_ratios.len()
                )));
            }
            if let Some(ir) = pair.inlier_ratios.iter().find(|ir| !(0.0..=1.0).contains(*ir)) {
                return Err(GeometryError::InvalidMetricInput(format!(
                    "pair {i} has inlier ratio {ir}"
                )));
            }
        }

        let n = pairs.len() as f64;
        let inliers = thresholds
            .tau_d_px
            .iter()
            .enumerate()
            .map(|(k, &tau_d_px)| {
                let irs = pairs.iter().map(|p| p.inlier_ratios[k]);
                InlierStats {
                    tau_d_px,
                    mean_inlier_ratio: irs.clone().sum::<f64>() / n,
                    feature_match_recall: irs.filter(|&ir| ir > thresholds.tau_m).count() as f64
                        / n,
                }
            })
            .collect();
        Ok(Self { pose, inliers, thresholds: thresholds.clone() })
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::transform::frames::Perturbed;
    use crate::transform::{PerturbedToCamera, rotation_x, rotation_y, rotation_z};

    /// Angles in degrees: the closed forms are exact to ~1e-14 rad in f64.
    const ANGLE_TOL_DEG: f64 = 1e-10;
    /// Hand-computed means and stds of a few short decimals.
    const STAT_TOL: f64 = 1e-12;

    fn pose(rotation: Rotation3<f64>, t: [f64; 3]) -> PerturbedToCamera {
        Rigid3::new(rotation, Vector3::from(t))
    }

    type AxisCases<'a> = [(fn(f64) -> Rotation3<f64>, &'a [f64]); 3];

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn single_axis_rotations_give_their_angle() {
        let gt = PerturbedToCamera::identity();
        let wide = [-179.0, -120.0, -45.0, -1e-3, 0.0, 0.5, 30.0, 89.0, 135.0, 179.5];
        let principal_z = [-89.5, -45.0, -1e-3, 0.0, 0.5, 30.0, 89.0];
        let cases: AxisCases =
            [(rotation_x, &wide), (rotation_y, &wide), (rotation_z, &principal_z)];
        for (axis, (rot, angles)) in cases.iter().enumerate() {
            for &deg in *angles {
                // gt = R, pred = I ⇒ R_diff = R; and pred = R, gt = I ⇒ R_diff = Rᵀ: same |angle|.
                for (pred, gt) in [
                    (gt, pose(rot(deg.to_radians()), [0.0; 3])),
                    (pose(rot(deg.to_radians()), [0.0; 3]), gt),
                ] {
                    let e = pose_errors(&pred, &gt);
                    assert!(
                        close(e.rre_deg, deg.abs(), ANGLE_TOL_DEG),
                        "axis {axis} {deg}°: {e:?}"
                    );
                    assert!(
                        close(e.rre_geodesic_deg, deg.abs(), ANGLE_TOL_DEG),
                        "axis {axis} {deg}°: {e:?}"
                    );
                    assert_eq!(e.rte_m, 0.0);
                }
            }
        }
    }

    #[test]
    fn mixed_rotation_sums_the_xzy_angles() {
        let (a, b, g) = (10.0_f64, -20.0_f64, 35.0_f64);
        let r =
            rotation_y(g.to_radians()) * rotation_z(b.to_radians()) * rotation_x(a.to_radians());
        let [ea, eb, eg] = euler_xzy_rad(&r);
        assert!(close(ea.to_degrees(), a, ANGLE_TOL_DEG));
        assert!(close(eb.to_degrees(), b, ANGLE_TOL_DEG));
        assert!(close(eg.to_degrees(), g, ANGLE_TOL_DEG));
        let e = pose_errors(&PerturbedToCamera::identity(), &pose(r, [0.0; 3]));
        assert!(close(e.rre_deg, 65.0, ANGLE_TOL_DEG), "{e:?}");
        // The geodesic angle is smaller than the Euler sum and agrees with nalgebra's.
        assert!(close(e.rre_geodesic_deg, r.angle().to_degrees(), 1e-9), "{e:?}");
        assert!(e.rre_geodesic_deg < 65.0 - 1.0);
    }

    #[test]
    fn rre_uses_pred_transpose_times_gt() {
        // pred = Rx(40°), gt = Rx(40°)·M ⇒ R_predᵀ·R_gt = M exactly, whose RRE is known.
        let (a, b, g) = (10.0_f64, -20.0_f64, 35.0_f64);
        let m =
            rotation_y(g.to_radians()) * rotation_z(b.to_radians()) * rotation_x(a.to_radians());
        let pred_r = rotation_x(40.0_f64.to_radians());
        let pred = pose(pred_r, [0.0; 3]);
        let gt = pose(pred_r * m, [0.0; 3]);
        assert!(close(rre_deg(&pred, &gt), 65.0, ANGLE_TOL_DEG), "{}", rre_deg(&pred, &gt));
        // The other conventions give other numbers, so the order is observable:
        // R_gt·R_predᵀ (conjugated) and R_gtᵀ·R_pred = Mᵀ (the arguments swapped).
        let conjugated = euler_xzy_rad(&(pred_r * m * pred_r.inverse()));
        let conjugated_deg = conjugated.iter().map(|v| v.abs()).sum::<f64>().to_degrees();
        assert!((conjugated_deg - 65.0).abs() > 1.0, "{conjugated_deg}");
        assert!((rre_deg(&gt, &pred) - 65.0).abs() > 1.0, "{}", rre_deg(&gt, &pred));
        // The geodesic angle does not depend on either choice.
        assert!(close(rre_geodesic_deg(&gt, &pred), rre_geodesic_deg(&pred, &gt), ANGLE_TOL_DEG));
    }

    #[test]
    fn rre_beyond_the_principal_range_follows_scipy() {
        // Rz(120°) = Ry(180°)·Rz(60°)·Rx(180°): scipy's 'xzy' gives |α| = |γ| = 180°, β = 60°.
        let r = pose(rotation_z(120.0_f64.to_radians()), [0.0; 3]);
        let e = pose_errors(&PerturbedToCamera::identity(), &r);
        assert!(close(e.rre_deg, 420.0, ANGLE_TOL_DEG), "{e:?}");
        assert!(close(e.rre_geodesic_deg, 120.0, ANGLE_TOL_DEG), "{e:?}");
    }

    #[test]
    fn rte_is_the_translation_difference_and_matches_p_diff() {
        let pred = pose(rotation_y(0.4) * rotation_x(-0.2), [1.0, 2.0, 3.0]);
        let gt = pose(rotation_z(1.3), [4.0, 6.0, 3.0]);
        assert!(close(rte_m(&pred, &gt), 5.0, 1e-12));
        // The reference: P_diff = inv(T_pred)·T_gt, RTE = ‖P_diff[:3, 3]‖.
        let p_diff: nalgebra::Matrix4<f64> =
            pred.to_matrix4().try_inverse().unwrap() * gt.to_matrix4();
        let typed: Rigid3<Perturbed, Perturbed> = pred.inverse() * gt;
        assert!(close(typed.translation.norm(), 5.0, 1e-12));
        assert!(close(p_diff.fixed_view::<3, 1>(0, 3).norm(), 5.0, 1e-12));
        // RRE from P_diff's rotation block is the same as from R_predᵀ·R_gt.
        assert!(close(
            rre_deg(&pred, &gt),
            {
                let [a, b, g] = euler_xzy_rad(&typed.rotation);
                (a.abs() + b.abs() + g.abs()).to_degrees()
            },
            ANGLE_TOL_DEG
        ));
    }

    #[test]
    fn euler_asin_is_clamped() {
        // Round-off can push R[1,0] just past 1; the metric must stay finite.
        let m = nalgebra::Matrix3::new(0.0, -1.0, 0.0, 1.0 + 1e-15, 0.0, 0.0, 0.0, 0.0, 1.0);
        let [a, b, g] = euler_xzy_rad(&Rotation3::from_matrix_unchecked(m));
        assert!(a.is_finite() && g.is_finite());
        assert_eq!(b, std::f64::consts::FRAC_PI_2);
    }

    #[test]
    fn inlier_ratio_is_strict() {
        let gt = [[0.0, 0.0], [10.0, 10.0], [5.0, 5.0], [1.0, 1.0]];
        // Distances 5 (exactly τ), 4.999…, 0, 100.
        let pred = [[3.0, 4.0], [13.0, 13.99999], [5.0, 5.0], [101.0, 1.0]];
        assert_eq!(inlier_ratio(&pred, &gt, 5.0).unwrap(), 0.5);
        assert_eq!(inlier_ratio(&pred, &gt, 5.000001).unwrap(), 0.75);
        assert_eq!(inlier_ratio(&pred, &gt, 0.0).unwrap(), 0.0);
        assert_eq!(inlier_ratio(&pred, &gt, 1000.0).unwrap(), 1.0);
        assert_eq!(inlier_ratio(&[[f64::NAN, 0.0]], &[[0.0, 0.0]], 3.0).unwrap(), 0.0);
    }

    #[test]
    fn inlier_ratio_edge_cases() {
        assert_eq!(inlier_ratio(&[], &[], 1.0).unwrap(), 0.0);
        assert!(matches!(
            inlier_ratio(&[[0.0; 2]], &[], 1.0),
            Err(GeometryError::InvalidMetricInput(_))
        ));
        assert!(inlier_ratio(&[[0.0; 2]], &[[0.0; 2]], f64::NAN).is_err());
        assert!(inlier_ratio(&[[0.0; 2]], &[[0.0; 2]], -1.0).is_err());
    }

    #[test]
    fn success_is_strict() {
        let t = MetricThresholds::default();
        let e = |rte_m, rre_deg| PoseErrors { rte_m, rre_deg, rre_geodesic_deg: 0.0 };
        assert!(is_success(&e(4.999, 9.999), &t));
        assert!(!is_success(&e(5.0, 1.0), &t));
        assert!(!is_success(&e(1.0, 10.0), &t));
        assert!(!is_success(&e(f64::NAN, 1.0), &t));
    }

    fn record(irs: [f64; 3], errors: Option<(f64, f64, f64)>) -> PairRecord {
        PairRecord {
            inlier_ratios: irs.to_vec(),
            errors: errors.map(|(rte_m, rre_deg, rre_geodesic_deg)| PoseErrors {
                rte_m,
                rre_deg,
                rre_geodesic_deg,
            }),
        }
    }

    #[test]
    fn summary_matches_a_hand_computation() {
        let pairs = [
            record([0.1, 0.2, 0.5], Some((1.0, 2.0, 1.5))),
            record([0.3, 0.4, 0.6], Some((2.0, 4.0, 3.0))),
            record([0.0, 0.25, 0.9], Some((4.0, 9.0, 6.0))),
            // RTE exactly τ_t: a failure, so its small RRE must not enter the statistics.
            record([0.2, 0.2, 0.2], Some((5.0, 1.0, 1.0))),
        ];
        let s = RegistrationSummary::from_pairs(&pairs, &MetricThresholds::default()).unwrap();
        assert_eq!((s.pose.n_pairs, s.pose.n_success, s.pose.n_no_pose), (4, 3, 0));
        assert!(close(s.pose.registration_recall, 0.75, STAT_TOL));
        // Mean IR: 0.6/4, 1.05/4, 2.2/4. FMR (IR > 0.2, so 0.2 itself does not count): 1/4, 2/4, 3/4.
        let expected = [(1.0, 0.15, 0.25), (2.0, 0.2625, 0.5), (3.0, 0.55, 0.75)];
        assert_eq!(s.inliers.len(), 3);
        for (got, (tau, ir, fmr)) in s.inliers.iter().zip(expected) {
            assert_eq!(got.tau_d_px, tau);
            assert!(close(got.mean_inlier_ratio, ir, STAT_TOL), "{got:?}");
            assert!(close(got.feature_match_recall, fmr, STAT_TOL), "{got:?}");
        }
        // Successes only, population std: RTE {1, 2, 4} → 7/3 ± √14/3 (ddof 1 would be √(7/3)).
        let rte = s.pose.rte_m.unwrap();
        assert!(
            close(rte.mean, 7.0 / 3.0, STAT_TOL) && close(rte.std, 14.0_f64.sqrt() / 3.0, STAT_TOL),
            "{rte:?}"
        );
        let rre = s.pose.rre_deg.unwrap();
        assert!(
            close(rre.mean, 5.0, STAT_TOL) && close(rre.std, (26.0_f64 / 3.0).sqrt(), STAT_TOL),
            "{rre:?}"
        );
        let geo = s.pose.rre_geodesic_deg.unwrap();
        assert!(
            close(geo.mean, 3.5, STAT_TOL) && close(geo.std, 3.5_f64.sqrt(), STAT_TOL),
            "{geo:?}"
        );
        assert_eq!(s.thresholds, MetricThresholds::default());
        // Medians over all four pairs, the failure included: RTE {1, 2, 4, 5}, RRE {1, 2, 4, 9}.
        assert_eq!((s.pose.median_rte_m, s.pose.median_rre_deg), (Some(3.0), Some(3.0)));
    }

    #[test]
    fn medians_count_missing_poses_as_infinitely_far() {
        let e = |rte_m, rre_deg| Some(PoseErrors { rte_m, rre_deg, rre_geodesic_deg: rre_deg });
        let t = MetricThresholds::default();
        let s = PoseSummary::from_errors(&[None, e(1.0, 20.0), e(8.0, 2.0)], &t).unwrap();
        assert_eq!((s.n_success, s.n_no_pose), (0, 1));
        assert_eq!((s.median_rte_m, s.median_rre_deg), (Some(8.0), Some(20.0)));
        // A NaN error is as far as a missing pose; with two of four the median is not finite.
        let s = PoseSummary::from_errors(&[None, e(f64::NAN, 1.0), e(1.0, 1.0), e(2.0, 1.0)], &t)
            .unwrap();
        assert_eq!((s.n_success, s.median_rte_m, s.median_rre_deg), (2, None, Some(1.0)));
        assert!(PoseSummary::from_errors(&[], &t).is_err());
    }

    #[test]
    fn summary_without_success_serialises_nulls() {
        let pairs =
            [record([0.5, 0.6, 0.7], None), record([0.0, 0.0, 0.1], Some((12.0, 3.0, 3.0)))];
        let s = RegistrationSummary::from_pairs(&pairs, &MetricThresholds::default()).unwrap();
        assert_eq!((s.pose.n_pairs, s.pose.n_success, s.pose.n_no_pose), (2, 0, 1));
        assert_eq!(s.pose.registration_recall, 0.0);
        assert!(close(s.inliers[0].mean_inlier_ratio, 0.25, STAT_TOL));
        assert_eq!(s.inliers[0].feature_match_recall, 0.5);
        let v = serde_json::to_value(&s).unwrap();
        for key in ["rte_m", "rre_deg", "rre_geodesic_deg"] {
            assert!(v[key].is_null(), "{key}: {}", v[key]);
        }
        let text = serde_json::to_string(&s).unwrap();
        assert!(!text.contains("NaN") && !text.contains("nan"), "{text}");
        let back: RegistrationSummary = serde_json::from_str(&text).unwrap();
        assert_eq!((back.pose.n_pairs, back.pose.rte_m, back.pose.rre_deg), (2, None, None));
        // serde_json's default float parser may be 1 ulp off.
        assert!(close(back.inliers[2].mean_inlier_ratio, s.inliers[2].mean_inlier_ratio, 1e-15));
    }

    #[test]
    fn summary_rejects_bad_input() {
        let t = MetricThresholds::default();
        assert!(matches!(
            RegistrationSummary::from_pairs(&[], &t),
            Err(GeometryError::InvalidMetricInput(_))
        ));
        let short = PairRecord { inlier_ratios: vec![0.1, 0.2], errors: None };
        assert!(RegistrationSummary::from_pairs(&[short], &t).is_err());
        let nan = record([0.1, f64::NAN, 0.3], None);
        assert!(RegistrationSummary::from_pairs(&[nan], &t).is_err());
        let bad_t = MetricThresholds { tau_t_m: f64::NAN, ..Default::default() };
        assert!(RegistrationSummary::from_pairs(&[record([0.0; 3], None)], &bad_t).is_err());
        // No τ_d at all is fine with records that carry no IR.
        let no_d = MetricThresholds { tau_d_px: vec![], ..Default::default() };
        let s = RegistrationSummary::from_pairs(
            &[PairRecord { inlier_ratios: vec![], errors: None }],
            &no_d,
        )
        .unwrap();
        assert!(s.inliers.is_empty());
    }

    #[test]
    fn thresholds_serde_defaults() {
        let t: MetricThresholds = serde_json::from_str(r#"{"tau_d_px": [3]}"#).unwrap();
        assert_eq!(t, MetricThresholds { tau_d_px: vec![3.0], ..Default::default() });
        assert!(serde_json::from_str::<MetricThresholds>(r#"{"tau": 1}"#).is_err());
    }
}
