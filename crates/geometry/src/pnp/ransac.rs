//! Robust pose from 2D–3D correspondences with outliers.
//!
//! [`PnpMethod::Default`] is LO-RANSAC: Lambda Twist P3P on 3-point samples (every root
//! scored), points behind the camera counted as outliers, local optimisation of every new best
//! hypothesis (inliers at 4 px → LM → 2.5 px → LM → 1 px → LM), and a final EPnP / LM fit on
//! the inliers, re-classification and a second LM fit. It keeps OpenCV's controls: at most
//! 500 iterations, inlier iff the squared pixel error ≤ threshold², confidence 0.99 with the
//! adaptive count, and a seeded generator (so results are deterministic).
//!
//! [`PnpMethod::Epnp5`] reproduces `cv2.solvePnPRansac(flags=SOLVEPNP_EPNP)` (OpenCV 4.x
//! `solvepnp.cpp` / `ptsetreg.cpp`): 5-point EPnP samples, no depth check, a new best only if it
//! has more inliers, the final pose from EPnP on the best sample model's inliers, no LM. Only the
//! random stream differs from OpenCV's.

use std::str::FromStr;

use nalgebra::{Isometry3, Matrix3, Point2, Point3, Vector3};
use rand::{Rng, RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use super::PnpError;
use super::epnp::{EPNP_MIN_POINTS, EpnpOptions, epnp_indexed};
use super::lm::{LmParams, MIN_DEPTH, refine_lm};
use super::p3p::lambda_twist;
use crate::camera::PinholeCamera;

/// Which robust estimator to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PnpMethod {
    /// P3P LO-RANSAC with LM (more accurate and faster than OpenCV).
    #[default]
    Default,
    /// OpenCV `solvePnPRansac(flags=SOLVEPNP_EPNP)` parity, for comparisons with the paper.
    Epnp5,
}

impl PnpMethod {
    pub fn name(self) -> &'static str {
        match self {
            PnpMethod::Default => "default",
            PnpMethod::Epnp5 => "epnp5",
        }
    }
}

impl FromStr for PnpMethod {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "default" => Ok(PnpMethod::Default),
            "epnp5" => Ok(PnpMethod::Epnp5),
            other => Err(format!("unknown PnP method `{other}` (expected `default` or `epnp5`)")),
        }
    }
}

impl std::fmt::Display for PnpMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// RANSAC controls. Defaults are the reference call's (`iterationsCount=500`,
/// `reprojectionError=1.0` px at 1/4 scale, confidence 0.99) plus our local optimisation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RansacParams {
    pub method: PnpMethod,
    pub max_iterations: usize,
    /// Inlier iff the squared reprojection error ≤ `threshold_px²`.
    pub threshold_px: f64,
    pub confidence: f64,
    pub seed: u64,
    /// The relaxed gates of local optimisation, loosest first; the last step always uses
    /// `threshold_px`. A pose from a noisy minimal sample often sits inside a 4 px basin of
    /// the truth while explaining few points at 1 px.
    pub lo_thresholds_px: Vec<f64>,
    /// Bound on local-optimisation runs per call (they happen O(log iterations) times).
    pub max_lo_runs: usize,
    /// LM iterations inside local optimisation and in the final fit.
    pub lo_lm_iterations: usize,
    pub final_lm_iterations: usize,
    /// Fewer inliers than this (and than the sample size) is a failed registration.
    pub min_inliers: usize,
}

impl Default for RansacParams {
    fn default() -> Self {
        Self {
            method: PnpMethod::Default,
            max_iterations: 500,
            threshold_px: 1.0,
            confidence: 0.99,
            seed: 0x00c0_ffee,
            lo_thresholds_px: vec![4.0, 2.5],
            max_lo_runs: 50,
            lo_lm_iterations: 10,
            final_lm_iterations: 20,
            min_inliers: 6,
        }
    }
}

impl RansacParams {
    /// The reference call, reproduced: `cv2.solvePnPRansac(flags=SOLVEPNP_EPNP)`.
    pub fn opencv_epnp() -> Self {
        Self { method: PnpMethod::Epnp5, ..Self::default() }
    }

    /// # Errors
    /// A threshold, confidence or iteration count outside its range.
    pub fn validate(&self) -> Result<(), PnpError> {
        let bad = |what: String| Err(PnpError::InvalidParams(what));
        if self.max_iterations == 0 {
            return bad("max_iterations must be ≥ 1".into());
        }
        if !(self.threshold_px.is_finite() && self.threshold_px > 0.0) {
            return bad(format!("threshold_px must be > 0, got {}", self.threshold_px));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return bad(format!("confidence must be in (0, 1), got {}", self.confidence));
        }
        if self.lo_thresholds_px.iter().any(|t| !(t.is_finite() && *t >= self.threshold_px)) {
            return bad(format!(
                "lo_thresholds_px must be finite and ≥ threshold_px, got {:?}",
                self.lo_thresholds_px
            ));
        }
        Ok(())
    }
}

/// A robust pose estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct PnpSolution {
    /// `X_cam = R·X_world + t`.
    pub pose: Isometry3<f64>,
    /// Indices of the correspondences the pose explains (squared error ≤ threshold²; in front
    /// of the camera for the default method). For `Epnp5`, OpenCV's mask: the best sample
    /// model's inliers.
    pub inliers: Vec<usize>,
    /// RANSAC iterations run.
    pub iterations: usize,
    /// RMS pixel error of the final pose over `inliers`.
    pub rms_px: f64,
}

/// Pose from `world` ↔ `pixels` correspondences (pixels in the image of `camera`).
///
/// # Errors
/// Too few correspondences, mismatched lengths, a non-finite value (naming its index), bad
/// parameters, or no pose explaining enough of them: every one a failed registration.
pub fn solve_pnp_ransac(
    world: &[Point3<f64>],
    pixels: &[Point2<f64>],
    camera: &PinholeCamera,
    params: &RansacParams,
) -> Result<PnpSolution, PnpError> {
    params.validate()?;
    camera.validate().map_err(|e| PnpError::InvalidParams(e.to_string()))?;
    if world.len() != pixels.len() {
        return Err(PnpError::LengthMismatch { world: world.len(), pixels: pixels.len() });
    }
    let needed = match params.method {
        PnpMethod::Default => 4,
        PnpMethod::Epnp5 => EPNP_MIN_POINTS,
    };
    if world.len() < needed {
        return Err(PnpError::TooFewCorrespondences {
            what: "PnP RANSAC",
            needed,
            got: world.len(),
        });
    }
    for (index, (w, p)) in world.iter().zip(pixels).enumerate() {
        if !(w.coords.iter().all(|v| v.is_finite()) && p.coords.iter().all(|v| v.is_finite())) {
            return Err(PnpError::NonFinite { index });
        }
    }
    let problem = Problem::new(world, pixels, camera);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(params.seed);
    match params.method {
        PnpMethod::Default => lo_ransac(&problem, params, &mut rng),
        PnpMethod::Epnp5 => opencv_epnp_ransac(&problem, params, &mut rng),
    }
}

/// f32 convenience wrapper: the network's outputs are f32.
///
/// # Errors
/// As [`solve_pnp_ransac`].
pub fn solve_pnp_ransac_f32(
    world: &[[f32; 3]],
    pixels: &[[f32; 2]],
    camera: &PinholeCamera,
    params: &RansacParams,
) -> Result<PnpSolution, PnpError> {
    let world: Vec<_> =
        world.iter().map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)).collect();
    let pixels: Vec<_> = pixels.iter().map(|p| Point2::new(p[0] as f64, p[1] as f64)).collect();
    solve_pnp_ransac(&world, &pixels, camera, params)
}

/// How many of `world` ↔ `pixels` `pose` explains by the solver's own inlier rule (in front of
/// the camera, squared error ≤ `threshold_px²`): the support of a pose found elsewhere, e.g.
/// to choose between the poses of several passes on the same matches.
///
/// # Panics
/// When the slices differ in length.
pub fn count_inliers(
    world: &[Point3<f64>],
    pixels: &[Point2<f64>],
    camera: &PinholeCamera,
    pose: &Isometry3<f64>,
    threshold_px: f64,
) -> usize {
    assert_eq!(world.len(), pixels.len(), "count_inliers: world and pixels differ in length");
    let thr2 = threshold_px * threshold_px;
    Problem::new(world, pixels, camera).score(pose, thr2, thr2).inliers
}

/// The correspondences in the layouts the solvers want.
struct Problem<'a> {
    world: &'a [Point3<f64>],
    pixels: &'a [Point2<f64>],
    normalized: Vec<Point2<f64>>,
    bearings: Vec<Vector3<f64>>,
    camera: PinholeCamera,
}

/// How well a pose explains the correspondences.
#[derive(Debug, Clone, Copy)]
struct Score {
    inliers: usize,
    relaxed_inliers: usize,
    /// MSAC cost at the strict gate: Σ min(e², thr²); breaks ties between equal counts.
    msac: f64,
}

impl Score {
    fn better_than(&self, other: &Score) -> bool {
        self.inliers > other.inliers || (self.inliers == other.inliers && self.msac < other.msac)
    }
}

impl<'a> Problem<'a> {
    fn new(world: &'a [Point3<f64>], pixels: &'a [Point2<f64>], camera: &PinholeCamera) -> Self {
        let normalized: Vec<_> = pixels.iter().map(|p| camera.normalize(p)).collect();
        let bearings = normalized.iter().map(|m| Vector3::new(m.x, m.y, 1.0).normalize()).collect();
        Self { world, pixels, normalized, bearings, camera: *camera }
    }

    fn len(&self) -> usize {
        self.world.len()
    }

    /// Squared pixel error and camera depth of correspondence `i`. Behind the camera the
    /// projection is mirrored, as OpenCV computes it; a NaN error (z = 0) reads as infinite.
    #[inline]
    fn error_and_depth(&self, rotation: &Matrix3<f64>, t: &Vector3<f64>, i: usize) -> (f64, f64) {
        let p = rotation * self.world[i].coords + t;
        let du = self.camera.fx * p.x / p.z + self.camera.cx - self.pixels[i].x;
        let dv = self.camera.fy * p.y / p.z + self.camera.cy - self.pixels[i].y;
        let e = du * du + dv * dv;
        (if e.is_nan() { f64::INFINITY } else { e }, p.z)
    }

    /// Squared pixel error of correspondence `i`, `None` behind the camera.
    #[inline]
    fn squared_error(&self, rotation: &Matrix3<f64>, t: &Vector3<f64>, i: usize) -> Option<f64> {
        let (e, z) = self.error_and_depth(rotation, t, i);
        (z > MIN_DEPTH).then_some(e)
    }

    /// OpenCV's error, with no depth check.
    #[inline]
    fn squared_error_unchecked(&self, rotation: &Matrix3<f64>, t: &Vector3<f64>, i: usize) -> f64 {
        self.error_and_depth(rotation, t, i).0
    }

    fn score(&self, pose: &Isometry3<f64>, threshold2: f64, relaxed2: f64) -> Score {
        let rotation = pose.rotation.to_rotation_matrix().into_inner();
        let t = pose.translation.vector;
        let mut score = Score { inliers: 0, relaxed_inliers: 0, msac: 0.0 };
        for i in 0..self.len() {
            match self.squared_error(&rotation, &t, i) {
                Some(e) if e <= relaxed2 => {
                    score.relaxed_inliers += 1;
                    if e <= threshold2 {
                        score.inliers += 1;
                        score.msac += e;
                    } else {
                        score.msac += threshold2;
                    }
                }
                _ => score.msac += threshold2,
            }
        }
        score
    }

    fn inliers(&self, pose: &Isometry3<f64>, threshold2: f64) -> Vec<usize> {
        let rotation = pose.rotation.to_rotation_matrix().into_inner();
        let t = pose.translation.vector;
        (0..self.len())
            .filter(|&i| self.squared_error(&rotation, &t, i).is_some_and(|e| e <= threshold2))
            .collect()
    }

    fn rms(&self, pose: &Isometry3<f64>, indices: &[usize]) -> f64 {
        if indices.is_empty() {
            return f64::INFINITY;
        }
        let rotation = pose.rotation.to_rotation_matrix().into_inner();
        let t = pose.translation.vector;
        let sum: f64 =
            indices.iter().map(|&i| self.squared_error_unchecked(&rotation, &t, i)).sum();
        (sum / indices.len() as f64).sqrt()
    }

    /// A sample whose world points are (nearly) collinear or whose bearings (nearly) coincide
    /// gives no usable P3P pose.
    fn sample_is_degenerate(&self, sample: &[usize; 3]) -> bool {
        const MIN_SINE: f64 = 1e-6;
        const MIN_BEARING_ANGLE: f64 = 1e-9;
        let [a, b, c] = sample.map(|i| self.world[i].coords);
        let (ab, ac) = (b - a, c - a);
        let area = ab.cross(&ac).norm();
        if !(area > MIN_SINE * ab.norm() * ac.norm()) {
            return true;
        }
        let [u, v, w] = sample.map(|i| self.bearings[i]);
        [(u, v), (u, w), (v, w)].iter().any(|(p, q)| p.cross(q).norm() < MIN_BEARING_ANGLE)
    }
}

/// OpenCV's `RANSACUpdateNumIters`: the iterations needed for `confidence` given the current
/// outlier ratio, never more than `current`.
fn update_iterations(
    confidence: f64,
    outlier_ratio: f64,
    sample_size: usize,
    current: usize,
) -> usize {
    let outlier_ratio = outlier_ratio.clamp(0.0, 1.0);
    let num = (1.0 - confidence).max(f64::MIN_POSITIVE).ln();
    let denom = 1.0 - (1.0 - outlier_ratio).powi(sample_size as i32);
    if denom < f64::MIN_POSITIVE {
        return 0;
    }
    let denom = denom.ln();
    if denom >= 0.0 || -num >= current as f64 * -denom {
        current
    } else {
        (num / denom).round_ties_even() as usize
    }
}

/// `k` distinct indices in `0..n`.
fn sample_distinct<const K: usize, R: Rng>(rng: &mut R, n: usize) -> [usize; K] {
    let mut sample = [0; K];
    let mut filled = 0;
    while filled < K {
        let candidate = rng.random_range(0..n);
        if !sample[..filled].contains(&candidate) {
            sample[filled] = candidate;
            filled += 1;
        }
    }
    sample
}

fn lo_ransac<R: Rng>(
    problem: &Problem<'_>,
    params: &RansacParams,
    rng: &mut R,
) -> Result<PnpSolution, PnpError> {
    const SAMPLE_SIZE: usize = 3;
    let n = problem.len();
    let threshold2 = params.threshold_px * params.threshold_px;
    let loosest = params.lo_thresholds_px.iter().copied().fold(params.threshold_px, f64::max);
    let relaxed2 = loosest * loosest;
    let lo_lm = LmParams { max_iterations: params.lo_lm_iterations, ..LmParams::default() };

    let mut best: Option<(Isometry3<f64>, Score)> = None;
    let mut best_relaxed = 0;
    let mut lo_runs = 0;
    let mut max_iterations = params.max_iterations;
    let mut iterations = 0;
    while iterations < max_iterations {
        iterations += 1;
        let sample = sample_distinct::<SAMPLE_SIZE, _>(rng, n);
        if problem.sample_is_degenerate(&sample) {
            continue;
        }
        let world = sample.map(|i| problem.world[i]);
        let bearings = sample.map(|i| problem.bearings[i]);
        for pose in lambda_twist(&world, &bearings).iter() {
            let score = problem.score(pose, threshold2, relaxed2);
            let best_score = best.as_ref().map(|(_, s)| *s);
            let new_best = best_score.is_none_or(|b| score.better_than(&b));
            let new_relaxed = score.relaxed_inliers > best_relaxed;
            if !(new_best || new_relaxed) || score.inliers < SAMPLE_SIZE {
                continue;
            }
            best_relaxed = best_relaxed.max(score.relaxed_inliers);
            let mut candidate = (*pose, score);
            if lo_runs < params.max_lo_runs {
                lo_runs += 1;
                let refined = local_optimisation(problem, params, pose, &lo_lm);
                let refined_score = problem.score(&refined, threshold2, relaxed2);
                best_relaxed = best_relaxed.max(refined_score.relaxed_inliers);
                if refined_score.better_than(&score) {
                    candidate = (refined, refined_score);
                }
            }
            if best_score.is_none_or(|b| candidate.1.better_than(&b)) {
                let inlier_ratio = candidate.1.inliers as f64 / n as f64;
                max_iterations = update_iterations(
                    params.confidence,
                    1.0 - inlier_ratio,
                    SAMPLE_SIZE,
                    max_iterations,
                );
                best = Some(candidate);
            }
        }
    }
    let Some((pose, _)) = best else {
        return Err(PnpError::NoConsensus { inliers: 0, needed: params.min_inliers.max(4) });
    };
    final_fit(problem, params, pose, iterations)
}

/// Inliers at each relaxed gate in turn, LM after each, then the strict gate and LM.
fn local_optimisation(
    problem: &Problem<'_>,
    params: &RansacParams,
    pose: &Isometry3<f64>,
    lm: &LmParams,
) -> Isometry3<f64> {
    let mut pose = *pose;
    let gates = params.lo_thresholds_px.iter().copied().chain(std::iter::once(params.threshold_px));
    for gate in gates {
        let inliers = problem.inliers(&pose, gate * gate);
        if inliers.len() < 4 {
            break;
        }
        pose = refine_lm(problem.world, problem.pixels, &problem.camera, &inliers, &pose, lm).pose;
    }
    pose
}

/// The final stage of the default method: EPnP on the inliers or the RANSAC pose, whichever
/// explains more; LM; re-classification; LM again.
fn final_fit(
    problem: &Problem<'_>,
    params: &RansacParams,
    ransac_pose: Isometry3<f64>,
    iterations: usize,
) -> Result<PnpSolution, PnpError> {
    let threshold2 = params.threshold_px * params.threshold_px;
    let needed = params.min_inliers.max(4);
    let lm = LmParams { max_iterations: params.final_lm_iterations, ..LmParams::default() };
    let inliers = problem.inliers(&ransac_pose, threshold2);
    if inliers.len() < needed {
        return Err(PnpError::NoConsensus { inliers: inliers.len(), needed });
    }
    let mut start = ransac_pose;
    if let Ok(epnp_pose) =
        epnp_indexed(problem.world, &problem.normalized, &inliers, &EpnpOptions::ACCURATE)
    {
        let a = problem.score(&epnp_pose, threshold2, threshold2);
        let b = problem.score(&ransac_pose, threshold2, threshold2);
        if a.better_than(&b) {
            start = epnp_pose;
        }
    }
    let start_inliers = problem.inliers(&start, threshold2);
    let fitted =
        refine_lm(problem.world, problem.pixels, &problem.camera, &start_inliers, &start, &lm).pose;
    let reclassified = problem.inliers(&fitted, threshold2);
    let (pose, inliers) = if reclassified.len() >= needed {
        let refit =
            refine_lm(problem.world, problem.pixels, &problem.camera, &reclassified, &fitted, &lm)
                .pose;
        let final_inliers = problem.inliers(&refit, threshold2);
        if final_inliers.len() >= reclassified.len() {
            (refit, final_inliers)
        } else {
            (fitted, reclassified)
        }
    } else {
        (fitted, reclassified)
    };
    if inliers.len() < needed {
        return Err(PnpError::NoConsensus { inliers: inliers.len(), needed });
    }
    let rms_px = problem.rms(&pose, &inliers);
    Ok(PnpSolution { pose, inliers, iterations, rms_px })
}

/// `cv2.solvePnPRansac(flags=SOLVEPNP_EPNP)`.
fn opencv_epnp_ransac<R: Rng>(
    problem: &Problem<'_>,
    params: &RansacParams,
    rng: &mut R,
) -> Result<PnpSolution, PnpError> {
    let n = problem.len();
    // OpenCV samples 5 points, 4 when only 4 are given.
    let sample_size = if n >= 5 { 5 } else { 4 };
    let threshold2 = params.threshold_px * params.threshold_px;
    let count_inliers = |pose: &Isometry3<f64>| -> Vec<usize> {
        let rotation = pose.rotation.to_rotation_matrix().into_inner();
        let t = pose.translation.vector;
        (0..n)
            .filter(|&i| problem.squared_error_unchecked(&rotation, &t, i) <= threshold2)
            .collect()
    };
    let mut best: Option<(Isometry3<f64>, usize)> = None;
    let mut max_iterations = params.max_iterations;
    let mut iterations = 0;
    let mut sample = Vec::with_capacity(sample_size);
    while iterations < max_iterations {
        iterations += 1;
        sample.clear();
        if sample_size == 5 {
            sample.extend(sample_distinct::<5, _>(rng, n));
        } else {
            sample.extend(sample_distinct::<4, _>(rng, n));
        }
        let Ok(pose) =
            epnp_indexed(problem.world, &problem.normalized, &sample, &EpnpOptions::OPENCV)
        else {
            continue;
        };
        let rotation = pose.rotation.to_rotation_matrix().into_inner();
        let t = pose.translation.vector;
        let good = (0..n)
            .filter(|&i| problem.squared_error_unchecked(&rotation, &t, i) <= threshold2)
            .count();
        let best_count = best.as_ref().map_or(0, |(_, c)| *c);
        if good > best_count.max(sample_size - 1) {
            max_iterations = update_iterations(
                params.confidence,
                (n - good) as f64 / n as f64,
                sample_size,
                max_iterations,
            );
            best = Some((pose, good));
        }
    }
    let Some((model, _)) = best else {
        return Err(PnpError::NoConsensus { inliers: 0, needed: sample_size });
    };
    let inliers = count_inliers(&model);
    if inliers.len() < sample_size {
        return Err(PnpError::NoConsensus { inliers: inliers.len(), needed: sample_size });
    }
    let pose = epnp_indexed(problem.world, &problem.normalized, &inliers, &EpnpOptions::OPENCV)?;
    let rms_px = problem.rms(&pose, &inliers);
    Ok(PnpSolution { pose, inliers, iterations, rms_px })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pnp::test_support::{random_pose, random_scene, to_pixels};

    const CAMERA: PinholeCamera = PinholeCamera::new(89.857, 89.857, 62.399, 19.652);

    /// Truth, world points, pixels, and which pixels are true matches.
    type Scene = (Isometry3<f64>, Vec<Point3<f64>>, Vec<Point2<f64>>, Vec<bool>);

    /// A scene with `outlier_ratio` of its pixels replaced by uniform pixels in the 128×40 image.
    fn scene_with_outliers(seed: u64, n: usize, outlier_ratio: f64) -> Scene {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let pose = random_pose(&mut rng);
        let (world, normalized) = random_scene(&mut rng, &pose, n, 0.5 / CAMERA.fx);
        let mut pixels = to_pixels(&CAMERA, &normalized);
        let n_out = (n as f64 * outlier_ratio).round() as usize;
        let mut inlier = vec![true; n];
        for i in 0..n_out {
            pixels[i] = Point2::new(rng.random_range(0.0..128.0), rng.random_range(0.0..40.0));
            inlier[i] = false;
        }
        (pose, world, pixels, inlier)
    }

    fn errors(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
        (
            a.rotation.angle_to(&b.rotation).to_degrees(),
            (a.translation.vector - b.translation.vector).norm(),
        )
    }

    #[test]
    fn recovers_known_poses_with_outliers() {
        for (seed, ratio) in [(1, 0.0), (2, 0.3), (3, 0.5), (4, 0.7), (5, 0.8)] {
            let (pose, world, pixels, inlier) = scene_with_outliers(seed, 1000, ratio);
            let solution =
                solve_pnp_ransac(&world, &pixels, &CAMERA, &RansacParams::default()).unwrap();
            let (dr, dt) = errors(&solution.pose, &pose);
            assert!(dr < 0.2 && dt < 0.2, "outliers {ratio}: {dr}°, {dt} m");
            let false_inliers = solution.inliers.iter().filter(|&&i| !inlier[i]).count();
            // Uniform outliers land within 1 px of the true projection with probability
            // π/(128·40) ≈ 0.06 %: a handful at most.
            assert!(false_inliers <= 5, "{false_inliers} outliers accepted");
            assert!(solution.rms_px < 1.0);
        }
    }

    #[test]
    fn count_inliers_agrees_with_the_solution() {
        let (_, world, pixels, _) = scene_with_outliers(11, 400, 0.5);
        let params = RansacParams::default();
        let solution = solve_pnp_ransac(&world, &pixels, &CAMERA, &params).unwrap();
        let n = count_inliers(&world, &pixels, &CAMERA, &solution.pose, params.threshold_px);
        assert_eq!(n, solution.inliers.len());
        // a point behind the camera that lands on its pixel is not an inlier
        let behind = Point3::new(0.3, -0.2, -5.0);
        let q = solution.pose.inverse_transform_point(&behind);
        let (mut w, mut px) = (world.clone(), pixels.clone());
        w.push(q);
        px.push(CAMERA.project(&behind));
        assert_eq!(count_inliers(&w, &px, &CAMERA, &solution.pose, params.threshold_px), n);
    }

    #[test]
    fn deterministic_for_a_seed() {
        let (_, world, pixels, _) = scene_with_outliers(7, 500, 0.6);
        for method in [PnpMethod::Default, PnpMethod::Epnp5] {
            let params = RansacParams { method, ..RansacParams::default() };
            let a = solve_pnp_ransac(&world, &pixels, &CAMERA, &params).unwrap();
            let b = solve_pnp_ransac(&world, &pixels, &CAMERA, &params).unwrap();
            assert_eq!(a, b);
        }
    }

    #[test]
    fn parity_mode_recovers_an_easy_pose() {
        let (pose, world, pixels, _) = scene_with_outliers(8, 1000, 0.3);
        let solution =
            solve_pnp_ransac(&world, &pixels, &CAMERA, &RansacParams::opencv_epnp()).unwrap();
        let (dr, dt) = errors(&solution.pose, &pose);
        assert!(dr < 1.0 && dt < 1.0, "{dr}°, {dt} m");
    }

    #[test]
    fn points_behind_the_camera_are_outliers() {
        // Mirror half of the points through the camera centre: their pixels stay the same, so
        // OpenCV's test accepts them, ours must not.
        let (pose, mut world, pixels, _) = scene_with_outliers(9, 400, 0.0);
        for p in world.iter_mut().take(200) {
            let camera_point = pose * *p;
            *p = pose.inverse() * Point3::from(-camera_point.coords);
        }
        let solution =
            solve_pnp_ransac(&world, &pixels, &CAMERA, &RansacParams::default()).unwrap();
        assert!(solution.inliers.iter().all(|&i| i >= 200));
        let (dr, dt) = errors(&solution.pose, &pose);
        assert!(dr < 0.5 && dt < 0.5, "{dr}°, {dt} m");
    }

    #[test]
    fn failures_are_errors() {
        let (_, world, pixels, _) = scene_with_outliers(10, 50, 0.0);
        let params = RansacParams::default();
        assert!(matches!(
            solve_pnp_ransac(&world[..3], &pixels[..3], &CAMERA, &params),
            Err(PnpError::TooFewCorrespondences { needed: 4, got: 3, .. })
        ));
        assert!(matches!(
            solve_pnp_ransac(&world, &pixels[..49], &CAMERA, &params),
            Err(PnpError::LengthMismatch { .. })
        ));
        let mut bad = pixels.clone();
        bad[17].x = f64::INFINITY;
        assert_eq!(
            solve_pnp_ransac(&world, &bad, &CAMERA, &params),
            Err(PnpError::NonFinite { index: 17 })
        );
        // Pure noise: nothing explains six points.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let noise: Vec<_> = (0..50)
            .map(|_| Point2::new(rng.random_range(0.0..128.0), rng.random_range(0.0..40.0)))
            .collect();
        let collinear: Vec<_> = (0..50).map(|i| Point3::new(0.0, 0.0, 5.0 + i as f64)).collect();
        assert!(solve_pnp_ransac(&collinear, &noise, &CAMERA, &params).is_err());
        let invalid = RansacParams { confidence: 1.0, ..RansacParams::default() };
        assert!(matches!(
            solve_pnp_ransac(&world, &pixels, &CAMERA, &invalid),
            Err(PnpError::InvalidParams(_))
        ));
    }

    #[test]
    fn iteration_update_matches_opencv_formula() {
        // 50 % outliers, 5-point samples: log(0.01)/log(1 − 0.5⁵) = 145.07 → 145.
        assert_eq!(update_iterations(0.99, 0.5, 5, 500), 145);
        assert_eq!(update_iterations(0.99, 0.5, 3, 500), 34);
        // Never grows past the current count.
        assert_eq!(update_iterations(0.99, 0.9, 5, 500), 500);
        assert_eq!(update_iterations(0.99, 0.0, 3, 500), 0);
    }

    #[test]
    fn method_names_round_trip() {
        for m in [PnpMethod::Default, PnpMethod::Epnp5] {
            assert_eq!(m.name().parse::<PnpMethod>().unwrap(), m);
        }
        assert!("epnp".parse::<PnpMethod>().is_err());
    }
}
