//! Camera pose from 2D–3D correspondences: the last step of CFI2P, the paper's Eq. 1 (minimise
//! the reprojection error through the planar projection of Eq. 2).
//!
//! - [`epnp`]: EPnP (Lepetit, Moreno-Noguer & Fua, IJCV 2009), the non-minimal O(n) solver.
//! - [`p3p`]: Lambda Twist P3P (Persson & Nordberg, ECCV 2018), the minimal solver.
//! - [`lm`]: Levenberg–Marquardt refinement of the pixel reprojection error.
//! - [`ransac`]: LO-RANSAC around them, and a mode reproducing
//!   `cv2.solvePnPRansac(flags=SOLVEPNP_EPNP)`.
//!
//! Pose convention everywhere: `X_cam = R·X_world + t` (OpenCV's rvec/tvec), as an
//! [`Isometry3<f64>`](nalgebra::Isometry3).

pub mod epnp;
pub mod lm;
pub mod p3p;
pub mod problems;
pub mod ransac;

pub use ransac::{PnpMethod, PnpSolution, RansacParams, solve_pnp_ransac};

/// Why no pose could be computed. Evaluation counts every one of these as a failed
/// registration; none of them is a panic.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PnpError {
    #[error("{what}: {got} correspondences, at least {needed} are needed")]
    TooFewCorrespondences { what: &'static str, needed: usize, got: usize },
    #[error("{world} world points but {pixels} image points")]
    LengthMismatch { world: usize, pixels: usize },
    #[error("correspondence {index} is not finite")]
    NonFinite { index: usize },
    #[error("degenerate configuration: {0}")]
    Degenerate(&'static str),
    #[error("no consensus: the best pose explains {inliers} correspondences, {needed} are needed")]
    NoConsensus { inliers: usize, needed: usize },
    #[error("invalid solver parameters: {0}")]
    InvalidParams(String),
}

/// Synthetic scenes shaped like CFI2P's last step, shared by the solver tests.
#[cfg(test)]
pub(crate) mod test_support {
    use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};
    use rand::{Rng, RngExt};

    use crate::camera::PinholeCamera;

    /// A standard normal draw (Box–Muller), so tests need no extra distribution crate.
    pub fn normal<R: Rng>(rng: &mut R) -> f64 {
        let u1: f64 = rng.random_range(f64::EPSILON..1.0);
        let u2: f64 = rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Any rotation, translation within 10 m.
    pub fn random_pose<R: Rng>(rng: &mut R) -> Isometry3<f64> {
        let axis = Vector3::new(normal(rng), normal(rng), normal(rng));
        let angle = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let rotation = UnitQuaternion::from_scaled_axis(axis.normalize() * angle);
        let t = Vector3::new(
            rng.random_range(-10.0..10.0),
            rng.random_range(-2.0..2.0),
            rng.random_range(-10.0..10.0),
        );
        Isometry3::from_parts(Translation3::from(t), rotation)
    }

    /// `pose` moved by a random rotation of `angle` rad and a translation of `distance` m.
    pub fn perturb_pose<R: Rng>(
        rng: &mut R,
        pose: &Isometry3<f64>,
        angle: f64,
        distance: f64,
    ) -> Isometry3<f64> {
        let axis = Vector3::new(normal(rng), normal(rng), normal(rng)).normalize();
        let dir = Vector3::new(normal(rng), normal(rng), normal(rng)).normalize();
        let delta = UnitQuaternion::from_scaled_axis(axis * angle);
        Isometry3::from_parts(
            Translation3::from(pose.translation.vector + dir * distance),
            delta * pose.rotation,
        )
    }

    /// `n` points seen by a narrow camera (normalised x in ±0.7, y in ±0.22, like a 128×40
    /// image at fx ≈ 90) at 5–60 m, with Gaussian noise of `noise` on the normalised
    /// coordinates. Returns world points and their (noisy) normalised projections.
    pub fn random_scene<R: Rng>(
        rng: &mut R,
        pose: &Isometry3<f64>,
        n: usize,
        noise: f64,
    ) -> (Vec<Point3<f64>>, Vec<Point2<f64>>) {
        let inverse = pose.inverse();
        let mut world = Vec::with_capacity(n);
        let mut normalized = Vec::with_capacity(n);
        for _ in 0..n {
            let (x, y) = (rng.random_range(-0.7..0.7), rng.random_range(-0.22..0.22));
            let z = rng.random_range(5.0..60.0);
            world.push(inverse * Point3::new(x * z, y * z, z));
            normalized.push(Point2::new(x + noise * normal(rng), y + noise * normal(rng)));
        }
        (world, normalized)
    }

    /// Normalised coordinates to pixels.
    pub fn to_pixels(camera: &PinholeCamera, normalized: &[Point2<f64>]) -> Vec<Point2<f64>> {
        normalized
            .iter()
            .map(|m| Point2::new(camera.fx * m.x + camera.cx, camera.fy * m.y + camera.cy))
            .collect()
    }
}
