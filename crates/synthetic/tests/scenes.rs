//! A KITTI-sized synthetic frame: the camera image and the LiDAR scan see the same objects.

use std::time::Instant;

use cfi2p_synthetic::{SKY_ID, SyntheticConfig, generate};

/// Share of the LiDAR points seen by the camera whose pixel shows the same object. The two
/// sensors are 0.33 m apart, so points near occlusion edges see different objects: a few %.
const MIN_OBJECT_AGREEMENT: f64 = 0.9;
/// On agreeing points the rendered depth and the point's camera depth differ by the range noise
/// (σ = 2 cm) and by the pixel's footprint on slanted surfaces (the ground far away).
const MAX_MEDIAN_DEPTH_GAP_M: f64 = 0.1;

#[test]
fn image_and_cloud_show_the_same_objects() {
    let config = SyntheticConfig::default();
    let start = Instant::now();
    let frame = generate(&config, 3).unwrap();
    eprintln!(
        "{} objects, {} points, generated in {:.0} ms",
        frame.objects.len(),
        frame.points.len(),
        start.elapsed().as_secs_f64() * 1e3
    );
    assert!(frame.points.len() > 60_000, "a 64-beam scan of a street");
    let (mut seen, mut agree, mut gaps) = (0usize, 0usize, Vec::new());
    for (p, &object) in frame.points.iter().zip(&frame.point_object_ids) {
        let Some((pixel, z)) = frame.pixel_of(p) else { continue };
        seen += 1;
        if frame.object_ids[pixel] == object {
            agree += 1;
            gaps.push((frame.depth[pixel] as f64 - z as f64).abs());
        }
    }
    gaps.sort_by(f64::total_cmp);
    let share = agree as f64 / seen as f64;
    let median_gap = gaps[gaps.len() / 2];
    eprintln!(
        "{seen} points in the image, {:.1} % on the same object, median depth gap {median_gap:.3} m",
        100.0 * share
    );
    assert!(seen as f64 > 0.08 * frame.points.len() as f64);
    assert!(share > MIN_OBJECT_AGREEMENT, "{share}");
    assert!(median_gap < MAX_MEDIAN_DEPTH_GAP_M, "{median_gap}");
    // The sky shows up, and several objects are visible.
    assert!(frame.object_ids.contains(&SKY_ID));
    let mut visible: Vec<u32> = frame.object_ids.iter().copied().filter(|&o| o != SKY_ID).collect();
    visible.sort();
    visible.dedup();
    assert!(visible.len() > 10, "{} objects visible", visible.len());
}
