//! The solvers on the 240 shared pose problems, against OpenCV 4.12's recorded results
//! (`shared/fixtures/pnp/results_opencv-4.12.0.json`, method `cv_ransac_epnp`).

use cfi2p_geometry::pnp::problems::{
    GroupSummary, PnpProblem, ResultRecord, load_problem_set, load_results, pose_errors, summarise,
};
use cfi2p_geometry::pnp::{PnpMethod, RansacParams, solve_pnp_ransac};

/// The parity mode's success rate may differ from OpenCV's by this much (the issue's bound).
const PARITY_SUCCESS_TOLERANCE: f64 = 0.10;

/// Seeds over which the parity mode's success rate is averaged. At 90 % outliers a success
/// needs a lucky 5-point sample, and one seed's rate swings between 0 % and ~30 % for the
/// same 24 problems; OpenCV's own rate is one such draw. The mean over 8 seeds estimates the
/// mode's expected rate to a few points.
const PARITY_SEEDS: [u64; 8] = [1, 2, 3, 4, 5, 6, 7, 8];

fn solve_all(problems: &[PnpProblem], params: &RansacParams) -> Vec<ResultRecord> {
    problems
        .iter()
        .map(|problem| {
            let result = solve_pnp_ransac(
                &problem.world,
                &problem.pixels,
                &problem.camera.intrinsics,
                params,
            );
            let (rre_deg, rte_m, n_inliers) = match &result {
                Ok(solution) => {
                    let (r, t) = pose_errors(&solution.pose, &problem.pose_gt);
                    (Some(r), Some(t), Some(solution.inliers.len()))
                }
                Err(_) => (None, None, None),
            };
            ResultRecord {
                id: problem.id,
                method: params.method.name().into(),
                ok: result.is_ok(),
                time_ms: 0.0,
                rre_deg,
                rte_m,
                n_inliers,
            }
        })
        .collect()
}

fn opencv_groups(dir: &std::path::Path, problems: &[PnpProblem]) -> Vec<GroupSummary> {
    let results = load_results(&dir.join("results_opencv-4.12.0.json")).unwrap();
    let records: Vec<_> = results.records.iter().filter(|r| r.method == "cv_ransac_epnp").collect();
    summarise(problems, &records).unwrap()
}

#[test]
fn default_solver_beats_opencv_in_every_group() {
    let Some(dir) = cfi2p_testkit::shared_path("fixtures/pnp") else { return };
    let problems = load_problem_set(&dir).unwrap();
    assert_eq!(problems.len(), 240);
    let opencv = opencv_groups(&dir, &problems);
    let records = solve_all(&problems, &RansacParams::default());
    let ours = summarise(&problems, &records.iter().collect::<Vec<_>>()).unwrap();
    assert_eq!(ours.len(), 10);
    for (a, b) in ours.iter().zip(&opencv) {
        assert_eq!((&a.camera, a.outlier_ratio), (&b.camera, b.outlier_ratio));
        let group = format!("{} at {:.0}% outliers", a.camera, 100.0 * a.outlier_ratio);
        assert!(
            a.n_success >= b.n_success,
            "{group}: {} successes, OpenCV {}",
            a.n_success,
            b.n_success
        );
        if let (Some(ours_r), Some(cv_r)) = (a.median_rre_deg, b.median_rre_deg) {
            assert!(ours_r <= cv_r, "{group}: median rotation error {ours_r}° vs OpenCV {cv_r}°");
        }
        if let (Some(ours_t), Some(cv_t)) = (a.median_rte_m, b.median_rte_m) {
            assert!(
                ours_t <= cv_t,
                "{group}: median translation error {ours_t} m vs OpenCV {cv_t} m"
            );
        }
    }
}

#[test]
fn parity_mode_success_matches_opencv_in_every_group() {
    let Some(dir) = cfi2p_testkit::shared_path("fixtures/pnp") else { return };
    let problems = load_problem_set(&dir).unwrap();
    let opencv = opencv_groups(&dir, &problems);
    // Two threads: the machine has two cores and each solve is single-threaded.
    let per_seed: Vec<Vec<GroupSummary>> = std::thread::scope(|scope| {
        let handles: Vec<_> = PARITY_SEEDS
            .chunks(PARITY_SEEDS.len() / 2)
            .map(|seeds| {
                let problems = &problems;
                scope.spawn(move || {
                    seeds
                        .iter()
                        .map(|&seed| {
                            let params = RansacParams {
                                method: PnpMethod::Epnp5,
                                seed,
                                ..RansacParams::default()
                            };
                            let records = solve_all(problems, &params);
                            summarise(problems, &records.iter().collect::<Vec<_>>()).unwrap()
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    for (g, cv) in opencv.iter().enumerate() {
        let mean_rate = per_seed.iter().map(|groups| groups[g].success_rate()).sum::<f64>()
            / per_seed.len() as f64;
        assert!(
            (mean_rate - cv.success_rate()).abs() <= PARITY_SUCCESS_TOLERANCE,
            "{} at {:.0}% outliers: parity mode {:.1}% (mean of {} seeds), OpenCV {:.1}%",
            cv.camera,
            100.0 * cv.outlier_ratio,
            100.0 * mean_rate,
            per_seed.len(),
            100.0 * cv.success_rate()
        );
    }
}

#[test]
fn truncated_point_data_is_an_error_naming_the_file_and_problem() {
    let dir = std::env::temp_dir().join(format!("cfi2p-pnp-truncated-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let manifest = r#"{
        "cameras": {"c": {"K": [[90, 0, 64], [0, 90, 20], [0, 0, 1]], "width": 128, "height": 40}},
        "problems": [{"id": 7, "camera": "c", "n": 10, "n_outliers": 0, "outlier_ratio": 0.0,
                      "R_gt": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t_gt": [0, 0, 0], "byte_offset": 0}]
    }"#;
    std::fs::write(dir.join("problems.json"), manifest).unwrap();
    std::fs::write(dir.join("problems.bin"), vec![0u8; 100]).unwrap();
    let err = load_problem_set(&dir).unwrap_err().to_string();
    assert!(
        err.contains("problems.bin") && err.contains("problem 7") && err.contains("file has 100"),
        "{err}"
    );
    std::fs::write(dir.join("problems.json"), manifest.replace("\"c\", \"n\"", "\"nope\", \"n\""))
        .unwrap();
    let err = load_problem_set(&dir).unwrap_err().to_string();
    assert!(err.contains("unknown camera `nope`"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
