//! `cfi2p-pnp` end to end on a small problem set written here: a valid set solves, and every
//! bad input ends with exit code ≠ 0 and one stderr line naming the file and the problem.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cfi2p-pnp-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// One camera and one problem per entry of `sizes` (noise-free projections of points 5–14 m in
/// front of a camera at the identity pose), as `problems.json` + `problems.bin` in `dir`.
fn write_problem_set(dir: &Path, sizes: &[usize]) -> serde_json::Value {
    let (f, cx, cy) = (100.0f64, 64.0, 32.0);
    let mut bin = Vec::new();
    let mut problems = Vec::new();
    for (id, &n) in sizes.iter().enumerate() {
        let offset = bin.len();
        let world: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                let i = i as f64;
                [(i * 0.37).sin() * 3.0, (i * 0.71).cos() * 1.5, 5.0 + (i * 1.3) % 9.0]
            })
            .collect();
        for p in &world {
            bin.extend(p.iter().flat_map(|&v| (v as f32).to_le_bytes()));
        }
        for p in &world {
            let (u, v) = (f * p[0] / p[2] + cx, f * p[1] / p[2] + cy);
            bin.extend([u, v].iter().flat_map(|&v| (v as f32).to_le_bytes()));
        }
        bin.extend(std::iter::repeat_n(1u8, n));
        bin.resize(bin.len().next_multiple_of(4), 0);
        problems.push(serde_json::json!({
            "id": id, "camera": "cam", "n": n, "n_outliers": 0, "outlier_ratio": 0.0,
            "R_gt": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], "t_gt": [0.0, 0.0, 0.0],
            "byte_offset": offset,
        }));
    }
    let manifest = serde_json::json!({
        "cameras": {"cam": {"K": [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], "width": 128, "height": 64}},
        "problems": problems,
    });
    std::fs::write(dir.join("problems.json"), serde_json::to_vec_pretty(&manifest).unwrap())
        .unwrap();
    std::fs::write(dir.join("problems.bin"), bin).unwrap();
    manifest
}

fn pnp(args: &[&Path]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cfi2p-pnp"))
        .args(args.iter().map(|a| a.as_os_str()))
        // a panic would print a backtrace under it
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap()
}

/// `--problems DIR --out OUT`.
fn solve(problems: &Path, out: &Path) -> Output {
    pnp(&[Path::new("--problems"), problems, Path::new("--out"), out])
}

/// The one stderr line of a failed run (an empty trailing line aside).
fn one_error_line(output: &Output) -> String {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "exit 0; stderr:\n{stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "one line expected:\n{stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    lines[0].to_string()
}

#[test]
fn a_valid_set_is_solved_and_its_records_written() {
    let dir = temp_dir("ok");
    write_problem_set(&dir, &[12, 30]);
    let out = dir.join("ours.json");
    let output = solve(&dir, &out);
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    assert!(stdout.contains("wrote 2 records"), "{stdout}");
    let records: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert!(records["records"].as_array().unwrap().iter().all(|r| r["ok"] == true), "{records}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_missing_problems_folder_is_named() {
    let dir = temp_dir("missing");
    let line = one_error_line(&solve(&dir.join("nope"), &dir.join("out.json")));
    assert!(line.contains("nope") && line.contains("no such folder"), "{line}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_truncated_problems_bin_is_named_with_the_problem() {
    let dir = temp_dir("truncated");
    write_problem_set(&dir, &[12, 30]);
    let bin = dir.join("problems.bin");
    let len = std::fs::metadata(&bin).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&bin).unwrap().set_len(len - 100).unwrap();
    let line = one_error_line(&solve(&dir, &dir.join("out.json")));
    assert!(line.contains("problems.bin: problem 1") && line.contains("file has"), "{line}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_manifest_without_a_field_names_the_field() {
    let dir = temp_dir("field");
    let mut manifest = write_problem_set(&dir, &[12]);
    manifest["problems"][0].as_object_mut().unwrap().remove("t_gt");
    std::fs::write(dir.join("problems.json"), manifest.to_string()).unwrap();
    let line = one_error_line(&solve(&dir, &dir.join("out.json")));
    assert!(line.contains("problems.json") && line.contains("missing field `t_gt`"), "{line}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_problem_with_fewer_than_4_correspondences_is_refused() {
    let dir = temp_dir("three");
    write_problem_set(&dir, &[12, 3]);
    let out = dir.join("out.json");
    let line = one_error_line(&solve(&dir, &out));
    assert!(
        line.contains("problems.json: problem 1: 3 correspondences, a pose needs at least 4"),
        "{line}"
    );
    assert!(!out.exists(), "nothing written");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_unwritable_output_is_named() {
    let dir = temp_dir("out");
    write_problem_set(&dir, &[12]);
    // a path under a regular file cannot be created, even by root
    let line = one_error_line(&solve(&dir, &dir.join("problems.bin").join("out.json")));
    assert!(line.contains("problems.bin/out.json") && line.contains("is not a folder"), "{line}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_bad_option_value_is_a_usage_error_naming_it() {
    let dir = temp_dir("usage");
    write_problem_set(&dir, &[12]);
    let output = pnp(&[
        Path::new("--problems"),
        &dir,
        Path::new("--out"),
        &dir.join("out.json"),
        Path::new("--method"),
        Path::new("opencv"),
    ]);
    assert_eq!(output.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&output.stderr);
    let first = stderr.lines().next().unwrap_or_default();
    assert!(first.contains("invalid value 'opencv'") && first.contains("--method"), "{stderr}");
    let line = one_error_line(&pnp(&[
        Path::new("--problems"),
        &dir,
        Path::new("--out"),
        &dir.join("out.json"),
        Path::new("--repeat"),
        Path::new("0"),
    ]));
    assert!(line.contains("--repeat must be at least 1"), "{line}");
    std::fs::remove_dir_all(&dir).ok();
}
