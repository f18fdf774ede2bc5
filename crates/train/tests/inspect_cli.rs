//! `cfi2p-data inspect` end to end on synthetic scenes (no files needed).

use std::process::Command;

fn temp_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("cfi2p-inspect-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn inspect_prints_the_summary_and_writes_an_overlay() {
    let dir = temp_dir("ok");
    let config = dir.join("tiny.toml");
    std::fs::write(&config, "[data]\nkind = \"synthetic\"\nseed = 3\n[data.synthetic]\ntrain_scenes = 8\nval_scenes = 2\ntest_scenes = 4\n").unwrap();
    let overlay = dir.join("overlay.png");
    let output = Command::new(env!("CARGO_BIN_EXE_cfi2p-data"))
        .args([
            "inspect",
            "--config",
            config.to_str().unwrap(),
            "--index",
            "1",
            "--out",
            overlay.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(output.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    for expected in [
        "Train: 8 samples",
        "Val: 2 samples",
        "Test: 4 samples",
        "points 4096",
        "non-empty patches",
        "points per node",
        "K (1/4 scale)",
    ] {
        assert!(stdout.contains(expected), "missing {expected:?} in\n{stdout}");
    }
    let written = image::open(&overlay).unwrap();
    assert_eq!((written.width(), written.height()), (256, 64));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn inspect_reports_bad_configs() {
    let dir = temp_dir("bad");
    let config = dir.join("bad.toml");
    std::fs::write(&config, "[data]\nkind = \"synthetic\"\nsede = 3\n").unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_cfi2p-data"))
        .args(["inspect", "--config", config.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("sede") && stderr.contains("bad.toml"), "{stderr}");
    let output = Command::new(env!("CARGO_BIN_EXE_cfi2p-data"))
        .args(["inspect", "--config", config.to_str().unwrap(), "--split", "dev"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&output.stderr).contains("unknown split"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_missing_calib_file_is_the_last_line() {
    let Some(shared) = cfi2p_testkit::shared_dir() else { return };
    // a KITTI layout whose sequence 04 has everything but calib.txt (links to the shared data)
    let dir = temp_dir("no-calib");
    let seq = dir.join("sequences/04");
    std::fs::create_dir_all(&seq).unwrap();
    let source = shared.join("data/kitti-odometry");
    for name in ["image_2", "image_3", "velodyne", "times.txt"] {
        std::os::unix::fs::symlink(source.join("sequences/04").join(name), seq.join(name)).unwrap();
    }
    std::os::unix::fs::symlink(source.join("poses"), dir.join("poses")).unwrap();
    let config = dir.join("kitti.toml");
    std::fs::write(
        &config,
        format!(
            "[data]\nkind = \"kitti\"\nroot = {:?}\n[data.kitti]\ntrain = []\nval = []\ntest = [4]\n",
            dir.display().to_string()
        ),
    )
    .unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_cfi2p-data"))
        .args(["inspect", "--config", config.to_str().unwrap(), "--split", "test"])
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    let last = stderr.lines().last().unwrap_or_default();
    assert!(last.contains("calib.txt"), "the last line names the cause:\n{stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}
